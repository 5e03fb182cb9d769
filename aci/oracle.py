"""Exact answers for linear agents with quadratic bases (docs/method.md#known-answers and 10), by scipy.

With ``x_i' = A_i x_i + B_i u_i`` and a quadratic basis, every frozen policy is a linear feedback
of the network state ``x`` (N n,): agent ``j``'s value ``Wa_j' sigma_j(E_j) = E_j' P_j E_j`` with
``P_j = sum_m Wa_jm C_m`` (``QuadraticBasis.coefficients``), so
``L_sigma_j Wa_j = 2 sum_k c_jk P_j[k, :] E_j`` (``c_jk`` the ``L_sigma`` coefficient of slot ``k``,
``a_j0 + d_j`` or ``-a_kj``), and with ``E_j = S_j Upsilon x`` (``Upsilon = (L + A0) kron I_n``,
``S_j`` picking the neighbourhood's blocks)::

    u_j = -K_j x,    K_j = R_j^-1 B_j' (sum_k c_jk P_j[k, :]) S_j Upsilon      (m, N n)

Costs are quadratic forms of ``x`` too: ``r_i = x' Qx_i x + u_i' R_i u_i`` with
``Qx_i = Upsilon' S_i' blockdiag(W_i) S_i Upsilon`` (``W_i`` the per-slot state weights,
``ClosedLoop.state_weights``). Then (all costs are the integral of ``r_i``, docs/method.md#cost):

- the learnt policies' cost ``J_i(x0) = x0' P_i x0`` with the Lyapunov equation
  ``Acl' P_i + P_i Acl + Qx_i + K_i' R_i K_i = 0``, ``Acl = A - B K`` (infinite where ``Acl`` is not
  Hurwitz);
- agent ``i``'s best response to the others' frozen feedback: one Riccati equation for
  ``x' = (A - sum_{j != i} B_j K_j) x + B_i u_i`` with cost ``x' Qx_i x + u_i' R_i u_i``, on the
  network reduced to the agents whose state reaches ``i``'s cost (the closure, under the
  closed-loop coupling, of the agents in ``Qx_i``'s support and ``i``): the other agents do not
  change ``J_i``. The stabilising solution is the optimum over stabilising inputs when the
  reduced pair ``(A_U, B_U)`` is stabilisable and ``(Qx_U, A_U)`` detectable; both are checked
  (PBH tests) and reported.

:func:`known_answer_weights` gives docs/method.md#known-answers's known answers (an agent pinned alone; an agent that
hears only such agents) as weights in aci's quadratic-basis order.


The Nash oracle of the LQ graphical game is :mod:`aci.nash`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .basis import QuadraticBasis
from .graph import Graph


# ----------------------------------------------------------------------------- the linear network
@dataclass
class LinearNetwork:
    """A network of linear agents with quadratic costs, as numpy arrays.

    ``A`` (N, n, n), ``B`` (N, n, m), ``state_weights`` (N, K, n, n) per neighbourhood slot
    (``Q_ii`` at ``i``'s slot, ``a_ij Q_ij`` at ``j``'s), ``R`` (N, m, m).
    """

    graph: Graph
    A: np.ndarray
    B: np.ndarray
    state_weights: np.ndarray
    R: np.ndarray

    def __post_init__(self):
        N = self.graph.n_agents
        A, B = np.asarray(self.A, float), np.asarray(self.B, float)
        self.A = np.broadcast_to(A, (N, *A.shape[-2:])).copy()
        self.B = np.broadcast_to(B, (N, *B.shape[-2:])).copy()
        self.state_weights = np.asarray(self.state_weights, float)
        R = np.asarray(self.R, float)
        self.R = np.broadcast_to(R, (N, *R.shape[-2:])).copy()

    @property
    def n_agents(self) -> int:
        return self.graph.n_agents

    @property
    def n_states(self) -> int:
        return self.A.shape[-1]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[-1]

    @classmethod
    def from_loop(cls, loop) -> LinearNetwork:
        """The network of an aci ``ClosedLoop`` with :class:`~aci.dynamics.LinearAgent` agents."""
        from .dynamics import LinearAgent

        if not isinstance(loop.dynamics, LinearAgent):
            raise ValueError("the oracle needs linear agents (dynamics.kind: linear)")
        return cls(loop.graph, loop.dynamics.A.detach().cpu().numpy(),
                   loop.dynamics.B.detach().cpu().numpy(),
                   loop.state_weights.detach().cpu().numpy(),
                   loop.input_weights.detach().cpu().numpy())

    # -- operators on the network state x (N n,)
    def upsilon(self) -> np.ndarray:
        """``(L + A0) kron I_n`` (N n, N n): ``e = Upsilon x``."""
        return np.kron(self.graph.pinned_laplacian, np.eye(self.n_states))

    def neighbourhood_selector(self, i: int) -> np.ndarray:
        """``S_i`` (K_i n, N n): ``E_i = S_i e``, blocks in the critic support's order
        (``Graph.support``, by default ``sorted({i} | N_i)``)."""
        n, N = self.n_states, self.n_agents
        hood = self.graph.support(i)
        S = np.zeros((len(hood) * n, N * n))
        for slot, k in enumerate(hood):
            S[slot * n:(slot + 1) * n, k * n:(k + 1) * n] = np.eye(n)
        return S

    def state_cost(self, i: int) -> np.ndarray:
        """``Qx_i`` (N n, N n): the state part of ``r_i`` as a quadratic form of ``x``."""
        hood = self.graph.support(i)
        W = scipy.linalg.block_diag(*[self.state_weights[i, s] for s in range(len(hood))])
        T = self.neighbourhood_selector(i) @ self.upsilon()
        return T.T @ W @ T

    def drift_matrix(self) -> np.ndarray:
        """``blockdiag(A_i)`` (N n, N n)."""
        return scipy.linalg.block_diag(*self.A)

    def input_matrix(self, i: int) -> np.ndarray:
        """Agent ``i``'s input into the network state, (N n, m)."""
        n = self.n_states
        out = np.zeros((self.n_agents * n, self.n_inputs))
        out[i * n:(i + 1) * n] = self.B[i]
        return out

    def feedback_gains(self, bases, actor_weights) -> np.ndarray:
        """``K`` (N, m, N n) of the frozen policies ``u_j = -K_j x`` (module docstring).

        ``bases``: one :class:`~aci.basis.QuadraticBasis` per agent; ``actor_weights``: per agent
        its ``M_j`` weights (longer rows, e.g. aci's zero padding, are cut to ``M_j``).
        """
        n, N = self.n_states, self.n_agents
        ups = self.upsilon()
        coeff = self.graph.policy_coefficients
        K = np.zeros((N, self.n_inputs, N * n))
        for j in range(N):
            basis = bases[j]
            if not isinstance(basis, QuadraticBasis):
                raise ValueError(f"agent {j + 1}: the oracle needs a quadratic basis, got "
                                 f"{type(basis).__name__}")
            C = basis.coefficients.detach().cpu().numpy()
            w = np.asarray(actor_weights[j], float)[: C.shape[0]]
            P = np.einsum("m,mde->de", w, C)
            hood = self.graph.support(j)
            grad = sum(coeff[j, slot] * P[slot * n:(slot + 1) * n] for slot in range(len(hood)))
            K[j] = np.linalg.solve(self.R[j], self.B[j].T @ grad
                                   @ self.neighbourhood_selector(j) @ ups)
        return K

    def closed_loop(self, K: np.ndarray) -> np.ndarray:
        """``Acl = blockdiag(A) - sum_j B_j K_j`` (N n, N n)."""
        Acl = self.drift_matrix()
        for j in range(self.n_agents):
            Acl = Acl - self.input_matrix(j) @ K[j]
        return Acl


# ----------------------------------------------------------------------------- checks
HURWITZ_MARGIN = 1e-9
"""A matrix is Hurwitz when every eigenvalue has real part below ``-HURWITZ_MARGIN``."""


def is_hurwitz(A: np.ndarray, *, margin: float = HURWITZ_MARGIN) -> bool:
    """Every eigenvalue has real part below ``-margin``."""
    return bool(np.linalg.eigvals(A).real.max() < -margin) if A.size else True


def _pbh_defects(A: np.ndarray, other: np.ndarray, *, rows: bool, margin: float) -> list:
    """Eigenvalues ``lam`` of ``A`` with ``Re lam >= -margin`` failing the PBH rank test.

    ``rows=False``: rank ``[A - lam I, other]`` (stabilisability of ``(A, other)``);
    ``rows=True``: rank ``[A - lam I; other]`` (detectability of ``(other, A)``).
    """
    n = A.shape[0]
    bad = []
    for lam in np.linalg.eigvals(A):
        if lam.real < -margin:
            continue
        M = A - lam * np.eye(n)
        M = np.vstack([M, other]) if rows else np.hstack([M, other])
        s = np.linalg.svd(M, compute_uv=False)
        if s.min() <= 1e-9 * max(1.0, s.max()):
            bad.append(complex(lam))
    return bad


def stabilisable(A, B, *, margin: float = 1e-9) -> bool:
    """``(A, B)`` stabilisable: no mode with ``Re >= -margin`` that ``B`` cannot reach."""
    return not _pbh_defects(A, B, rows=False, margin=margin)


def detectable(Q, A, *, margin: float = 1e-9) -> bool:
    """``(Q^{1/2}, A)`` detectable (``Q >= 0``): no mode with ``Re >= -margin`` that ``Q`` misses."""
    return not _pbh_defects(A, Q, rows=True, margin=margin)


# ----------------------------------------------------------------------------- costs and responses
def lyapunov_cost_matrix(Acl: np.ndarray, Q: np.ndarray) -> np.ndarray | None:
    """``P`` with ``Acl' P + P Acl + Q = 0``, so that ``integral x' Q x = x0' P x0``; None when
    ``Acl`` is not Hurwitz (the cost is infinite from almost every ``x0``)."""
    if not is_hurwitz(Acl):
        return None
    P = scipy.linalg.solve_continuous_lyapunov(Acl.T, -Q)
    return 0.5 * (P + P.T)


def learnt_cost_matrices(net: LinearNetwork, K: np.ndarray) -> list:
    """Per agent the ``P_i`` of ``J_i(x0) = x0' P_i x0`` under the frozen feedbacks ``K``.

    None for every agent when the closed loop is not Hurwitz.
    """
    Acl = net.closed_loop(K)
    return [lyapunov_cost_matrix(Acl, net.state_cost(i) + K[i].T @ net.R[i] @ K[i])
            for i in range(net.n_agents)]


def cost_reach(net: LinearNetwork, A_i: np.ndarray, Q: np.ndarray, i: int) -> list[int]:
    """Agents whose state reaches agent ``i``'s cost under the coupling ``A_i`` (sorted).

    The closure of ``{i}`` and the agents in ``Q``'s support under "``a`` depends on ``b``"
    (block ``(a, b)`` of ``A_i`` nonzero).
    """
    n, N = net.n_states, net.n_agents
    blocks = lambda M, a, b: M[a * n:(a + 1) * n, b * n:(b + 1) * n]  # noqa: E731
    reach = {i} | {a for a in range(N) if np.abs(blocks(Q, a, a)).max() > 0
                   or any(np.abs(blocks(Q, a, b)).max() > 0 for b in range(N))}
    frontier = list(reach)
    while frontier:
        a = frontier.pop()
        for b in range(N):
            if b not in reach and np.abs(blocks(A_i, a, b)).max() > 0:
                reach.add(b)
                frontier.append(b)
    return sorted(reach)


@dataclass
class BestResponse:
    """Agent ``i``'s best response by the Riccati equation on the reduced network.

    ``agents``: the reduced network (0-based); ``P`` (N n, N n): ``J_i^BR(x0) = x0' P x0``
    (zero outside the reduced agents' blocks), None when the assumptions fail;
    ``gain`` (m, N n): the optimal feedback ``u_i = -gain x``; ``stabilisable``, ``detectable``
    the checks on the reduced problem.
    """

    agent: int
    agents: list
    P: np.ndarray | None
    gain: np.ndarray | None
    stabilisable: bool
    detectable: bool


def best_response(net: LinearNetwork, K: np.ndarray, i: int) -> BestResponse:
    """Agent ``i``'s best response to the other agents' frozen feedbacks ``K`` (docs/method.md#gauge)."""
    n, N = net.n_states, net.n_agents
    Bi = net.input_matrix(i)
    A_i = net.closed_loop(K) + Bi @ K[i]  # every other agent's feedback inside, not i's
    Q = net.state_cost(i)
    agents = cost_reach(net, A_i, Q, i)
    idx = np.concatenate([np.arange(a * n, (a + 1) * n) for a in agents])
    A_U, B_U, Q_U = A_i[np.ix_(idx, idx)], Bi[idx], Q[np.ix_(idx, idx)]
    stab, det = stabilisable(A_U, B_U), detectable(Q_U, A_U)
    P = gain = None
    if stab and det:
        P_U = scipy.linalg.solve_continuous_are(A_U, B_U, Q_U, net.R[i])
        P = np.zeros((N * n, N * n))
        P[np.ix_(idx, idx)] = 0.5 * (P_U + P_U.T)
        gain = np.linalg.solve(net.R[i], Bi.T @ P)
    return BestResponse(i, agents, P, gain, stab, det)


def quadratic_form(P: np.ndarray | None, x0: np.ndarray) -> float:
    """``x0' P x0`` for the flat network state, infinite for ``P`` None."""
    if P is None:
        return float("inf")
    x = np.asarray(x0, float).reshape(-1)
    return float(x @ P @ x)


# ----------------------------------------------------------------------------- known answers
def weights_from_value_matrix(P: np.ndarray, n_blocks: int, n_states: int, *,
                              cross_terms: bool = True) -> np.ndarray:
    """Weights of ``V(E) = E' P E`` in :class:`~aci.basis.QuadraticBasis` order.

    ``E_p^2`` gets ``P_pp``, ``E_p E_q`` gets ``2 P_pq``. Raises ``ValueError`` when the basis
    leaves out a monomial that ``V`` needs (without cross terms: the cross-block entries).
    """
    pairs = QuadraticBasis.monomials(n_blocks, n_states, cross_terms)
    covered = np.zeros(P.shape, dtype=bool)
    for p, q in pairs:
        covered[p, q] = covered[q, p] = True
    missing = np.abs(np.where(covered, 0.0, P)).max(initial=0.0)
    if missing > 1e-12 * max(1.0, np.abs(P).max()):
        raise ValueError(f"the basis cannot represent this value: an entry of size {missing:.3g} "
                         f"has no monomial (cross_terms={cross_terms})")
    return np.array([P[p, q] if p == q else 2 * P[p, q] for p, q in pairs])


def known_answer_weights(net: LinearNetwork, agent: int, *, cross_terms: bool = True) -> np.ndarray:
    """docs/method.md#known-answers's Riccati answer for ``agent`` (0-based) as quadratic-basis weights over ``E_i``.

    Valid where every in-neighbour ``j`` of the agent is pinned alone (``N_j`` empty): ``j``
    then solves the LQR problem ``e_j' = A_j e_j + a_j0 B_j u_j`` and plays its LQR policy, an
    autonomous stable loop. For the agent itself (alone, or hearing only such agents) the
    stacked errors ``z = E_i`` obey ``e_j' = (A_j - a_j0 B_j K_j) e_j`` and
    ``e_i' = A_i e_i + (a_i0 + d_i) B_i u_i + sum_j a_ij B_j K_j e_j`` (``e_i' = Upsilon_i(F)``;
    this needs ``A_j = A_i`` for the neighbours), and its value is ``z' P z`` with ``P`` the
    stabilising solution of the Riccati equation of that system with cost
    ``z' blockdiag(W_i) z + u_i' R_i u_i``. Raises ``ValueError`` where the answer is not known.
    """
    g, n = net.graph, net.n_states
    i = agent
    nbrs = g.in_neighbours(i)
    lqr_gain = {}
    for j in nbrs:
        if g.in_neighbours(j) or g.pinning[j] <= 0:
            raise ValueError(f"agent {i + 1} hears agent {j + 1}, which is not pinned alone; no "
                             f"known answer (docs/method.md#known-answers)")
        if not np.allclose(net.A[j], net.A[i]):
            raise ValueError(f"agents {i + 1} and {j + 1} have different A; no known answer here")
        Bj = g.pinning[j] * net.B[j]
        Pj = scipy.linalg.solve_continuous_are(net.A[j], Bj, net.state_weights[j, 0], net.R[j])
        lqr_gain[j] = np.linalg.solve(net.R[j], Bj.T @ Pj)  # u_j = -K_j e_j
    if not nbrs and g.pinning[i] <= 0:
        raise ValueError(f"agent {i + 1} is neither pinned nor hears anyone")
    hood = g.neighbourhood(i)
    D = len(hood) * n
    Az = np.zeros((D, D))
    Bz = np.zeros((D, net.n_inputs))
    blk = lambda s: slice(s * n, (s + 1) * n)  # noqa: E731
    c_i = g.pinning[i] + g.in_degree[i]
    for s, k in enumerate(hood):
        if k == i:
            Az[blk(s), blk(s)] = net.A[i]
            Bz[blk(s)] = c_i * net.B[i]
            for t, j in enumerate(hood):
                if j != i:
                    Az[blk(s), blk(t)] = g.adjacency[i, j] * net.B[j] @ lqr_gain[j]
        else:
            Az[blk(s), blk(s)] = net.A[k] - g.pinning[k] * net.B[k] @ lqr_gain[k]
    W = scipy.linalg.block_diag(*[net.state_weights[i, s] for s in range(len(hood))])
    P = scipy.linalg.solve_continuous_are(Az, Bz, W, net.R[i])
    return weights_from_value_matrix(0.5 * (P + P.T), len(hood), n, cross_terms=cross_terms)
