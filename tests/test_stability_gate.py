"""The stability-gated actor target (``extrapolation.stability_gate``, aci/stability_gate.py).

Known answers: the gate's linearised loop is ``aci.check``'s (autograd through the whole
closed loop) for any actor weights; a target that keeps the loop stable passes unchanged; one
that does not is cut back to a step with largest real part at most ``-margin``, or to the actor
itself when no step passes; bad settings are config errors. End to end: random graph 44 of the
benchmark (docs/results/random-graphs.md), start 3, whose linearised loop under the learnt
actor turns unstable (+0.37) within 1 s without the gate, stays at or below ``-margin`` with it.
"""

from __future__ import annotations

import copy
import importlib.util
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT

from aci.check import linearised_jacobian
from aci.config import ConfigError, from_dict
from aci.experiment import build
from aci.solver import run_simulation


def _benchmark():
    spec = importlib.util.spec_from_file_location("random_graphs_bench", ROOT / "experiments" / "random_graphs.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(ROOT / "experiments"))
    spec.loader.exec_module(module)
    return module


def graph_config(k: int, *, gate: bool, duration: float = 1.0, start: int | None = None, **extra) -> dict:
    """Benchmark graph ``k``'s config (RK4 at 0.01 s); ``start``: that benchmark start as the
    only scenario."""
    bench = _benchmark()
    g = bench.graph_of(k)
    d = bench.config_dict(g, "extrapolation", starts=5, duration=duration, step=0.01, record_every=0.1)
    d["solver"]["compile"] = False
    d["extrapolation"].update(stability_gate=gate, **extra)
    if start is not None:
        x0 = np.random.default_rng(d["scenarios"]["seed"]).uniform(-3, 3, size=(4, g["n_agents"], 2))
        for i in range(g["n_agents"]):
            d["agents"][i + 1]["x0"] = x0[start - 1, i].tolist()
        d["scenarios"] = {"count": 1}
    return d


def with_actor_weights(d: dict, weights: np.ndarray, sizes) -> dict:
    d = copy.deepcopy(d)
    d["scenarios"] = {"count": 1}
    for i, m in enumerate(sizes):
        w = weights[i, :m].tolist()
        d["agents"][i + 1]["actor"] = {"initial_weights": w}
        d["agents"][i + 1]["critic"] = {"initial_weights": w}
    return d


@pytest.mark.parametrize("k", [7, 44])
def test_gate_linearisation_is_aci_check_s(k):
    d = graph_config(k, gate=True)
    ex = build(from_dict(d))
    loop, gate = ex.loop, ex.loop.gate
    parts = loop.layout.unpack(ex.initial_state)
    weights = torch.as_tensor(np.random.default_rng(k).normal(size=parts["actor_weights"].shape)) * loop.critic.mask
    J = gate.jacobian(loop, weights, gate.drift_jacobian(loop, parts))
    sizes = loop.critic.basis.n_basis_per_agent
    for b in range(J.shape[0]):
        expected = linearised_jacobian(from_dict(with_actor_weights(d, weights[b].numpy(), sizes)))
        # both are autograd of the same closed-form policy: equal to rounding
        np.testing.assert_allclose(J[b].numpy(), expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_gate_passes_a_stable_target_and_cuts_an_unstable_one():
    d = graph_config(44, gate=True)
    ex = build(from_dict(d))
    loop, gate = ex.loop, ex.loop.gate
    parts = loop.layout.unpack(ex.initial_state)
    drift = gate.drift_jacobian(loop, parts)
    actor = parts["actor_weights"]  # the cooperative start: largest real part -0.8625
    assert gate.max_real_part(loop, actor, drift).max() < -0.8
    # a stable target (the start scaled by 1.5, more gain) passes unchanged
    stable = 1.5 * actor
    assert (gate.max_real_part(loop, stable, drift) < -gate.margin).all()
    torch.testing.assert_close(gate(loop, parts, stable), stable, rtol=0, atol=0)
    # the start's weights negated make every agent's own loop unstable: cut back to a step
    # s = 2^-j of the way, with the loop's largest real part at most -margin
    unstable = -actor
    assert (gate.max_real_part(loop, unstable, drift) > 0).all()
    target = gate(loop, parts, unstable)
    assert (gate.max_real_part(loop, target, drift) <= -gate.margin).all()
    step = (target - actor) / (unstable - actor).where(unstable != actor, torch.ones_like(actor))
    fractions = {round(float(s), 12) for s in step[(unstable != actor)].unique()}
    assert fractions <= {2.0 ** -j for j in range(gate.halvings + 1)} | {0.0}
    assert fractions != {0.0}  # it moved


def test_gate_holds_the_actor_when_no_step_passes():
    # only the full step is tried (no halvings); no weights reach -10, so the bound is the
    # actor's own largest real part, -0.8625
    d = graph_config(44, gate=True, gate_margin=10.0, gate_halvings=0)
    ex = build(from_dict(d))
    loop, gate = ex.loop, ex.loop.gate
    parts = loop.layout.unpack(ex.initial_state)
    actor = parts["actor_weights"]
    # The full step to -actor makes each agent's own loop unstable (graph 44 is acyclic, so the
    # linearised loop is block triangular): no agent's step passes, every actor stands still.
    torch.testing.assert_close(gate(loop, parts, -actor), actor, rtol=0, atol=0)


@pytest.mark.parametrize("change, message", [
    ({"update": "flow"}, "stability_gate: gates the actor's target"),
    ({"gate_margin": -0.1}, "gate_margin"),
    ({"gate_halvings": -1}, "gate_halvings"),
])
def test_bad_gate_settings_are_config_errors(change, message):
    d = graph_config(14, gate=True)
    d["extrapolation"].update(change)
    if change.get("update") == "flow":
        d["solver"]["method"] = "rk4_fused"
    with pytest.raises(ConfigError, match=message):
        from_dict(d)


@pytest.mark.parametrize("gate", [False, True])
def test_gate_keeps_the_learnt_loop_stable_on_graph_44_start_3(gate):
    """Start 3 as a single scenario (its own draws of the points, not the batch's): without the
    gate the learnt actor's linearised loop is unstable by 1.2 s (in the benchmark's batch, +0.37
    at 1 s, agent 5 at ||x|| 3.7); with it, it stays at or below -margin."""
    d = graph_config(44, gate=gate, duration=1.2, start=3)
    cfg = from_dict(d)
    ex = build(cfg)
    s = cfg.solver
    result = run_simulation(ex.loop, ex.initial_state, duration=s.duration, method=s.method,
                            step_size=s.step_size, record_every=s.record_every, chunk=s.chunk)
    weights = ex.loop.layout.unpack(result.states[-1])["actor_weights"]
    sizes = ex.loop.critic.basis.n_basis_per_agent
    final = from_dict(with_actor_weights(d, weights[0].numpy(), sizes))
    real = np.linalg.eigvals(linearised_jacobian(final)).real.max()
    if gate:
        assert real <= -cfg.extrapolation.gate_margin + 1e-9
    else:
        assert real > 0  # what the gate prevents: this start fails without it


def test_gate_changes_nothing_where_every_step_is_safe():
    """In the benchmark's batch of graph 44, start 4's row never needs the gate (its gated and
    ungated runs are bitwise equal over 60 s), while start 3's does from the first
    evaluation: over 0.5 s row 4 is bitwise the ungated one and row 3 is not."""
    states = []
    for gate in (False, True):
        cfg = from_dict(graph_config(44, gate=gate, duration=0.5))
        ex = build(cfg)
        s = cfg.solver
        states.append(run_simulation(ex.loop, ex.initial_state, duration=s.duration, method=s.method,
                                     step_size=s.step_size, record_every=s.record_every,
                                     chunk=s.chunk).states)
    torch.testing.assert_close(states[1][:, 4], states[0][:, 4], rtol=0, atol=0)
    assert not torch.equal(states[1][:, 3], states[0][:, 3])
