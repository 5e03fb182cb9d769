"""Random pinned digraphs with a spanning tree from the leader, and configs of agents on them.

:func:`random_graph` draws, from a seed, an adjacency ``A`` (N, N) with ``a_ij = 1`` iff agent i
hears agent j (edge j -> i) and pinning gains ``a_i0`` (N,) in {0, 1}, the conventions of a
config's ``graph:`` block (docs/method.md#graph). Its parameters:

- ``pinned``: how many agents hear the leader (``a_i0 = 1``);
- ``max_in_degree``: ``d_i = sum_j a_ij <= max_in_degree`` for every agent (the pinning is not
  an in-neighbour);
- ``depth``: the graph's depth, exactly. An agent's *distance* is the number of edges on its
  shortest directed path from the leader (a pinned agent is at distance 1, an agent that hears
  only it at 2); the depth is the largest distance, ``max_i dist_i``. ``None`` leaves it free;
- ``cycles``: ``True`` puts at least one directed cycle among the unpinned agents (two unpinned
  agents that hear each other, at least); ``False`` makes the whole graph acyclic (a DAG);
  ``None`` leaves it to the random extra edges.

How: a random order of the agents; its first ``pinned`` agents are pinned, every later agent
hears one earlier agent (its parent), so every agent is reachable from the leader along the tree
(docs/method.md#graph). With ``depth = D`` the next ``D - 1`` agents form a chain from a pinned agent
(distances 2..D) and every other agent's parent is at a distance below D. Then each agent gets up
to ``max_in_degree - 1`` extra in-neighbours, each with probability ``extra_edge``; an extra edge
j -> i is kept only if it respects the bounds: ``dist_j >= dist_i - 1`` (it cannot shorten a
distance, so the depth stays exact) and, without cycles, j before i in the order (the order is
then a topological one). With ``pinned = 1``, no depth and no cycle request, the draws are those
of the scaling benchmark's former generator (benchmarks/networks.py), so its graphs are unchanged.

:func:`network_dict` makes a full config dict (:func:`aci.config.from_dict`) of identical agents
on such a graph, with ``Q_neighbours`` on every edge.
"""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np


class RandomGraphError(ValueError):
    """Generator parameters that no graph satisfies; the message says which and why."""


def _whole(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise RandomGraphError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_parameters(n_agents, pinned, max_in_degree, depth, cycles, extra_edge) -> None:
    """Raise :class:`RandomGraphError` for parameters that no graph satisfies."""
    n = _whole(n_agents, "n_agents", 1)
    p = _whole(pinned, "pinned", 1)
    _whole(max_in_degree, "max_in_degree", 1)
    if p > n:
        raise RandomGraphError(f"pinned = {p} exceeds n_agents = {n}: at most every agent can hear the leader")
    if depth is not None:
        d = _whole(depth, "depth", 1)
        if d == 1 and n > p:
            raise RandomGraphError(
                f"depth = 1 means every agent hears the leader, but only {p} of {n} agents are pinned; "
                f"set pinned = {n} or depth >= 2")
        if d > n - p + 1:
            raise RandomGraphError(
                f"depth = {d} needs at least pinned + depth - 1 = {p + d - 1} agents (a chain of {d - 1} "
                f"unpinned agents below a pinned one), but n_agents = {n}; the deepest graph of {n} agents "
                f"with {p} pinned has depth {n - p + 1}")
    if cycles not in (None, True, False):
        raise RandomGraphError(f"cycles must be True, False or None, got {cycles!r}")
    if cycles:
        if n - p < 2:
            raise RandomGraphError(
                f"a cycle among unpinned agents needs at least 2 unpinned agents; n_agents - pinned = {n - p}")
        if max_in_degree < 2:
            raise RandomGraphError(
                "a cycle among unpinned agents needs max_in_degree >= 2: each agent on it hears its predecessor "
                "on the cycle and must also hear an agent off it, or the cycle is unreachable from the leader")
    if isinstance(extra_edge, bool) or not isinstance(extra_edge, (int, float)) or not 0 <= extra_edge <= 1:
        raise RandomGraphError(f"extra_edge must be a probability in [0, 1], got {extra_edge!r}")


def random_graph(n_agents: int, *, seed=0, pinned: int = 1, max_in_degree: int = 2, depth: int | None = None,
                 cycles: bool | None = None, extra_edge: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """``(adjacency, pinning)``: (N, N) and (N,) float arrays of 0 and 1, drawn from ``seed``.

    Parameters
    ----------
    n_agents : int
        ``N >= 1``.
    seed : int or numpy.random.Generator
        The same seed (or a generator in the same state) gives the same graph.
    pinned : int
        Agents with ``a_i0 = 1``, ``1 <= pinned <= N``.
    max_in_degree : int
        Bound on ``d_i`` (``>= 1``; 1 makes a tree).
    depth : int or None
        The graph's depth exactly (the largest shortest-path distance from the leader; module
        docstring), ``1 <= depth <= N - pinned + 1``, and 1 only when every agent is pinned.
    cycles : bool or None
        ``True``: at least one directed cycle among unpinned agents (needs two of them and
        ``max_in_degree >= 2``); ``False``: acyclic; ``None``: either.
    extra_edge : float
        Probability of each of an agent's ``max_in_degree - 1`` tries at an extra in-neighbour.

    Raises
    ------
    RandomGraphError
        Parameters that no graph satisfies.
    """
    check_parameters(n_agents, pinned, max_in_degree, depth, cycles, extra_edge)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    n = int(n_agents)
    order = rng.permutation(n)
    position = np.empty(n, dtype=np.int64)
    position[order] = np.arange(n)
    level = np.zeros(n, dtype=np.int64)  # the distance from the leader along the tree
    A = np.zeros((n, n))
    pinning = np.zeros(n)
    pinning[order[:pinned]] = 1.0
    level[order[:pinned]] = 1
    for pos in range(pinned, n):
        earlier = order[:pos]
        if depth is None:
            candidates = earlier
        elif pos < pinned + depth - 1:  # the chain: its agent at distance pos - pinned + 2
            candidates = earlier[level[earlier] == pos - pinned + 1]
        else:
            candidates = earlier[level[earlier] < depth]
        parent = candidates[rng.integers(0, len(candidates))]
        A[order[pos], parent] = 1.0
        level[order[pos]] = level[parent] + 1

    def allowed(j: int, i: int) -> bool:
        # j -> i may not shorten i's distance (depth exact), nor point backwards in the order (acyclic)
        return ((depth is None or level[j] >= level[i] - 1)
                and (cycles is not False or position[j] < position[i]))

    if cycles:
        unpinned = np.sort(order[pinned:])
        pairs = [(u, v) for u, v in itertools.combinations(unpinned, 2) if allowed(u, v) and allowed(v, u)]
        u, v = pairs[rng.integers(0, len(pairs))]  # not empty: levels 2..D are all present
        A[u, v] = A[v, u] = 1.0  # each had one in-neighbour, its parent: now at most 2
    for i in range(n):
        for _ in range(max_in_degree - 1):
            if rng.random() < extra_edge:
                j = int(rng.integers(0, n))
                if j != i and (A[i] > 0).sum() < max_in_degree and allowed(j, i):
                    A[i, j] = 1.0
    return A, pinning


def distances_from_leader(adjacency, pinning) -> np.ndarray:
    """Each agent's shortest-path distance from the leader (pinned agents: 1), by breadth-first
    search; ``inf`` for an agent that no directed path reaches."""
    A = np.asarray(adjacency, dtype=float)
    dist = np.full(A.shape[0], np.inf)
    queue = deque(int(i) for i in np.flatnonzero(np.asarray(pinning) > 0))
    dist[list(queue)] = 1
    while queue:
        j = queue.popleft()
        for i in np.flatnonzero(A[:, j] > 0):
            if dist[i] == np.inf:
                dist[i] = dist[j] + 1
                queue.append(int(i))
    return dist


def graph_depth(adjacency, pinning) -> float:
    """``max_i dist_i`` (:func:`distances_from_leader`)."""
    return float(distances_from_leader(adjacency, pinning).max())


def has_cycle(adjacency, agents=None) -> bool:
    """Whether the subgraph on ``agents`` (default: all) has a directed cycle (Kahn's algorithm:
    a cycle is what remains after repeatedly removing agents without in-edges)."""
    A = np.asarray(adjacency) > 0
    keep = np.arange(A.shape[0]) if agents is None else np.asarray(sorted(agents), dtype=np.int64)
    sub = A[np.ix_(keep, keep)]
    indegree = sub.sum(axis=1)
    queue = deque(np.flatnonzero(indegree == 0).tolist())
    removed = 0
    while queue:
        j = queue.popleft()
        removed += 1
        for i in np.flatnonzero(sub[:, j]):
            indegree[i] -= 1
            if indegree[i] == 0:
                queue.append(int(i))
    return removed < len(keep)


def network_dict(adjacency, pinning, *, q_neighbours: float = 0.5, dynamics: dict | None = None,
                 initial_weights="cooperative", x0_spread: float = 2.0, seed: int = 0,
                 name: str = "random_network") -> dict:
    """A config dict (:func:`aci.config.from_dict`) of identical agents on the graph.

    ``dynamics``: the network's ``dynamics:`` block, default ``{kind: paper}`` (docs/method.md#agent);
    ``{kind: linear, A: ..., B: ...}`` for linear agents. Every edge j -> i gets ``Q_ij =
    q_neighbours I``; ``Q_ii = I``, ``R_i = I``; the basis is quadratic with cross terms over each
    neighbourhood; ``initial_weights`` (critic and actor) default to ``cooperative``
    (:mod:`aci.admissible`); ``x0`` uniform in ``[-x0_spread, x0_spread]^n`` from ``seed``.
    Other sections take their defaults; merge what a study needs into the dict.
    """
    A = np.asarray(adjacency, dtype=float)
    dynamics = {"kind": "paper"} if dynamics is None else dict(dynamics)
    n = 2 if dynamics.get("kind", "paper") == "paper" else int(np.asarray(dynamics["A"]).shape[0])
    rng = np.random.default_rng(seed)
    agents = {i + 1: {"x0": rng.uniform(-x0_spread, x0_spread, n).round(6).tolist(),
                      "Q_neighbours": {int(j) + 1: float(q_neighbours) for j in np.flatnonzero(A[i] > 0)}}
              for i in range(A.shape[0])}
    return {
        "name": name, "seed": seed,
        "graph": {"adjacency": A.tolist(), "pinning": np.asarray(pinning, dtype=float).tolist()},
        "dynamics": dynamics,
        "agent_defaults": {"basis": {"kind": "quadratic", "cross_terms": True},
                           "critic": {"initial_weights": initial_weights},
                           "actor": {"initial_weights": initial_weights}},
        "agents": agents,
    }
