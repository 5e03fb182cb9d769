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


def without_13(duration=1.0):
    """configs/five_agents_extrapolation.yaml with a_13 = 0, agent 1's Q_13 dropped and its
    initial actor weights over its one block."""
    from aci.config import apply_overrides, from_dict, load_raw

    raw = apply_overrides(load_raw(EXTRAPOLATION), [f"solver.duration={duration}"])
    raw["graph"]["adjacency"][0][2] = 0
    raw["agents"][1]["Q_neighbours"] = {}
    raw["agents"][1]["actor"]["initial_weights"] = [0.5, 1, 0]
    return from_dict(raw)


def test_a_failure_at_t0_equals_the_graph_without_the_link():
    """1 s of the extrapolation config with agent 1 ceasing to hear agent 3 at t = 0, against the
    graph with a_13 = 0, agent 1's Q_13 dropped and its basis over S_1 = {1} (3 features, the
    first 3 of the 6 it has over {1, 3}: its own block comes first). Every product and sum is
    the same, and the masked features add exact zeros; what may differ is the order of sums in
    the batched quadratic basis of another block layout, so the tolerance is 1e-12 (on
    quantities of order 1, after 1000 steps with 10 least-squares evaluations; seen: 0)."""
    failed = failing("{time: 0.0, receiver: 1, sender: 3}", path=EXTRAPOLATION,
                     extra=["solver.duration=1.0"])
    _, _, a = _simulate(failed, 1.0)
    _, _, b = _simulate(without_13(), 1.0)
    assert b.critic_weights.shape == a.critic_weights.shape  # M = 10 (agents 3, 4) in both
    for name in ("x", "error", "policy", "critic_weights", "actor_weights", "cost", "bellman_error"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12, err_msg=name)
    assert not a.critic_weights[:, 0, 0, 3:].any() and not a.actor_weights[:, 0, 0, 3:].any()


def test_lost_features_are_zero_after_the_failure_and_gamma_stays_block_diagonal():
    cfg = failing("{time: 0.03, receiver: 1, sender: 3}",
                  extra=["solver.duration=0.06", "solver.compile=false"])
    ex, r, traj = _simulate(cfg, 0.06)
    t = traj.times
    after, before = t >= 0.03 - 1e-12, t < 0.03 - 1e-12
    lost = slice(3, 6)  # agent 1's e_3 block: e3_1^2, e3_1 e3_2, e3_2^2
    assert traj.actor_weights[before][:, 0, 0, lost].any()
    assert not traj.critic_weights[after][:, 0, 0, lost].any()
    assert not traj.actor_weights[after][:, 0, 0, lost].any()
    gain = ex.loop.layout.unpack(r.states[-1])["critic_gain"][0, 0]
    assert not gain[lost].any() and not gain[:, lost].any() and gain[:3, :3].abs().min() >= 0
    assert bool((torch.diagonal(gain)[:3] > 0).all())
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
