"""The cooperative start (SPEC 11.4; Zhang, Lewis, Das, IEEE TAC 56(8), 2011): ``initial_weights:
cooperative`` in aci/admissible.py.

Known answers: the coupling gain on graphs whose L + G eigenvalues are known by hand; the own
block c / (d_i + a_i0) P that makes the actor's policy u_i = -c K e_i, whose linearised network
(aci.check's autograd Jacobian) has the eigenvalues of I (x) A - c (L + G) (x) B K; the six-agent
graph of the any-graph issue, stable only with the gain (u_i = -K e_i and the per-agent lqr start
are not admissible there); heterogeneous agents that need c doubled, and ones no c stabilises.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from conftest import ROOT

from aci.admissible import (
    COUPLING_MARGIN,
    agent_initial_weights,
    cooperative_start,
    coupling_gain,
    lqr,
)
from aci.check import linearised_eigenvalues, linearised_jacobian
from aci.check import main as check_main
from aci.config import ConfigError, from_dict, load_config
from aci.graph import Graph
from aci.random_graphs import network_dict, random_graph
from aci.runner import start_notes

SIX = str(ROOT / "configs" / "six_agents.yaml")
PAPER_A = np.array([[-1.0, 1.0], [-0.5, 4.0]])  # df/dx(0) of SPEC 5's agent: (cos 0 + 2)^2 = 9
PAPER_B = np.array([[0.0], [3.0]])  # g(0)
SIX_ADJACENCY = [[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0],
                 [0, 0, 1, 0, 1, 0], [0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0]]


def largest_real_part(text: str) -> float:
    return float(re.search(r"largest real part ([+-][0-9.e+-]+)", text).group(1))


def ring(n: int, pin: float) -> np.ndarray:
    """L + G of a directed ring (agent i hears i - 1) with every a_i0 = pin: (1 + pin) I - S, S
    the cyclic shift, eigenvalues 1 + pin - exp(2 pi i k / n), min real part pin (k = 0)."""
    return (1 + pin) * np.eye(n) - np.roll(np.eye(n), 1, axis=1)


@pytest.mark.parametrize("matrix, smallest", [
    (np.array([[1.0, 0, 0], [-1, 1, 0], [0, -1, 1]]), 1.0),  # a chain: triangular, lambda = 1
    (np.array([[2.0, -1], [-1, 2]]), 1.0),  # both pinned, hearing each other: 1 and 3
    (np.array([[2.0, -1], [-1, 1]]), (3 - math.sqrt(5)) / 2),  # the pair 1 <-> 3 of five_agents
    (ring(5, 0.3), 0.3),
    (ring(4, 2.0), 2.0),
])
def test_the_coupling_gain_of_hand_known_spectra(matrix, smallest):
    assert coupling_gain(matrix, margin=1.0) == pytest.approx(1 / (2 * smallest), rel=1e-12)
    assert coupling_gain(matrix) == pytest.approx(COUPLING_MARGIN / (2 * smallest), rel=1e-12)


def test_the_five_agent_graph_has_the_pair_s_eigenvalue():
    cfg = load_config(ROOT / "configs" / "five_agents.yaml")
    g = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    assert coupling_gain(g.pinned_laplacian, 1.0) == pytest.approx(1 / (3 - math.sqrt(5)), rel=1e-12)


def test_no_spanning_tree_no_coupling_gain():
    from aci.admissible import InitialWeightsError

    with pytest.raises(InitialWeightsError, match="not reachable from the leader"):
        coupling_gain(np.array([[1.0, -1.0], [-1.0, 1.0]]))  # L without pinning: lambda = 0


def six_agents(weights="cooperative", *overrides):
    return load_config(SIX, [f"agent_defaults.{p}.initial_weights={weights}" for p in ("critic", "actor")]
                       + list(overrides))


def test_own_block_is_the_riccati_solution_scaled_by_c_over_d_plus_a0():
    cfg = six_agents()
    g = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    P, _ = lqr(PAPER_A, PAPER_B, np.eye(2), np.eye(1))
    np.testing.assert_allclose(P, np.diag([0.5, 1.0]), atol=1e-12)  # SPEC 5: V* = 0.5 x1^2 + x2^2
    c = COUPLING_MARGIN / (3 - math.sqrt(5))  # 1.05 / (2 min Re lambda), the pair 4 <-> 5
    for i in range(6):
        for part in ("critic", "actor"):
            w = agent_initial_weights(cfg, g, i, part)
            assert w.source == "cooperative" and w.cooperative.network.c == pytest.approx(c, rel=1e-12)
            slot = g.neighbourhood(i).index(i)
            scale = c / (g.in_degree[i] + g.pinning[i])  # agent 4 hears 3 and 5: d_4 = 2
            expected = np.zeros(len(w.weights))
            expected[3 * slot:3 * slot + 3] = scale * np.array([0.5, 1.0, 0.0])  # squares, then e_1 e_2
            np.testing.assert_allclose(w.weights, expected, atol=1e-12)


def test_the_policy_is_minus_c_K_e_on_the_linearised_network():
    """aci.check's Jacobian of the true loop (autograd through the actor's L_sigma policy) has the
    eigenvalues of I (x) A - c (L + G) (x) B K, the cooperative regulator's loop."""
    cfg = six_agents()
    g = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    start = cooperative_start(cfg, g)
    P, _ = lqr(PAPER_A, PAPER_B, np.eye(2), np.eye(1))
    expected = np.kron(np.eye(6), PAPER_A) - start.c * np.kron(g.pinned_laplacian, PAPER_B @ PAPER_B.T @ P)
    # the matrices, not their eigenvalues: the chain 1 -> 2 -> 3 makes Jordan blocks, whose
    # eigenvalues move by ~(1e-16)^(1/4) under rounding
    np.testing.assert_allclose(linearised_jacobian(cfg), expected, rtol=0, atol=1e-12)
    assert start.largest_real_part == pytest.approx(np.linalg.eigvals(expected).real.max(), abs=1e-9)


def test_the_six_agent_graph_is_admissible_only_with_the_gain(capsys):
    """The issue's graph: lqr (+0.689) and u = -K e (c = 1: +0.113) are not admissible; the
    cooperative start (c = 1.374) is (-0.862)."""
    assert check_main([SIX]) == 0
    out = capsys.readouterr().out
    assert largest_real_part(out) == pytest.approx(-0.8625, abs=1e-3)
    assert "Coupling gain c = 1.374 = 1.05 c_min" in out and "Zhang, Lewis, Das" in out
    lqr_overrides = [f"--set=agent_defaults.{p}.initial_weights=lqr" for p in ("critic", "actor")]
    assert check_main([SIX, *lqr_overrides]) == 1
    assert largest_real_part(capsys.readouterr().out) == pytest.approx(0.6889, abs=1e-3)
    cfg = six_agents()
    g = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    P, _ = lqr(PAPER_A, PAPER_B, np.eye(2), np.eye(1))
    unit_gain = []  # own block P / (d_i + a_i0): u_i = -K e_i, c = 1 below c_min = 1.309
    for i in range(6):
        own = (P / (g.in_degree[i] + g.pinning[i]))[[0, 1, 0], [0, 1, 1]] * [1, 1, 2]
        unit_gain += [f"agents.{i + 1}.{p}.initial_weights={{own: {own.tolist()}}}" for p in ("critic", "actor")]
    eig = linearised_eigenvalues(load_config(SIX, unit_gain))
    assert eig.real.max() == pytest.approx(0.1131, abs=1e-3)


PAIR = {"graph": {"adjacency": [[0, 1], [1, 0]], "pinning": [1, 0]},  # 1 <-> 2, agent 1 pinned
        "identifier": {"kind": "exact"},
        "agent_defaults": {"critic": {"initial_weights": "cooperative"},
                           "actor": {"initial_weights": "cooperative"}}}


def linear_pair(A1, B1, A2, B2) -> dict:
    return {**PAIR, "agents": {1: {"x0": [1.0, 0.0], "dynamics": {"kind": "linear", "A": A1, "B": B1}},
                               2: {"x0": [0.0, 1.0], "Q_neighbours": {1: 0.5},
                                   "dynamics": {"kind": "linear", "A": A2, "B": B2}}}}


def test_heterogeneous_agents_get_c_doubled_until_the_network_is_hurwitz(capsys, tmp_path):
    """Two different linear agents in a cycle (found by a search): at 1.05 c_min the linearised
    network has +0.023, at twice that -0.058; aci.check confirms the doubled start."""
    cfg = from_dict(linear_pair([[-1.3, 0.3], [0.3, 0.0]], [[1.3], [-1.8]],
                                [[-0.5, 0.5], [2.8, -0.3]], [[-0.5], [0.2]]))
    g = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    start = cooperative_start(cfg, g)
    c0 = COUPLING_MARGIN / (3 - math.sqrt(5))
    assert start.doublings == 1 and start.c == pytest.approx(2 * c0, rel=1e-12)
    assert start.tried[0][1] == pytest.approx(0.023, abs=1e-3) and start.largest_real_part < 0
    assert linearised_eigenvalues(cfg).real.max() == pytest.approx(start.largest_real_part, abs=1e-9)
    path = tmp_path / "pair.yaml"
    path.write_text(cfg.to_yaml())
    assert check_main([str(path)]) == 0
    assert "Coupling gain c = 2.749 = 1.05 c_min x 2 (doubled 1 time: the agents differ" in capsys.readouterr().out


def test_agents_no_gain_stabilises_are_one_clear_error():
    data = linear_pair([[0.1, 2.7], [-2.1, 2.7]], [[0.2], [-1.9]], [[-1.1, -0.5], [2.0, -0.5]], [[1.0], [0.2]])
    with pytest.raises(ConfigError) as info:
        from_dict(data)
    message = info.value.messages[0]
    assert message.startswith("agent_defaults.critic.initial_weights (used by agents 1, 2): cooperative: no "
                              "coupling gain makes the linearised network Hurwitz (largest real parts c = "
                              "1.374: +0.3298, c = 2.749: +0.6416")
    assert "c = 87.97: +1.215" in message and "give initial weights by hand" in message


def test_a_non_stabilisable_agent_is_named():
    data = linear_pair([[1.0, 0.0], [0.0, -1.0]], [[0.0], [1.0]], [[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]])
    with pytest.raises(ConfigError, match=r"cooperative: agent 1: the linearisation at the origin is not "
                                          r"stabilisable"):
        from_dict(data)


def test_a_run_notes_the_cooperative_deviation():
    notes = start_notes(six_agents(), "r")
    assert any(line.startswith("initial weights: cooperative for agents [1, 2, 3, 4, 5, 6], a deviation")
               for line in notes)


@pytest.mark.parametrize("seed", range(3))
def test_cooperative_starts_of_identical_agents_pass_on_random_cyclic_graphs(seed):
    """Zhang, Lewis and Das's guarantee: identical (linearised) agents, any spanning tree."""
    A, pin = random_graph(7, seed=seed, pinned=1, max_in_degree=3, cycles=True)
    cfg = from_dict(network_dict(A, pin, q_neighbours=0.5))
    assert linearised_eigenvalues(cfg).real.max() < 0


def test_the_random_graph_study_on_four_graphs():
    """experiments/cooperative_start.py, shortened: cooperative passes everywhere (identical
    linearisations), lqr on the acyclic graphs (block-triangular loop with Hurwitz blocks)."""
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    from cooperative_start import compare

    result = compare(4, seed=0)
    assert [r["cycles"] for r in result["graphs"]] == [True, True, False, False]
    assert all(r["cooperative"] < 0 for r in result["graphs"])
    assert all(r["lqr"] < 0 for r in result["graphs"] if not r["cycles"])
    assert result["summary"]["acyclic"]["lqr_passes"] == 1.0


def test_cooperative_with_an_mlp_basis_is_a_bounded_fit():
    data = {**linear_pair([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]])}
    data["agent_defaults"] = {"basis": {"kind": "mlp", "hidden": [16], "activation": "softplus"},
                              "critic": {"initial_weights": "cooperative"},
                              "actor": {"initial_weights": "cooperative", "bound": 100.0}}
    cfg = from_dict(data)
    g = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    w = agent_initial_weights(cfg, g, 1, "actor")
    assert w.source == "cooperative" and np.linalg.norm(w.weights) <= 50.0
    assert 0 < w.fit_error < 1


@pytest.mark.parametrize("pin, lqr_admissible", [(1.0, True), (0.2, False)])
def test_lqr_on_a_ring_is_covered_by_the_gain_margin_only_when_pinned_enough(pin, lqr_admissible):
    """A directed ring of 3 paper agents, every a_i0 = p, so every d_i + a_i0 = 1 + p: lqr's loop is
    governed by (L + G) / (1 + p), whose smallest real part p / (1 + p) reaches 1/2 at p = 1 (the
    gain margin's guarantee). At p = 0.2 (1/6) the lqr start is not admissible (+2.26); the
    cooperative start is at both."""
    A, pinning = np.roll(np.eye(3), 1, axis=1), np.full(3, pin)
    worst = {w: linearised_eigenvalues(from_dict(network_dict(A, pinning, initial_weights=w))).real.max()
             for w in ("lqr", "cooperative")}
    assert (worst["lqr"] < 0) == lqr_admissible
    assert worst["cooperative"] < 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_identical_agents_spectrum_from_blocks_equals_the_dense_one(seed):
    """``network_largest_real_part`` of identical agents from the blocks ``A - c lambda_k B K``
    (``lambda_k`` of ``L + G``) equals the dense ``N n x N n`` eigenvalues' to 1e-5, on random
    graphs with cycles, at the coupling gain and at a gain that leaves the loop unstable. Not to
    rounding: ``L + G`` of these graphs has repeated eigenvalues (agents of equal in-degree on a
    tree), a defective network loop, whose eigenvalues a dense solver finds only to about
    ``eps^(1/k)`` for a Jordan block of size ``k`` (1e-5 for ``k = 3``; seed 1 differs by 8e-7)."""
    from aci.admissible import network_largest_real_part

    A_graph, pinning = random_graph(12, seed=seed, pinned=2, max_in_degree=3, cycles=True)
    g = Graph(A_graph, pinning)
    P, _ = lqr(PAPER_A, PAPER_B, np.eye(2), np.eye(1))
    BK = PAPER_B @ (PAPER_B.T @ P)
    c_min = coupling_gain(g.pinned_laplacian, margin=1.0)
    spectrum = np.linalg.eigvals(g.pinned_laplacian)
    for c in (COUPLING_MARGIN * c_min, 0.05 * c_min):
        dense = network_largest_real_part([PAPER_A] * 12, [BK] * 12, g.pinned_laplacian, c)
        blocks = network_largest_real_part([PAPER_A] * 12, [BK] * 12, g.pinned_laplacian, c, spectrum)
        assert abs(dense - blocks) <= 1e-5, (c, dense, blocks)
    assert network_largest_real_part([PAPER_A] * 12, [BK] * 12, g.pinned_laplacian, 0.05 * c_min) > 0
