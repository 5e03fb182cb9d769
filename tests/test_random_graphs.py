"""The random-graph generator (aci/random_graphs.py): its invariants over seeds and parameters.

A spanning tree from the leader (aci.graph.Graph accepts the graph), the in-degree bound, the
depth exactly as asked, a cycle among unpinned agents where asked and none where forbidden, the
same graph for the same seed, and a clear error for each impossible parameter.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aci.config import from_dict
from aci.graph import Graph
from aci.random_graphs import (
    RandomGraphError,
    distances_from_leader,
    graph_depth,
    has_cycle,
    network_dict,
    random_graph,
)


@st.composite
def parameters(draw):
    """Feasible generator parameters: depth within reach, a cycle only where one fits."""
    n = draw(st.integers(1, 14))
    pinned = draw(st.integers(1, n))
    max_in_degree = draw(st.integers(1, 4))
    if n == pinned:
        depth = draw(st.sampled_from([None, 1]))
    else:
        depth = draw(st.one_of(st.none(), st.integers(2, n - pinned + 1)))
    can_cycle = n - pinned >= 2 and max_in_degree >= 2
    cycles = draw(st.sampled_from([None, False, True] if can_cycle else [None, False]))
    return dict(n_agents=n, pinned=pinned, max_in_degree=max_in_degree, depth=depth, cycles=cycles,
                extra_edge=draw(st.sampled_from([0.0, 0.5, 1.0])), seed=draw(st.integers(0, 2**32 - 1)))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(parameters())
def test_generated_graphs_keep_every_invariant(p):
    A, pin = random_graph(**p)
    n = p["n_agents"]
    assert A.shape == (n, n) and pin.shape == (n,)
    assert set(np.unique(A)) <= {0.0, 1.0} and set(np.unique(pin)) <= {0.0, 1.0}
    assert np.all(np.diag(A) == 0)
    Graph(A, pin)  # raises GraphError when an agent is unreachable from the leader
    assert np.all(np.isfinite(distances_from_leader(A, pin)))
    assert pin.sum() == p["pinned"]
    assert A.sum(axis=1).max() <= p["max_in_degree"]
    if p["depth"] is not None:
        assert graph_depth(A, pin) == p["depth"]
    unpinned = np.flatnonzero(pin == 0)
    if p["cycles"] is True:
        assert has_cycle(A, unpinned)
    if p["cycles"] is False:
        assert not has_cycle(A)
    B, pin_b = random_graph(**p)
    assert np.array_equal(A, B) and np.array_equal(pin, pin_b)  # same seed, same graph


def test_seeds_give_different_graphs():
    graphs = {random_graph(8, seed=s, pinned=2, max_in_degree=3)[0].tobytes() for s in range(20)}
    assert len(graphs) > 15


def test_a_generator_in_the_same_state_gives_the_same_graph():
    a = random_graph(9, seed=np.random.default_rng(5), depth=4, cycles=True)
    b = random_graph(9, seed=np.random.default_rng(5), depth=4, cycles=True)
    assert np.array_equal(a[0], b[0])


def test_the_deepest_graph_is_a_chain():
    A, pin = random_graph(6, seed=3, pinned=1, depth=6, max_in_degree=1)
    assert graph_depth(A, pin) == 6 and A.sum() == 5
    assert sorted(distances_from_leader(A, pin)) == [1, 2, 3, 4, 5, 6]


def test_cycle_check_knows_hand_made_graphs():
    two_cycle = np.array([[0, 1, 0], [1, 0, 0], [1, 0, 0]])  # 1 <-> 2, 3 hears 1
    assert has_cycle(two_cycle) and has_cycle(two_cycle, [0, 1]) and not has_cycle(two_cycle, [0, 2])
    chain = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert not has_cycle(chain)
    three_cycle = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    assert has_cycle(three_cycle) and not has_cycle(three_cycle, [0, 1])


def test_distances_on_the_five_agent_graph():
    A = np.array([[0, 0, 1, 0, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0, 1, 0, 0, 0]])
    pin = np.array([1, 1, 0, 0, 0])
    np.testing.assert_array_equal(distances_from_leader(A, pin), [1, 1, 2, 2, 2])
    assert graph_depth(A, pin) == 2
    assert distances_from_leader(A, [0, 0, 0, 0, 1])[0] == np.inf


@pytest.mark.parametrize("kwargs, message", [
    (dict(n_agents=0), "n_agents must be an integer >= 1"),
    (dict(n_agents=3.0), "n_agents must be an integer"),
    (dict(n_agents=3, pinned=0), "pinned must be an integer >= 1"),
    (dict(n_agents=3, pinned=4), "pinned = 4 exceeds n_agents = 3"),
    (dict(n_agents=3, max_in_degree=0), "max_in_degree must be an integer >= 1"),
    (dict(n_agents=3, depth=0), "depth must be an integer >= 1"),
    (dict(n_agents=5, pinned=2, depth=5), "depth = 5 needs at least pinned + depth - 1 = 6 agents"),
    (dict(n_agents=3, pinned=1, depth=1), "depth = 1 means every agent hears the leader"),
    (dict(n_agents=3, pinned=2, cycles=True), "needs at least 2 unpinned agents"),
    (dict(n_agents=4, max_in_degree=1, cycles=True), "needs max_in_degree >= 2"),
    (dict(n_agents=4, cycles="yes"), "cycles must be True, False or None"),
    (dict(n_agents=4, extra_edge=1.5), "extra_edge must be a probability"),
    (dict(n_agents=True), "n_agents must be an integer"),
])
def test_impossible_parameters_are_clear_errors(kwargs, message):
    with pytest.raises(RandomGraphError, match=message.replace("+", r"\+").replace("(", r"\(")):
        random_graph(**kwargs)


def test_the_deepest_feasible_depth_is_accepted():
    A, pin = random_graph(5, seed=0, pinned=2, depth=4)
    assert graph_depth(A, pin) == 4


def test_network_dict_is_a_valid_config_with_q_on_every_edge():
    A, pin = random_graph(6, seed=2, pinned=2, max_in_degree=2, cycles=True)
    data = network_dict(A, pin, q_neighbours=0.3, initial_weights=1.0)
    cfg = from_dict(data)
    assert cfg.n_agents == 6 and cfg.dynamics.kind == "paper"
    for i, agent in enumerate(cfg.agents):
        assert set(agent.Q_neighbours) == {int(j) + 1 for j in np.flatnonzero(A[i])}
        assert all(q == 0.3 for q in agent.Q_neighbours.values())
    linear = network_dict(A, pin, dynamics={"kind": "linear", "A": [[0.0, 1.0], [0.0, 0.0]],
                                            "B": [[0.0], [1.0]]}, initial_weights=1.0)
    assert from_dict(linear).dynamics.kind == "linear"
