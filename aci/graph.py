"""Communication graph of the network (paper Sec. II, docs/method.md#graph).

Agents are numbered ``0..N-1`` in code (``1..N`` in the paper); the leader is the origin and is not
an agent of the graph. ``adjacency[i, j] = a_ij > 0`` iff agent ``i`` hears agent ``j`` (edge j -> i).

Besides the textbook matrices the graph precomputes padded index tables, so that every per-agent
operation of the closed loop is a gather over at most ``K`` neighbourhood slots instead of a Python
loop or a dense ``N x N`` product:

- ``in_index``/``in_weight`` (N, K_in): the in-neighbours ``j`` of ``i`` and ``a_ij`` (padding has
  weight 0), for ``Upsilon``.
- ``neighbourhood_index`` (N, K): agent ``i``'s critic support ``S_i`` (by default
  ``sorted({i} | N_i)``), padded with ``N`` (a zero row appended to the gathered tensor), the slot
  order of ``E_i``.
- ``policy_coefficients`` (N, K): the coefficients of ``L_sigma_i`` per slot: ``a_i0 + d_i`` at the
  slot of ``i`` and ``-a_ji`` at the slot of every other ``j`` in ``S_i``.

The critic support ``S_i`` (docs/method.md#critic-support) is the set of agents whose errors make
up ``E_i``. It always contains ``{i} | N_i``, the agents of ``r_i``; ``support: extended`` widens
it to every agent upstream of ``i`` (with a directed path to ``i``), ``support: h`` to the agents
within ``h`` hops upstream. Outside ``{i} | N_i`` a slot carries no cost weight; it lets the
critic represent a value that depends on more errors, such as the LQ graphical game's.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from .values import ConfigError, as_array


class GraphError(ValueError):
    """A graph that violates docs/method.md#graph (self-loops, negative weights, unreachable agents)."""


def ragged_rows(rows) -> str | None:
    """Which rows of a nested-list adjacency matrix keep it from being square, or None.

    ``None`` also where ``rows`` is not a list of lists at all (the array checks say what it is);
    otherwise each row that is not a list of ``N`` entries (``N`` the number of rows) is named,
    numbered from 1 as the agents are.
    """
    if not isinstance(rows, (list, tuple)) or not rows:
        return None
    lengths = [len(r) if isinstance(r, (list, tuple)) else None for r in rows]
    if all(k is None for k in lengths) or len(set(lengths)) == 1:
        return None
    n = len(rows)
    listed = ", ".join(f"row {i + 1} has {k} entr{'y' if k == 1 else 'ies'}" if k is not None
                       else f"row {i + 1} is {rows[i]!r}, not a list"
                       for i, k in enumerate(lengths) if k != n)
    return (f"the rows differ in length ({listed}); a square N x N matrix of N = {n} rows needs "
            f"{n} entries in each (row i: a_ij, how strongly agent i hears agent j)")


SUPPORTS = ("neighbourhood", "extended")
"""The named critic supports; an integer ``h >= 1`` is the ``h``-hop upstream set."""


class Graph:
    """A pinned digraph with its Laplacian, neighbourhoods and the ``Upsilon`` operator.

    Parameters
    ----------
    adjacency : array (N, N)
        ``a_ij >= 0``, zero diagonal.
    pinning : array (N,)
        Pinning gains ``a_i0 >= 0``.
    supports : sequence of N, or one, support specs, optional
        Agent ``i``'s critic support ``S_i`` (:meth:`support_of`): ``neighbourhood`` (the
        default, ``sorted({i} | N_i)``), ``extended`` (:meth:`upstream`) or an integer number of
        hops ``h >= 1``. A single spec applies to every agent.
    """

    def __init__(self, adjacency, pinning, supports=None):
        ragged = ragged_rows(adjacency)
        if ragged:
            raise GraphError(f"adjacency: {ragged}")
        A = np.asarray(adjacency, dtype=float)
        a0 = np.asarray(pinning, dtype=float).reshape(-1)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise GraphError(f"adjacency must be a square N x N matrix, got shape {A.shape}")
        n = A.shape[0]
        if n == 0:
            raise GraphError("the graph needs at least one agent")
        if a0.shape != (n,):
            raise GraphError(f"pinning must have one gain per agent ({n}), got {a0.shape[0]}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(a0))):
            raise GraphError("adjacency and pinning must be finite")
        loops = [i + 1 for i in range(n) if A[i, i] != 0]
        if loops:
            raise GraphError(f"self-loops are not allowed (a_ii != 0 for agents {loops})")
        if (A < 0).any() or (a0 < 0).any():
            raise GraphError("edge weights and pinning gains must be non-negative")
        self.adjacency = A
        self.pinning = a0
        self._in_degree = A.sum(axis=1)  # read per agent: an N x N sum each time would be O(N^2)
        unreachable = self.unreachable_agents()
        if unreachable:
            raise GraphError(
                "every agent must be reachable from the leader along directed edges; agents "
                f"{unreachable} (numbered from 1) are not. Pin one of them (pinning > 0) or add an "
                "edge into them from a reachable agent."
            )
        if supports is None or isinstance(supports, (str, int)):
            supports = [supports] * n
        supports = list(supports)
        if len(supports) != n:
            raise GraphError(f"supports: expected one support per agent ({n}), got {len(supports)}")
        self.support_specs = ["neighbourhood" if s is None else s for s in supports]
        self.supports = [self.support_of(i, s) for i, s in enumerate(self.support_specs)]
        self._build_tables()

    @classmethod
    def from_config(cls, cfg) -> Graph:
        """The graph of an :class:`~aci.config.ExperimentConfig`, with each agent's
        ``basis.support``."""
        return cls(cfg.graph.adjacency, cfg.graph.pinning,
                   supports=[a.basis.support for a in cfg.agents] if cfg.agents else None)

    # ----------------------------------------------------------------- textbook quantities
    @property
    def n_agents(self) -> int:
        return self.adjacency.shape[0]

    @property
    def in_degree(self) -> np.ndarray:
        """``d_i = sum_j a_ij``."""
        return self._in_degree

    @property
    def laplacian(self) -> np.ndarray:
        """``L = D - A``."""
        return np.diag(self.in_degree) - self.adjacency

    @property
    def pinned_laplacian(self) -> np.ndarray:
        """``L + A0``; nonsingular iff every agent is reachable from the leader."""
        return self.laplacian + np.diag(self.pinning)

    def in_neighbours(self, i: int) -> list[int]:
        """``N_i = {j : a_ij > 0}``, sorted (0-based)."""
        return [int(j) for j in np.flatnonzero(self.adjacency[i] > 0)]

    def neighbourhood(self, i: int) -> list[int]:
        """``sorted({i} | N_i)``: the agents whose errors make up ``E_i``."""
        return sorted({i, *self.in_neighbours(i)})

    def upstream(self, i: int, hops: int | None = None) -> list[int]:
        """``i`` and the agents with a directed path to ``i`` of at most ``hops`` edges (every
        path when ``hops`` is None: the extended neighbourhood), sorted (0-based).

        ``upstream(i, 1) == neighbourhood(i)``; ``upstream(i, 2)`` adds the in-neighbours of
        ``N_i``, the agents of :meth:`two_hop`.
        """
        seen, frontier, depth = {i}, [i], 0
        while frontier and (hops is None or depth < hops):
            frontier = [j for k in frontier for j in self.in_neighbours(k) if j not in seen]
            seen.update(frontier)
            depth += 1
        return sorted(seen)

    def support_of(self, i: int, spec) -> list[int]:
        """The critic support ``S_i`` of a spec: ``neighbourhood``, ``extended`` or hops ``h >= 1``.

        Raises :class:`GraphError` naming the bad spec.
        """
        if spec == "neighbourhood":
            return self.neighbourhood(i)
        if spec == "extended":
            return self.upstream(i)
        if isinstance(spec, int) and not isinstance(spec, bool) and spec >= 1:
            return self.upstream(i, spec)
        raise GraphError(f"support: expected {', '.join(SUPPORTS)} or a number of hops >= 1 "
                         f"(1 is the neighbourhood), got {spec!r}")

    def support(self, i: int) -> list[int]:
        """``S_i``: the agents whose errors make up ``E_i``, sorted (the slots of the basis)."""
        return self.supports[i]

    def two_hop(self, i: int) -> list[int]:
        """Agents whose information agent ``i`` may use: ``{i} | N_i | N_j for j in N_i``."""
        out = set(self.neighbourhood(i))
        for j in self.in_neighbours(i):
            out.update(self.in_neighbours(j))
        return sorted(out)

    def unreachable_agents(self) -> list[int]:
        """Agents (numbered from 1) with no directed path from the leader."""
        return unreachable_from_leader(self.adjacency, self.pinning)

    # ----------------------------------------------------------------- padded tables
    def _build_tables(self) -> None:
        n = self.n_agents
        nbrs = [self.in_neighbours(i) for i in range(n)]
        k_in = max(1, max(len(x) for x in nbrs))
        # Padded slots point at row n, a zero row appended by GraphOperators.upsilon: a weight 0
        # times a real agent's state would be 0 * inf = NaN once that agent diverges.
        in_index = np.full((n, k_in), n, dtype=np.int64)
        in_weight = np.zeros((n, k_in))
        for i, js in enumerate(nbrs):
            in_index[i, : len(js)] = js
            in_weight[i, : len(js)] = self.adjacency[i, js]
        hoods = self.supports
        k = max(len(h) for h in hoods)
        hood_index = np.full((n, k), n, dtype=np.int64)
        coeff = np.zeros((n, k))
        self_slot = np.zeros(n, dtype=np.int64)
        degree = self.in_degree
        for i, h in enumerate(hoods):
            hood_index[i, : len(h)] = h
            for slot, j in enumerate(h):
                if j == i:
                    coeff[i, slot] = self.pinning[i] + degree[i]
                    self_slot[i] = slot
                else:
                    coeff[i, slot] = -self.adjacency[j, i]
        self.in_index = in_index
        self.in_weight = in_weight
        self.neighbourhood_index = hood_index
        self.neighbourhood_sizes = np.array([len(h) for h in hoods], dtype=np.int64)
        self.self_slot = self_slot
        self.policy_coefficients = coeff

    @property
    def max_neighbourhood(self) -> int:
        """``K = max_i |S_i|`` (``|{i} | N_i|`` by default), the number of slots of the padded ``E_i``."""
        return self.neighbourhood_index.shape[1]

    def operators(self, dtype=torch.float64) -> GraphOperators:
        """The graph's tables as tensors in an ``nn.Module`` (moves with ``.to(device)``)."""
        return GraphOperators(self, dtype=dtype)

    def upsilon(self, y: torch.Tensor) -> torch.Tensor:
        """``Upsilon(y)``; see :meth:`GraphOperators.upsilon`."""
        return self.operators(y.dtype).to(y.device).upsilon(y)

    def __repr__(self) -> str:
        return f"Graph(n_agents={self.n_agents}, edges={int((self.adjacency > 0).sum())})"


def unreachable_from_leader(adjacency: np.ndarray, pinning: np.ndarray) -> list[int]:
    """Agents (numbered from 1) with no directed path from the leader in the graph of
    ``adjacency`` (N, N) and ``pinning`` (N,) (:meth:`Graph.unreachable_agents`)."""
    n = adjacency.shape[0]
    seen = np.zeros(n, dtype=bool)
    queue = deque(int(i) for i in np.flatnonzero(pinning > 0))
    for i in queue:
        seen[i] = True
    while queue:
        j = queue.popleft()
        for i in np.flatnonzero(adjacency[:, j] > 0):
            if not seen[i]:
                seen[i] = True
                queue.append(int(i))
    return [int(i) + 1 for i in np.flatnonzero(~seen)]


class GraphOperators(torch.nn.Module):
    """The gathers of a :class:`Graph` on tensors; the hot path of the closed loop uses these.

    Buffers: ``in_index``, ``in_weight`` (N, K_in); ``diagonal`` (N,) = ``a_i0 + d_i``;
    ``neighbourhood_index`` (N, K); ``policy_coefficients`` (N, K).
    """

    def __init__(self, graph: Graph, dtype=torch.float64):
        super().__init__()
        self.n_agents = graph.n_agents
        # Copies, not views of the graph's arrays: link failures rewrite these buffers in place
        # (aci.link_failures), and the graph is shared (aci.validate.plan_of keeps it).
        self.register_buffer("in_index", torch.tensor(graph.in_index))
        self.register_buffer("in_weight", torch.tensor(graph.in_weight, dtype=dtype))
        self.register_buffer(
            "diagonal", torch.tensor(graph.pinning + graph.in_degree, dtype=dtype)
        )
        self.register_buffer("neighbourhood_index", torch.tensor(graph.neighbourhood_index))
        self.register_buffer(
            "policy_coefficients", torch.tensor(graph.policy_coefficients, dtype=dtype)
        )

    def upsilon(self, y: torch.Tensor) -> torch.Tensor:
        """``Upsilon_i(y) = sum_{j in N_i} a_ij (y_i - y_j) + a_i0 y_i`` (paper eq. (1)).

        ``y`` (..., N, n) -> (..., N, n); equals ``((L + A0) kron I_n) y``.
        """
        y_ext = torch.cat([y, torch.zeros_like(y[..., :1, :])], dim=-2)
        neighbours = y_ext[..., self.in_index, :]  # (..., N, K_in, n); padded slots read zeros
        return self.diagonal[:, None] * y - (self.in_weight[..., None] * neighbours).sum(-2)

    def gather_neighbourhood(self, y: torch.Tensor) -> torch.Tensor:
        """``y_k`` for ``k`` in the support ``S_i`` (by default ``sorted({i} | N_i)``): (..., N, n) ->
        (..., N, K, n), zero-padded."""
        y_ext = torch.cat([y, torch.zeros_like(y[..., :1, :])], dim=-2)
        return y_ext[..., self.neighbourhood_index, :]


# ---------------------------------------------------------------------------- config checks
def graph_arrays(g) -> tuple[np.ndarray, np.ndarray]:
    """``(adjacency (N, N), pinning (N,))`` with shapes, signs and the diagonal checked.

    Reachability from the leader is checked by :class:`Graph` in :func:`aci.validate.validate`.
    """
    ragged = ragged_rows(g.adjacency)
    if ragged:
        raise ConfigError(f"graph.adjacency: {ragged}")
    A = as_array(g.adjacency, "graph.adjacency", 2)
    if A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise ConfigError(
            f"graph.adjacency: must be a square N x N matrix with N >= 1 (a_ij: agent i hears "
            f"agent j), got shape {A.shape}"
        )
    a0 = as_array(g.pinning, "graph.pinning", 1)
    if a0.shape != (A.shape[0],):
        raise ConfigError(
            f"graph.pinning: needs one gain a_i0 per agent ({A.shape[0]}, the size of "
            f"graph.adjacency), got {a0.size}: {a0.tolist()}"
        )
    loops = [(i + 1, A[i, i]) for i in range(A.shape[0]) if A[i, i] != 0]
    if loops:
        listed = ", ".join(f"a_{i}{i} = {w:g}" for i, w in loops)
        raise ConfigError(
            f"graph.adjacency: self-loops are not allowed ({listed}); the diagonal must be zero"
        )
    negative = np.argwhere(A < 0)
    if negative.size:
        listed = ", ".join(f"a_{i + 1}{j + 1} = {A[i, j]:g}" for i, j in negative)
        raise ConfigError(
            f"graph.adjacency: edge weights must be non-negative (> 0: an edge, 0: none); got "
            f"{listed}"
        )
    negative = np.flatnonzero(a0 < 0)
    if negative.size:
        listed = ", ".join(f"a_{i + 1}0 = {a0[i]:g}" for i in negative)
        raise ConfigError(
            f"graph.pinning: pinning gains must be non-negative (> 0: hears the leader); got "
            f"{listed}"
        )
    return A, a0
