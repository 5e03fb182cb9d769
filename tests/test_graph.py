"""Graph quantities of docs/method.md#graph: Laplacian, reachability, neighbourhoods, Upsilon, tables."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from conftest import FIVE_AGENT_ADJACENCY, FIVE_AGENT_PINNING

from aci.graph import Graph, GraphError


def pinned_laplacian(A, a0):
    """``L + A0`` computed here from the definition, independently of :class:`Graph`."""
    A = np.asarray(A, dtype=float)
    return np.diag(A.sum(axis=1)) - A + np.diag(np.asarray(a0, dtype=float))


def random_reachable_graph(rng, n_agents, density=0.4):
    """A random weighted digraph in which every agent is reachable from the leader."""
    while True:
        A = (rng.random((n_agents, n_agents)) < density) * rng.uniform(0.2, 3.0, (n_agents,) * 2)
        np.fill_diagonal(A, 0.0)
        a0 = (rng.random(n_agents) < 0.3) * rng.uniform(0.5, 2.0, n_agents)
        try:
            return Graph(A, a0)
        except GraphError:
            continue


# (adjacency, pinning, unreachable agents numbered from 1)
HAND_MADE = {
    "single pinned": ([[0]], [1], []),
    "single unpinned": ([[0]], [0], [1]),
    "chain 1->2->3": ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [1, 0, 0], []),
    # a_12 = 1: agent 1 hears 2 (edge 2->1), so information flows away from 2 and 3.
    "reversed chain": ([[0, 1, 0], [0, 0, 1], [0, 0, 0]], [1, 0, 0], [2, 3]),
    "unpinned cycle": ([[0, 1, 0], [0, 0, 1], [1, 0, 0]], [0, 0, 0], [1, 2, 3]),
    "pinned cycle": ([[0, 1, 0], [0, 0, 1], [1, 0, 0]], [0, 0.5, 0], []),
    "detached pair": ([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]],
                      [1, 0, 0, 0], [3, 4]),
    "long path, weights": ([[0, 0, 0, 0, 0], [2.5, 0, 0, 0, 0], [0, 0.3, 0, 0, 0],
                            [0, 0, 4.0, 0, 0], [0, 0, 0, 0.1, 0]], [0.2, 0, 0, 0, 0], []),
    "hears unreachable only": ([[0, 0, 0], [0, 0, 1], [0, 0, 0]], [1, 0, 0], [2, 3]),
    "paper five agents": (FIVE_AGENT_ADJACENCY, FIVE_AGENT_PINNING, []),
    "paper five, no pinning of 2": (FIVE_AGENT_ADJACENCY, [1, 0, 0, 0, 0], [2, 5]),
}


# L of the paper's five-agent graph (SPEC section 6), listed by hand: row i has d_i on the
# diagonal and -a_ij where agent i hears j (N_1 = {3}, N_2 = {}, N_3 = {1}, N_4 = {1}, N_5 = {2}).
FIVE_AGENT_LAPLACIAN = np.array([
    [1, 0, -1, 0, 0],
    [0, 0, 0, 0, 0],
    [-1, 0, 1, 0, 0],
    [-1, 0, 0, 1, 0],
    [0, -1, 0, 0, 1],
], dtype=float)


def laplacian_from_edges(n_agents, edges):
    """``L`` built edge by edge: an edge j -> i of weight w adds w to L_ii and -w to L_ij."""
    L = np.zeros((n_agents, n_agents))
    for j, i, w in edges:
        L[i, i] += w
        L[i, j] -= w
    return L


def test_laplacian_rows_sum_to_zero():
    L = Graph(FIVE_AGENT_ADJACENCY, FIVE_AGENT_PINNING).laplacian
    np.testing.assert_array_equal(L, FIVE_AGENT_LAPLACIAN)
    np.testing.assert_array_equal(L.sum(axis=1), 0.0)  # integers: exact


def test_laplacian_rows_sum_to_zero_from_edge_lists(rng):
    """Random graphs given as edge lists (a spanning tree from the leader, plus extra edges);
    the adjacency handed to Graph is filled from the same list, L is built edge by edge."""
    for n_agents in (2, 4, 7, 12):
        order = rng.permutation(n_agents)  # order[0] is pinned; each later agent hears an earlier one
        edges = [(int(order[rng.integers(0, k)]), int(order[k]), float(rng.uniform(0.2, 3.0)))
                 for k in range(1, n_agents)]
        for _ in range(n_agents):
            j, i = rng.choice(n_agents, 2, replace=False)
            if all((a, b) != (int(j), int(i)) for a, b, _ in edges):
                edges.append((int(j), int(i), float(rng.uniform(0.2, 3.0))))
        A = np.zeros((n_agents, n_agents))
        for j, i, w in edges:
            A[i, j] = w  # a_ij > 0: agent i hears j
        pinning = np.zeros(n_agents)
        pinning[order[0]] = 1.0
        L = Graph(A, pinning).laplacian
        # Sums of at most 12 weights of order 1, in another order: a few ulps.
        np.testing.assert_allclose(L, laplacian_from_edges(n_agents, edges), rtol=0, atol=1e-13)
        np.testing.assert_allclose(L.sum(axis=1), 0.0, rtol=0, atol=1e-12)
        # and the columns need not sum to zero: L is not symmetric for a digraph.
        assert np.abs(L.sum(axis=0)).max() > 0.1


def test_laplacian_rows_sum_to_zero_random(rng):
    for n_agents in (2, 4, 7, 12):
        g = random_reachable_graph(rng, n_agents)
        # Sums of at most 12 weights of order 1: a few ulps.
        np.testing.assert_allclose(g.laplacian.sum(axis=1), 0.0, atol=1e-12)


@pytest.mark.parametrize("name", list(HAND_MADE))
def test_reachability_iff_nonsingular(name):
    A, a0, unreachable = HAND_MADE[name]
    M = pinned_laplacian(A, a0)
    singular = np.linalg.matrix_rank(M) < M.shape[0]
    # The equivalence of docs/method.md#graph, checked on the definition itself.
    assert singular == bool(unreachable)
    if unreachable:
        with pytest.raises(GraphError) as info:
            Graph(A, a0)
        msg = str(info.value)
        listed = re.search(r"agents (\[[\d, ]*\])", msg)
        assert listed is not None, msg
        assert listed.group(1) == str(unreachable), msg
    else:
        g = Graph(A, a0)
        assert g.unreachable_agents() == []
        np.testing.assert_array_equal(g.pinned_laplacian, M)
        # Nonsingular with a margin: the smallest singular value is far above rounding.
        assert np.linalg.svd(g.pinned_laplacian, compute_uv=False).min() > 1e-6


@pytest.mark.parametrize("A, a0, fragment", [
    ([[1.0]], [1.0], "self-loops"),
    ([[0, -1], [1, 0]], [1, 0], "non-negative"),
    ([[0, 1], [1, 0]], [-1, 0], "non-negative"),
    ([[0, 1, 0]], [1], "square"),
    ([[0, 1], [1, 0]], [1, 0, 0], "one gain per agent"),
    ([[0, 1], [1]], [1, 0], r"the rows differ in length \(row 2 has 1 entry\)"),
])
def test_malformed_graphs_are_rejected(A, a0, fragment):
    with pytest.raises(GraphError, match=fragment):
        Graph(A, a0)


def test_five_agent_neighbourhoods(five_agent_graph):
    g = five_agent_graph
    # Hand-listed from docs/method.md#five-agent-network, 0-based: N_1={3}, N_2={}, N_3={1}, N_4={1}, N_5={2}.
    in_neighbours = [[2], [], [0], [0], [1]]
    neighbourhoods = [[0, 2], [1], [0, 2], [0, 3], [1, 4]]
    # {i} | N_i | N_j for j in N_i: e.g. agent 4 hears 1, who hears 3.
    two_hop = [[0, 2], [1], [0, 2], [0, 2, 3], [1, 4]]
    assert [g.in_neighbours(i) for i in range(5)] == in_neighbours
    assert [g.neighbourhood(i) for i in range(5)] == neighbourhoods
    assert [g.two_hop(i) for i in range(5)] == two_hop
    np.testing.assert_array_equal(g.in_degree, [1, 0, 1, 1, 1])
    assert g.max_neighbourhood == 2
    np.testing.assert_array_equal(g.neighbourhood_sizes, [2, 1, 2, 2, 2])


def test_five_agent_local_errors(five_agent_graph):
    x = torch.randn(3, 5, 2)
    e = five_agent_graph.upsilon(x)
    x1, x2, x3, x4, x5 = x.unbind(-2)
    # docs/method.md#five-agent-network: e_1 = 2x_1 - x_3, e_2 = x_2, e_3 = x_3 - x_1, e_4 = x_4 - x_1, e_5 = x_5 - x_2.
    expected = torch.stack([2 * x1 - x3, x2, x3 - x1, x4 - x1, x5 - x2], dim=-2)
    # Two or three float64 operations on O(1) numbers.
    torch.testing.assert_close(e, expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize("n_agents, n_states", [(1, 1), (3, 2), (6, 3), (10, 2)])
def test_upsilon_is_kronecker_product(rng, n_agents, n_states):
    for _ in range(3):
        g = random_reachable_graph(rng, n_agents)
        y = torch.randn(4, n_agents, n_states)
        M = torch.kron(torch.as_tensor(g.pinned_laplacian), torch.eye(n_states))
        expected = (M @ y.reshape(4, -1, 1)).reshape(4, n_agents, n_states)
        got = g.operators().upsilon(y)
        # Sums of <= 10 products of O(1) numbers, in a different order: 1e-12 covers rounding.
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
        # The batch axis is free: extra leading axes give the same result.
        got2 = g.operators().upsilon(y.reshape(2, 2, n_agents, n_states))
        torch.testing.assert_close(got2.reshape(4, n_agents, n_states), got, rtol=0, atol=0)


@pytest.mark.parametrize("n_agents", [1, 4, 8])
def test_gather_neighbourhood_order_and_padding(rng, n_agents, five_agent_graph):
    graphs = [random_reachable_graph(rng, n_agents) for _ in range(3)]
    if n_agents == 4:
        graphs.append(five_agent_graph)
    for g in graphs:
        N = g.n_agents
        y = torch.randn(3, N, 2)
        out = g.operators().gather_neighbourhood(y)
        assert out.shape == (3, N, g.max_neighbourhood, 2)
        for i in range(N):
            hood = sorted({i, *g.in_neighbours(i)})
            # Pure indexing: exact.
            torch.testing.assert_close(out[:, i, : len(hood)], y[:, hood], rtol=0, atol=0)
            assert torch.all(out[:, i, len(hood):] == 0)


def test_policy_coefficients(rng, five_agent_graph):
    # Asymmetric weights, so that a_ij and a_ji differ and a_ji = 0 happens for j in N_i.
    A = np.array([[0, 2.0, 0, 0.5], [0, 0, 3.0, 0], [1.5, 0, 0, 0], [0.7, 0, 0, 0]])
    a0 = np.array([1.0, 0.0, 0.25, 0.0])
    graphs = [Graph(A, a0), five_agent_graph] + [random_reachable_graph(rng, 6) for _ in range(3)]
    for g in graphs:
        ops = g.operators()
        for table in (g.policy_coefficients, ops.policy_coefficients.numpy()):
            for i in range(g.n_agents):
                hood = g.neighbourhood(i)
                expected = np.zeros(g.max_neighbourhood)
                for slot, j in enumerate(hood):
                    if j == i:
                        expected[slot] = g.pinning[i] + g.adjacency[i].sum()
                    else:
                        expected[slot] = -g.adjacency[j, i]  # a_ji: how strongly j hears i
                np.testing.assert_array_equal(table[i], expected)
    # Spot checks by hand on the first graph (0-based): agent 0 hears 1 and 3; 1 does not hear 0,
    # 3 hears 0 with 0.7. So the slots of 0 are [a_00 + d_0, -a_10, -a_30] = [3.5, 0, -0.7].
    np.testing.assert_array_equal(Graph(A, a0).policy_coefficients[0], [3.5, -0.0, -0.7])
    # Agent 2 hears 0 (a_20 = 1.5), 0 does not hear 2: slots of 0 and 2 are [-a_02, a_20 + d_2], padded.
    np.testing.assert_array_equal(Graph(A, a0).policy_coefficients[2], [0.0, 1.75, 0.0])
