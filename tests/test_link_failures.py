"""Link failures (aci.link_failures, docs/method.md#link-failures): the load-time checks, the
tables after a failure, the closed loop across a failure, and resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import ROOT

from aci.config import load_config
from aci.events import Event, Schedule
from aci.graph import Graph
from aci.values import ConfigError

FIVE = str(ROOT / "configs" / "five_agents.yaml")
EXTRAPOLATION = str(ROOT / "configs" / "five_agents_extrapolation.yaml")


def failing(*failures, path=FIVE, extra=()):
    """The config of ``path`` with ``network.failures`` set to ``failures`` (YAML flow maps)."""
    return load_config(path, [f"network.failures=[{', '.join(failures)}]", *extra])


def messages(*failures, **kw):
    with pytest.raises(ConfigError) as info:
        failing(*failures, **kw)
    return info.value.messages


# ---------------------------------------------------------------------------- load-time checks
def test_a_valid_failure_loads():
    cfg = failing("{time: 10.0, receiver: 1, sender: 3}")
    assert cfg.network.failures == [{"time": 10.0, "receiver": 1, "sender": 3}]


def test_a_link_that_does_not_exist_names_what_the_receiver_hears():
    (msg,) = messages("{time: 1.0, receiver: 2, sender: 3}")
    assert "network.failures.1" in msg and "agent 2 does not hear agent 3" in msg
    assert "agent 2 hears no agent and the leader" in msg
    (msg,) = messages("{time: 1.0, receiver: 3, sender: 0}")
    assert "agent 3 does not hear the leader" in msg and "hears agents [1], not the leader" in msg


def test_a_link_that_failed_already():
    (msg,) = messages("{time: 1.0, receiver: 1, sender: 3}", "{time: 2.0, receiver: 1, sender: 3}")
    assert "network.failures.2" in msg and "has failed already" in msg


@pytest.mark.parametrize("time, expected", [
    (0.00025, "is not a whole number of steps of solver.step_size (0.0005 s"),
    (-1.0, "must be >= 0"),
    (31.0, "lies beyond solver.duration (30 s)"),
    ("soon", "must be a number of seconds"),
])
def test_bad_times(time, expected):
    (msg,) = messages(f"{{time: {time}, receiver: 1, sender: 3}}")
    assert "network.failures.1.time" in msg and expected in msg


@pytest.mark.parametrize("receiver, sender, expected", [
    (6, 3, "network.failures.1.receiver: must be an agent 1..5, got 6"),
    (0, 3, "network.failures.1.receiver: must be an agent 1..5, got 0"),
    (1, 7, "network.failures.1.sender: must be an agent 1..5 or 0 (the leader), got 7"),
    (1, 1, "network.failures.1.sender: agent 1 does not hear itself"),
])
def test_receiver_and_sender_out_of_range(receiver, sender, expected):
    (msg,) = messages(f"{{time: 1.0, receiver: {receiver}, sender: {sender}}}")
    assert expected in msg


def test_an_entry_that_is_not_a_failure():
    (msg,) = messages("{time: 1.0, receiver: 1}")
    assert "network.failures.1: expected {time: seconds, receiver: agent, sender: agent" in msg


def test_a_failure_that_cuts_agents_off_names_them_and_the_failure():
    (msg,) = messages("{time: 1.0, receiver: 5, sender: 2}")
    assert "agent 5 ceasing to hear agent 2 at 1 s leaves agent [5] without a path from the leader" in msg
    (msg,) = messages("{time: 2.0, receiver: 1, sender: 0}")
    assert "leaves agents [1, 3, 4] without a path from the leader" in msg


def test_the_cut_is_checked_after_every_failure_in_time_order():
    # Agent 1 stops hearing agent 3 at 1 s (fine), then the leader at 2 s: only the second cuts
    # agents 1, 3, 4 off; the error names it, and the first failure is not blamed.
    (msg,) = messages("{time: 2.0, receiver: 1, sender: 0}", "{time: 1.0, receiver: 1, sender: 3}")
    assert msg.startswith("network.failures.1: agent 1 ceasing to hear the leader at 2 s leaves agents")


def test_every_bad_failure_is_reported_in_one_pass():
    msgs = messages("{time: -1.0, receiver: 1, sender: 3}", "{time: 1.0, receiver: 2, sender: 4}",
                    "{time: 1.0, receiver: 9, sender: 3}")
    assert len(msgs) == 3
    assert sorted(m.split(":")[0].split(".")[2] for m in msgs) == ["1", "2", "3"]
    msgs = messages("{time: 2.0, receiver: 2, sender: 4}", "{time: 1.0, receiver: 4, sender: 3}",
                    "{time: 3.0, receiver: 5, sender: 2}")
    # the bad links are not applied; the cut by the good one is still found
    assert [m.split(":")[0] for m in msgs] == ["network.failures.2", "network.failures.1",
                                               "network.failures.3"]
    assert "does not hear" in msgs[0] and "does not hear" in msgs[1] and "agent [5]" in msgs[2]
    msgs = messages("{time: 1.0, receiver: 5, sender: 2}", "{time: 2.0, receiver: 4, sender: 1}")
    assert len(msgs) == 1 and "agent [5]" in msgs[0]  # the graphs after a cut are not checked


# ---------------------------------------------------------------------------- one-shot events
def test_one_shot_event_times_are_due_once():
    ev = Event("x", (), lambda y, due, t: (y, None), at=(0.0, 0.003, 0.005))
    schedule = Schedule([ev], 1e-3)
    assert [k for k in range(10) if schedule.due(k)] == [0, 3, 5]
    assert schedule.next_after(0) == 3 and schedule.next_after(3) == 5
    assert schedule.next_after(5) is None


# ---------------------------------------------------------------------------- the tables
def _tables_by_agent(graph_or_ops, weights, N):
    """Per agent ``i``: ``{j: (policy coefficient, state weight)}`` over the slots of ``S_i``
    that read an agent (not the zero row), with the diagonal ``a_i0 + d_i``."""
    index = np.asarray(graph_or_ops["neighbourhood_index"])
    coeff = np.asarray(graph_or_ops["policy_coefficients"])
    out = []
    for i in range(N):
        out.append({int(j): (float(coeff[i, s]), np.asarray(weights[i, s]).tolist())
                    for s, j in enumerate(index[i]) if j < N})
    return out


def _state_weights(graph, n, q_neighbour=0.5):
    """``Q_ii = I`` at ``i``'s slot, ``a_ij q_neighbour I`` at ``j in N_i`` (aci.experiment.build's rule)."""
    N, K = graph.n_agents, graph.max_neighbourhood
    w = torch.zeros(N, K, n, n)
    for i in range(N):
        for slot, j in enumerate(graph.support(i)):
            if j == i:
                w[i, slot] = torch.eye(n)
            elif graph.adjacency[i, j] > 0:
                w[i, slot] = graph.adjacency[i, j] * q_neighbour * torch.eye(n)
    return w


@pytest.mark.parametrize("support, failure", [
    ("neighbourhood", (3, 1)),  # agent 3 loses its first slot (agent 1) of S_3 = {1, 2, 3}
    ("extended", (4, 1)),       # agent 1 stays upstream of 4 through 3: its slot stays, uncosted
    ("extended", (3, 1)),
    (2, (3, 2)),
])
def test_tables_after_a_failure_equal_the_graph_without_the_link(support, failure):
    from aci.basis import NetworkBasis, QuadraticBasis
    from aci.link_failures import Failure, LinkFailures, reduced_graph

    A = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 2, 0, 0], [1, 0, 1.5, 0]], dtype=float)
    a0 = np.array([1, 0.5, 0, 0], dtype=float)
    A[1, 0] = 1  # agent 2 hears 1 as well
    A[0, 2] = 1  # and agent 1 hears 3: a cycle, so that a failure changes a coefficient -a_ji of j != i
    n = 2
    graph = Graph(A, a0, supports=support)
    bases = [QuadraticBasis(len(graph.support(i)), n, cross_terms=True) for i in range(4)]
    basis = NetworkBasis(bases, graph.neighbourhood_sizes, n)
    fails = [Failure(1.0, *failure)]
    links = LinkFailures(graph, fails, _state_weights(graph, n), basis)
    left = Graph(*reduced_graph(A, a0, fails), supports=support)
    ours = {k: getattr(links, k)[1].numpy() for k in ("neighbourhood_index", "policy_coefficients")}
    theirs = {"neighbourhood_index": left.neighbourhood_index, "policy_coefficients": left.policy_coefficients}
    assert _tables_by_agent(ours, links.state_weights[1].numpy(), 4) == \
        _tables_by_agent(theirs, _state_weights(left, n).numpy(), 4)
    # a slot that left S_i: coefficient 0, state weight 0, reads the zero row
    for i in range(4):
        lost = [s for s, j in enumerate(graph.neighbourhood_index[i])
                if j < 4 and j not in left.support(i)]
        for s in lost:
            assert links.neighbourhood_index[1][i, s] == 4
            assert links.policy_coefficients[1][i, s] == 0 and not links.state_weights[1][i, s].any()
    np.testing.assert_array_equal(links.diagonal[1].numpy(), left.pinning + left.in_degree)
    y = torch.randn(3, 4, n)
    ops = graph.operators()
    for name in ("in_index", "in_weight", "diagonal"):
        getattr(ops, name).copy_(getattr(links, name)[1])
    torch.testing.assert_close(ops.upsilon(y), left.operators().upsilon(y), rtol=0, atol=1e-15)
    # the live features are the reduced basis's (as a set of values at a point, lost slots zeroed)
    i = failure[0] - 1
    live = links.mask[1][i, : basis.n_basis_per_agent[i]].bool()
    E = torch.randn(len(graph.support(i)), n)
    kept = [s for s, j in enumerate(graph.support(i)) if j in left.support(i)]
    E[[s for s in range(len(graph.support(i))) if s not in kept]] = 0
    ours_sigma = bases[i](E.reshape(-1))[live]
    theirs_sigma = QuadraticBasis(len(left.support(i)), n, cross_terms=True)(E[kept].reshape(-1))
    torch.testing.assert_close(ours_sigma.sort().values, theirs_sigma.sort().values, rtol=0, atol=0)
    assert links.mask[0].equal(basis.mask.double())


def test_an_mlp_basis_loses_no_feature():
    from aci.basis import NetworkBasis, build_basis
    from aci.config import BasisConfig
    from aci.link_failures import Failure, LinkFailures

    graph = Graph(np.array([[0, 1.0], [0, 0]]), np.array([1.0, 1.0]))
    cfg = BasisConfig(kind="mlp", hidden=[6])
    bases = [build_basis(cfg, len(graph.support(i)), 2) for i in range(2)]
    basis = NetworkBasis(bases, graph.neighbourhood_sizes, 2)
    links = LinkFailures(graph, [Failure(1.0, 1, 2)], _state_weights(graph, 2), basis)
    assert links.mask[1].equal(links.mask[0]) and links.neighbourhood_index[1][0].tolist() == [0, 2]


# ---------------------------------------------------------------------------- the closed loop
def _simulate(cfg, duration):
    from aci.experiment import build
    from aci.trajectory import Trajectory

    ex = build(cfg)
    r = ex.simulate(duration=duration, compile=False)
    return ex, r, Trajectory.from_states(ex.loop, r.times, r.states)


def without_13(path, duration):
    """The config of ``path`` with a_13 = 0, agent 1's Q_13 dropped and its initial weights over
    its one block (those it has are over {1, 3}, own block first, the rest 0)."""
    from aci.config import apply_overrides, from_dict, load_raw

    raw = apply_overrides(load_raw(path), [f"solver.duration={duration}"])
    raw["graph"]["adjacency"][0][2] = 0
    agent = raw["agents"][1]
    agent["Q_neighbours"] = {}
    for part in ("critic", "actor"):
        weights = agent.get(part, {}).get("initial_weights")
        if isinstance(weights, list):
            assert not any(weights[3:])
            agent[part]["initial_weights"] = weights[:3]
    return from_dict(raw)


@pytest.mark.parametrize("path, duration", [(EXTRAPOLATION, 1.0), (FIVE, 0.3)])
def test_a_failure_at_t0_equals_the_graph_without_the_link(path, duration):
    """Agent 1 ceasing to hear agent 3 at t = 0, against the graph with a_13 = 0, agent 1's Q_13
    dropped and its basis over S_1 = {1} (3 features, the first 3 of the 6 it has over {1, 3}:
    its own block comes first): 1 s of the extrapolation config (least squares at the points)
    and 0.3 s of the seed's (the flowing critic with its gain, resets and the DNN identifier).
    Every product and sum is the same, and the masked features and lost slots add exact zeros;
    what may differ is the order of sums in the batched quadratic basis of another block layout,
    so the tolerance is 1e-12 (on quantities of order 1; seen: 0, over 1 s of either)."""
    failed = failing("{time: 0.0, receiver: 1, sender: 3}", path=path,
                     extra=[f"solver.duration={duration}"])
    _, _, a = _simulate(failed, duration)
    _, _, b = _simulate(without_13(path, duration), duration)
    assert b.critic_weights.shape == a.critic_weights.shape  # M = 10 (agents 3, 4) in both
    for name in ("x", "error", "policy", "critic_weights", "actor_weights", "critic_gain_trace",
                 "cost", "bellman_error", "identifier_error"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12, err_msg=name)
    assert not a.critic_weights[:, 0, 0, 3:].any() and not a.actor_weights[:, 0, 0, 3:].any()


def test_lost_features_are_zero_after_the_failure_and_gamma_stays_block_diagonal():
    # agent 1 without its gain reset, which would also clear the lost block (gamma(0) is masked)
    cfg = failing("{time: 0.03, receiver: 1, sender: 3}",
                  extra=["solver.duration=0.06", "solver.compile=false", "agents.1.critic.reset_floor=0"])
    ex, r, traj = _simulate(cfg, 0.06)
    t = traj.times
    after, before = t >= 0.03 - 1e-12, t < 0.03 - 1e-12
    lost = slice(3, 6)  # agent 1's e_3 block: e3_1^2, e3_1 e3_2, e3_2^2
    assert traj.actor_weights[before][:, 0, 0, lost].any()
    assert not traj.critic_weights[after][:, 0, 0, lost].any()
    assert not traj.actor_weights[after][:, 0, 0, lost].any()
    gain = ex.loop.layout.unpack(r.states[-1])["critic_gain"][0, 0]
    assert not gain[lost].any() and not gain[:, lost].any()  # block-diagonal, as padding
    assert bool((torch.diagonal(gain)[:3] > 0).all())  # the live block goes on
    # e_1 = (a_10 + d_1) x_1 - a_13 x_3 before, x_1 after (d_1 = 0, a_10 = 1)
    np.testing.assert_array_equal(traj.error[after][:, 0, 0], traj.x[after][:, 0, 0])
    assert not np.array_equal(traj.error[before][:, 0, 0], traj.x[before][:, 0, 0])


@pytest.mark.parametrize("interrupt_after", [3, 8])  # records of 10 ms: before / after the failure
def test_resume_across_a_failure_is_bitwise(tmp_path, interrupt_after):
    from test_resume import assert_same_trajectory, stop_after

    from aci.api import run

    cfg = failing("{time: 0.05, receiver: 1, sender: 3}",
                  extra=["solver.duration=0.1", "solver.chunk=0.02", "solver.checkpoint_every=1",
                         "solver.compile=false"])
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    assert run(cfg, part, quiet=True, figures=False, stop=stop_after(interrupt_after)).summary["interrupted"]
    assert run(cfg, part, quiet=True, figures=False, resume=True).summary["status"] == "complete"
    assert_same_trajectory(whole, part)


def test_summary_tensorboard_and_figures_show_the_failures(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from aci.api import run
    from aci.figures import FAILURE_STYLE, figure_options, make_figures
    from aci.trajectory import Trajectory

    cfg = failing("{time: 0.02, receiver: 1, sender: 3}",
                  extra=["solver.duration=0.05", "solver.compile=false"])
    summary = run(cfg, tmp_path, quiet=True, figures=False).summary
    assert summary["network"]["failures"] == [{"time": 0.02, "receiver": 1, "sender": 3}]
    acc = EventAccumulator(str(tmp_path), size_guidance={"tensors": 0})
    acc.Reload()
    assert "network/failures/text_summary" in acc.Tags()["tensors"]
    def is_failure(line):
        color = line.get_color()
        return isinstance(color, str) and color == FAILURE_STYLE["color"]

    options = figure_options(cfg, Graph.from_config(cfg))
    assert options["failure_times"] == [0.02]
    options["failure_times"] = [0.02, 0.04]
    figs = make_figures(Trajectory.load(tmp_path / "trajectory.npz"), Graph.from_config(cfg), **options)
    for name in ("states", "value_weights"):
        for ax in (a for a in figs[name].axes if a.get_visible() and a.lines):
            marks = [line.get_xdata()[0] for line in ax.lines if is_failure(line)]
            assert marks == [0.02, 0.04], name
    assert not [line for ax in figs["controls"].axes for line in ax.lines if is_failure(line)]


def test_compiled_runs_read_the_graph_after_the_failure():
    """The compiled multi-step loop copies the tensors it reads at its trace; a failure rewrites
    the graph's buffers in place, and the loop must refresh its copies (their version counters).
    Without that the compiled run went on with the old graph (max |x| difference 0.87 at 1 s)."""
    cfg = failing("{time: 0.1, receiver: 1, sender: 3}", path=EXTRAPOLATION,
                  extra=["solver.duration=0.2"])
    from aci.experiment import build

    eager = build(cfg).simulate(duration=0.2, compile=False).states
    compiled = build(cfg).simulate(duration=0.2, compile=True).states
    torch.testing.assert_close(compiled, eager, rtol=0, atol=1e-12)  # seen: 0 (rk4_fused)


def test_the_stability_gate_uses_the_graph_after_the_failure():
    """The gate caches its sparse structure (who reads whom) and policy jacobian: a failure
    drops them, so that the next evaluation's gate reads agent 1's new dependencies."""
    from aci.experiment import build

    cfg = failing("{time: 0.05, receiver: 1, sender: 3}", path=EXTRAPOLATION,
                  extra=["solver.duration=0.1", "extrapolation.stability_gate=true"])
    ex = build(cfg)
    gate = ex.loop.gate
    assert gate.dependencies(ex.loop)[0] == [0, 2]
    before = gate.structure(ex.loop)
    ex.simulate(duration=0.1, compile=False)
    assert gate.dependencies(ex.loop)[0] == [0]
    assert gate._structure is not None and gate._structure is not before


@pytest.mark.parametrize("path", [FIVE, EXTRAPOLATION])
def test_after_a_failure_mid_run_the_loop_is_that_of_the_graph_without_the_link(path):
    """The state after a failure at 0.03 s, the lost features zeroed, is a state of the graph
    without the link as it is (same layout: agent 1's 3 features padded to M = 10 there, its lost
    ones 0 here; gamma's lost rows and columns 0 as padding's): the right-hand side, and under
    extrapolation the least-squares evaluation, must equal that graph's there (seen: bitwise
    equal; the tolerance allows another order of sums in another block layout)."""
    from aci.experiment import build

    cfg = failing("{time: 0.03, receiver: 1, sender: 3}", path=path,
                  extra=["solver.duration=0.04", "solver.compile=false"])
    ex = build(cfg)
    y = ex.simulate(duration=0.04, compile=False).states[-1]
    t = torch.tensor(0.04)
    assert ex.loop.link_failures.epoch == 1
    reduced = build(without_13(path, 0.04)).loop
    assert reduced.layout.slices == ex.loop.layout.slices
    parts = ex.loop.layout.unpack(y)
    mask = reduced.critic.mask.bool()  # a state of the reduced graph: zero off its features
    assert not parts["critic_weights"][:, ~mask].any() and not parts["actor_weights"][:, ~mask].any()
    if "critic_gain" in parts:
        assert not (parts["critic_gain"] * ~(mask[:, :, None] & mask[:, None, :])).any()
    torch.testing.assert_close(ex.loop(t, y), reduced(t, y), rtol=0, atol=1e-13)
    if ex.loop.extrapolation is not None:
        torch.testing.assert_close(ex.loop.evaluate_at_points(parts), reduced.evaluate_at_points(parts),
                                   rtol=0, atol=1e-13)


@pytest.mark.parametrize("time", [0.0, 0.05])
def test_a_failed_link_carries_no_message_whenever_it_fails(time):
    """With message channels, a link failed at ``time`` carries no message from then on: none
    sent on it (attempts stop) and the receiver's view of the sender arrives only relayed. At
    ``t = 0`` no event runs, so the initial state must cut it (seen failing: 26 attempts on
    1 -> 3 in 0.3 s and agent 3's stamp of agent 1 at 0.25 s, fresher than any relay)."""
    from aci.experiment import build

    cfg = load_config(str(ROOT / "configs" / "seven_agents.yaml"),
                      ["solver.compile=false", "network.period=0.01", "network.delay=0.05",
                       f"network.failures=[{{time: {time}, receiver: 3, sender: 1}}]",
                       "solver.duration=0.3"])
    ex = build(cfg)
    assert ex.loop.graph.adjacency[2, 0] > 0 and ex.loop.graph.adjacency[2, 1] > 0  # 3 hears 1 and 2
    final = ex.loop.layout.unpack(ex.simulate(duration=0.3, compile=False).states[-1])
    sent_before = round(time / 0.01)  # messages at 0, 0.01, ..., before the failure
    assert final["channel_alive"][0, 2, 0] == 0
    assert final["channel_attempts"][0, 2, 0] <= sent_before
    # relayed over 1 -> 2 -> 3: two delays (0.1 s) and a message period at most behind
    assert final["view_stamp"][0, 2, 0] <= 0.3 - 2 * 0.05 + 1e-12


def test_the_gauge_and_a_controller_refuse_a_run_with_link_failures(tmp_path):
    """They rebuild the loop on the graph of t = 0, where the final policies (learnt on the
    graph the failure left, agent 1's e_3 block masked out) would be another controller."""
    from aci.api import run
    from aci.controller import Controller, ControllerError
    from aci.gauge import GaugeError, load_run

    run(EXTRAPOLATION, tmp_path / "run", {"solver.duration": 0.02, "solver.compile": False,
                                          "network.failures": [{"time": 0.01, "receiver": 1, "sender": 3}]},
        figures=False)
    with pytest.raises(ControllerError, match="link failures .*agent 1 ceasing to hear agent 3"):
        Controller.from_run(tmp_path / "run")
    with pytest.raises(GaugeError, match="link failures"):
        load_run(tmp_path / "run")


def test_a_controller_of_a_run_with_messages_is_the_policy_on_the_states_it_is_given():
    """The policy maps states to inputs: the run's channels are not part of it."""
    from aci.controller import Controller

    ideal = load_config(EXTRAPOLATION)
    messages = load_config(EXTRAPOLATION, ["network.period=0.01", "network.loss=0.5"])
    rng = np.random.default_rng(0)
    from aci.experiment import build

    Wa = rng.normal(size=(5, 10)) * build(ideal).loop.critic.mask.numpy()
    x = rng.uniform(-2, 2, size=(7, 5, 2))
    np.testing.assert_array_equal(Controller(messages, Wa, Wa).policy(x), Controller(ideal, Wa, Wa).policy(x))
