"""Explicit messages (aci.channels): config errors, held and delayed values, the one-step limit,
resume, and the ideal path untouched."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import ROOT

from aci.config import ConfigError, load_config

FIVE = str(ROOT / "configs" / "five_agents.yaml")
FIVE_X = str(ROOT / "configs" / "five_agents_extrapolation.yaml")


@pytest.mark.parametrize("overrides, field, hint", [
    (["network.period=0.01", "network.loss=1.0"], "network.loss", "[0, 1)"),
    (["network.period=0.01", "network.loss=-0.1"], "network.loss", "[0, 1)"),
    (["network.period=0.01", "network.delay=0.015"], "network.delay", "whole number of network.period"),
    (["network.period=0.01", "network.delay=-0.01"], "network.delay", "non-negative"),
    (["network.period=0.0015"], "network.period", "whole number of solver.step_size"),
    (["network.period=0"], "network.period", "positive"),
    (["network.loss=0.2"], "network.loss", "needs a message period"),
    (["network.delay=0.05"], "network.delay", "needs a message period"),
    (["network.period=0.01", "network.seed=-1"], "network.seed", "integer"),
    (["network.period=0.01", "identifier.kind=concurrent"], "identifier.kind", "not relayed"),
    (["network.period=0.01", "extrapolation.stability_gate=true"], "extrapolation.stability_gate",
     "network.period: null"),
])
def test_bad_network_fields_give_one_config_error(overrides, field, hint):
    with pytest.raises(ConfigError) as err:
        load_config(FIVE_X, overrides)
    assert len(err.value.messages) == 1, err.value.messages
    message = err.value.messages[0]
    assert message.startswith(field) and hint in message, message


@pytest.mark.parametrize("overrides", [
    ["network.period=0.01", "network.loss=0.2", "network.delay=0.05"],
    ["network.period=0.001"],
])
def test_valid_network_fields_load(overrides):
    cfg = load_config(FIVE_X, overrides)
    assert cfg.network.period is not None and cfg.network.faulty


def test_the_seed_method_accepts_a_learnt_identifier():
    """Without extrapolation nothing of another agent's model is read: the DNN identifier of
    configs/five_agents.yaml loads with a message period."""
    cfg = load_config(FIVE, ["network.period=0.01"])
    assert cfg.identifier.kind != "exact"


# ---------------------------------------------------------------------------- the message event
def _chain_channels(loss, delay_periods, carries_actor=False):
    """A chain 1 -> 2 -> 3 and agent 4 hearing 1 and 3 (two paths from 1: the relayed value is
    older), n = 2, M = 3, a 0.01 s period."""
    from aci.channels import Channels
    from aci.graph import Graph

    A = np.array([[0, 0, 0, 0], [1.0, 0, 0, 0], [0, 1.0, 0, 0], [1.0, 0, 1.0, 0]])
    graph = Graph(A, np.array([1.0, 0, 0, 0]))
    return Channels(graph, 2, 3, period=0.01, loss=loss, delay=0.01 * delay_periods, seed=7,
                    carries_actor=carries_actor)


def _reference_views(ch, xs, fs, B, n_events):
    """Plain-Python messages: at event m each agent sends its view (own entry x_k(t_m), stamp
    t_m); the message of index m - d is delivered where it is kept, freshest wins."""
    N, d = ch.n_agents, ch.delay_periods
    edges = ch.edges.numpy()
    views = [[[(xs[0][b, l], fs[0][b, l], 0.0) for l in range(N)] for _ in range(N)] for b in range(B)]
    sent_log = {0: [[[(xs[0][b, l], fs[0][b, l], 0.0) for l in range(N)] for _ in range(N)]
                    for b in range(B)]}
    history = []
    for m in range(1, n_events + 1):
        t = 0.01 * m
        sent_log[m] = [[[(xs[m][b, k], fs[m][b, k], t) if l == k else views[b][k][l]
                         for l in range(N)] for k in range(N)] for b in range(B)]
        if m - d >= 0:
            kept = ch.kept(B, m - d).numpy()
            message = sent_log[m - d]
            for b in range(B):
                new = [row[:] for row in views[b]]
                for i in range(N):
                    for l in range(N):
                        if l == i:
                            continue
                        offers = [message[b][k][l] for k in range(N)
                                  if edges[i, k] > 0 and kept[b, i, k] > 0]
                        best = max(offers, key=lambda v: v[2], default=None)
                        if best is not None and best[2] > views[b][i][l][2]:
                            new[i][l] = best
                views[b] = new
        history.append([[row[:] for row in vb] for vb in views])
    return history


@pytest.mark.parametrize("loss, delay_periods", [(0.0, 0), (0.0, 3), (0.5, 0), (0.5, 2)])
def test_views_hold_the_last_delivered_value_sent_d_periods_earlier(loss, delay_periods):
    """30 events, 2 scenarios, x and Fhat new at every event: each held entry (x, Fhat, stamp)
    equals a plain-Python model's: the last delivered message's, sent ``d`` periods before its
    delivery, the freshest of the direct and the relayed one. Where no message is lost, agent 2
    holds agent 1's value of d periods ago and agent 3 holds agent 1's of 2 d + 1 periods ago
    (two hops: a message crosses one edge per event); agent 4 holds agent 1's direct one (d)."""
    ch = _chain_channels(loss, delay_periods)
    B, N, n_events = 2, 4, 30
    gen = np.random.default_rng(3)
    xs = [gen.normal(size=(B, N, 2)) for _ in range(n_events + 1)]
    fs = [gen.normal(size=(B, N, 2)) for _ in range(n_events + 1)]
    x0, f0 = torch.as_tensor(xs[0]), torch.as_tensor(fs[0])
    parts = {"x": x0, "actor_weights": torch.zeros(B, N, 3),
             **ch.initial_state(x0, f0, torch.zeros(B, N, 3))}
    expected = _reference_views(ch, xs, fs, B, n_events)
    ages = []
    for m in range(1, n_events + 1):
        parts["x"] = torch.as_tensor(xs[m])
        parts = ch.exchange(parts, torch.as_tensor(fs[m]), 0.01 * m)
        for b in range(B):
            for i in range(N):
                for l in range(N):
                    if l != i:
                        x, f, stamp = expected[m - 1][b][i][l]
                        assert np.array_equal(parts["view_x"][b, i, l].numpy(), x)
                        assert np.array_equal(parts["view_fhat"][b, i, l].numpy(), f)
                        assert parts["view_stamp"][b, i, l].item() == stamp
        ages.append(ch.age(0.01 * m, parts))
    d = delay_periods
    if loss == 0:
        assert parts["view_stamp"][0, 1, 0].item() == pytest.approx(0.01 * (n_events - d))
        assert parts["view_stamp"][0, 2, 0].item() == pytest.approx(0.01 * (n_events - 2 * d - 1))
        assert parts["view_stamp"][0, 3, 0].item() == pytest.approx(0.01 * (n_events - d))
        assert ages[-1][0].tolist() == pytest.approx([0.0, 0.01 * d, 0.01 * (2 * d + 1),
                                                      0.01 * (2 * d + 1)])
        assert (parts["channel_delivered"] == parts["channel_attempts"]).all()
    else:
        fraction = ch.delivered_fraction(parts)[:, [1, 2, 3, 3], [0, 1, 0, 2]]
        assert 0.2 < fraction.mean().item() < 0.8 and (fraction < 1).all()
        assert not torch.equal(ch.kept(2, 5)[0], ch.kept(2, 5)[1])  # scenarios: independent draws
        assert torch.equal(ch.kept(2, 5), ch.kept(2, 5))  # keyed: the same on every call


def test_a_dead_link_delivers_nothing():
    """``cut`` (a link failure) stops the deliveries on its edge and nothing else."""
    ch = _chain_channels(0.0, 0)
    B, N = 1, 4
    x0 = torch.zeros(B, N, 2)
    parts = {"x": x0, "actor_weights": torch.zeros(B, N, 3), **ch.initial_state(x0, x0, torch.zeros(B, N, 3))}
    parts = ch.cut(parts, receiver=2, sender=1)
    parts["x"] = torch.ones(B, N, 2)
    parts = ch.exchange(parts, torch.ones(B, N, 2), 0.01)
    assert parts["view_x"][0, 1, 0].tolist() == [1.0, 1.0]  # 1 -> 2 alive
    assert parts["view_x"][0, 2, 1].tolist() == [0.0, 0.0] and parts["view_stamp"][0, 2, 1] == 0
    assert parts["channel_attempts"][0, 2, 1] == 0 and parts["channel_attempts"][0, 1, 0] == 1


# ---------------------------------------------------------------------------- on the trajectory
def _final_state(path, h, duration, period=None, overrides=()):
    from aci.experiment import build
    from aci.solver import Integrator

    extra = [f"network.period={period}"] if period else []
    cfg = load_config(path, ["solver.compile=false", f"solver.step_size={h}",
                             "solver.startup_duration=0", *extra, *overrides])
    ex = build(cfg)
    y = Integrator(ex.loop, method=cfg.solver.method, step_size=h)(ex.initial_state, 0.0, duration)
    return ex.loop.layout.unpack(y)


@pytest.mark.parametrize("path, duration, h, field", [
    # the extrapolation config: x at 0.3 s differs by 4.74e-4 at h = 2e-3, 2.38e-4 at 1e-3
    (FIVE_X, 0.3, 2e-3, "x"),
    # the seed's method (DNN identifier, probe): the cost at 0.1 s, 2.57e-3 at 1e-3, 1.29e-3 at
    # 5e-4 (x's difference is less regular there: the RISE loop's fast transient)
    (FIVE, 0.1, 1e-3, "cost"),
])
def test_a_message_every_step_without_loss_or_delay_is_a_first_order_hold(path, duration, h, field):
    """A period of one step, loss 0, delay 0: every agent reads the others' values of the last
    step (a zero-order hold of one step), so the run differs from ideal channels by O(h): the
    difference halves with the step (ratio 2 within 0.1)."""
    gaps = []
    for step in (h, h / 2):
        ideal = _final_state(path, step, duration)
        held = _final_state(path, step, duration, period=step)
        assert set(ideal) <= set(held)
        gaps.append((ideal[field] - held[field]).abs().max().item())
    assert 0 < gaps[1] < gaps[0] < 0.05, gaps
    assert abs(gaps[0] / gaps[1] - 2) < 0.1, gaps


def test_resume_is_bitwise_with_faults_on(tmp_path):
    """The extrapolation config with loss, a delay of two periods and 2 scenarios, interrupted
    after 5 records of 10 ms and resumed: its trajectory and its last states (views, ring buffer
    and counters included) equal the uninterrupted run's bitwise."""
    from test_resume import assert_same_trajectory, stop_after

    from aci.api import run
    from aci.checkpoint import CHECKPOINT, Checkpoint

    cfg = load_config(FIVE_X, ["solver.duration=0.12", "solver.chunk=0.02", "solver.checkpoint_every=1",
                               "solver.compile=false", "extrapolation.redraw_every=0.05",
                               "log.tensorboard=false", "scenarios.count=2", "network.period=0.01",
                               "network.loss=0.3", "network.delay=0.02"])
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    assert run(cfg, part, quiet=True, figures=False, stop=stop_after(5)).summary["status"] == "interrupted"
    assert run(cfg, part, quiet=True, figures=False, resume=True).summary["status"] == "complete"
    assert_same_trajectory(whole, part)
    a, b = Checkpoint.load(whole / CHECKPOINT), Checkpoint.load(part / CHECKPOINT)
    assert torch.equal(torch.as_tensor(a.states)[-1], torch.as_tensor(b.states)[-1])
    attempts = build_layout(cfg).unpack(torch.as_tensor(a.states)[-1])["channel_attempts"]
    # events at 0.01 .. 0.12 s deliver what was sent at 0 .. 0.10 s: 11 messages on 4 edges, 2 rows
    assert attempts.sum() == 11 * 4 * 2


def build_layout(cfg):
    from aci.experiment import build

    return build(cfg).loop.layout


# ---------------------------------------------------------------------------- extrapolation's points
def _perturbed_views(overrides=()):
    """configs/five_agents_extrapolation.yaml with messages, 2 scenarios, its views, actor
    weights and true states moved apart (as after lost messages), and the same config without
    messages."""
    from aci.experiment import build

    base = ["solver.compile=false", "scenarios.count=2", *overrides]
    viewed = build(load_config(FIVE_X, [*base, "network.period=0.01"]))
    ideal = build(load_config(FIVE_X, base))
    parts = viewed.loop.layout.unpack(viewed.initial_state)
    gen = torch.Generator().manual_seed(5)
    mask = viewed.loop.critic.mask
    for name, scale in (("view_x", 0.5), ("view_actor", 0.2), ("x", 0.5), ("actor_weights", 0.2)):
        noise = scale * torch.randn(parts[name].shape, generator=gen)
        parts[name] = parts[name] + (noise * mask if "actor" in name else noise)
    return viewed.loop, ideal.loop, parts


def test_each_agent_evaluates_its_points_around_its_own_view():
    """Agent i's omega, r, delta, L_sigma and g at its points equal those of the ideal loop run
    on the network state and actor weights agent i holds (its view, own entry current), agent
    i's row (the same code on another batch: to 1e-12)."""
    viewed, ideal, parts = _perturbed_views()
    terms = viewed.point_terms(parts)
    states, actors = viewed.channels.state_views(parts), viewed.channels.actor_views(parts)
    for i in range(viewed.n_agents):
        alone = ideal.point_terms(dict(parts, x=states[:, i], actor_weights=actors[:, i]))
        for got, want in zip(terms, alone, strict=True):
            assert torch.allclose(got[:, :, i], want[:, :, i], rtol=1e-12, atol=1e-12)
    # and not the true network's: the ideal loop's terms differ
    assert not torch.allclose(terms.regressor, ideal.point_terms(parts).regressor, atol=1e-6)


def test_an_agent_reads_no_other_agents_true_state_or_weights():
    """Under messages agent i's point terms and trajectory terms do not change, bit for bit, when
    another agent's true x_j and Wa_j change (it reads them only through its view)."""
    viewed, _, parts = _perturbed_views()
    t = torch.tensor(0.0)
    before, ev = viewed.point_terms(parts), viewed.evaluate_parts(t, parts)
    for j in range(viewed.n_agents):
        moved = dict(parts, x=parts["x"].clone(), actor_weights=parts["actor_weights"].clone())
        moved["x"][:, j] += 0.3
        moved["actor_weights"][:, j] *= 1.5
        after, ev_after = viewed.point_terms(moved), viewed.evaluate_parts(t, moved)
        others = [i for i in range(viewed.n_agents) if i != j]
        for a, b in zip(before, after, strict=True):
            assert torch.equal(a[:, :, others], b[:, :, others])
        assert torch.equal(ev.policy[:, others], ev_after.policy[:, others])
        assert torch.equal(ev.instantaneous_cost[:, others], ev_after.instantaneous_cost[:, others])
        assert torch.equal(ev.regressor[:, others], ev_after.regressor[:, others])


@pytest.mark.parametrize("path, overrides", [
    (FIVE, []), (FIVE_X, []),
    # extended supports (agent 6: six blocks), extrapolation: the view gathers over wide supports
    (str(ROOT / "configs" / "six_agents_extended.yaml"),
     ["scenarios.count=2", "extrapolation.stability_gate=false"]),
])
def test_views_of_the_truth_give_the_ideal_terms(path, overrides):
    """At t = 0 every view is the truth: the right-hand side and the points' terms under messages
    equal the ideal channels' (other gathers of the same numbers: to 1e-12)."""
    from aci.experiment import build

    base = ["solver.compile=false", *overrides]
    viewed, ideal = (build(load_config(path, [*base, *extra])) for extra in (["network.period=0.01"], []))
    pv, pi = (e.loop.layout.unpack(e.initial_state) for e in (viewed, ideal))
    t = torch.tensor(0.0)
    a, b = viewed.loop.evaluate_parts(t, pv), ideal.loop.evaluate_parts(t, pi)
    for name in ("policy", "regressor", "instantaneous_cost", "bellman_error", "derivative_estimate"):
        assert torch.allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-12), name
    for name in b.derivatives:
        assert torch.allclose(a.derivatives[name], b.derivatives[name], rtol=1e-12, atol=1e-12), name
    if ideal.loop.extrapolation is not None:
        for got, want in zip(viewed.loop.point_terms(pv), ideal.loop.point_terms(pi), strict=True):
            assert torch.allclose(got, want, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------- observability
def test_a_run_with_messages_reports_deliveries_and_ages(tmp_path):
    """summary.json's ``network`` (scenario 0 and the batch), TensorBoard's ``network/`` tags and
    the ``messages`` figure exist with messages, and their numbers are the state's: the
    delivered fraction per edge is the counters' ratio (0.3 loss: about 0.7), agent 2 (which
    hears no agent) holds nothing old, agent 4 (two hops from agent 3) the oldest values."""
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from aci.api import run

    cfg = load_config(FIVE_X, ["solver.duration=0.3", "solver.compile=false", "scenarios.count=2",
                               "network.period=0.01", "network.loss=0.3", "network.delay=0.02"])
    summary = run(cfg, tmp_path, quiet=True, figures=True).summary
    net = summary["network"]
    assert net["period"] == 0.01 and net["loss"] == 0.3 and net["delay"] == 0.02
    assert set(net["delivered_fraction"]) == {"3->1", "1->3", "1->4", "2->5"}
    assert all(0.4 < v < 0.95 for v in net["delivered_fraction"].values())
    # 29 messages on every edge (sent at 0 .. 0.28 s, delivered at 0.02 .. 0.30 s)
    assert all(v * 29 == pytest.approx(round(v * 29), abs=1e-9) for v in net["delivered_fraction"].values())
    ages = net["mean_age_s"]
    assert ages["agent_2"] == 0 and ages["agent_4"] > max(ages["agent_1"], ages["agent_5"]) >= 0.02
    assert set(net["batch"]["delivered_fraction"]["3->1"]) == {"mean", "min"}
    assert json.loads((tmp_path / "summary.json").read_text())["network"] == net
    assert (tmp_path / "messages.png").is_file()
    acc = EventAccumulator(str(tmp_path), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"network/age/agent_4", "network/delivered/3->1"} <= tags
