"""The Nash oracle: a feedback Nash equilibrium of the LQ graphical game (docs/nash.md), by scipy.

:func:`solve_nash` finds a feedback Nash equilibrium of the LQ
graphical game on the error state ``e`` of any graph with a spanning tree (heterogeneous
``A_i, B_i, Q, R``), by simultaneous policy iteration from the cooperative regulator
(:func:`cooperative_start`), falling back to iterated best responses; :func:`nash_equilibrium`
takes plain matrices (:func:`graphical_game`), :func:`nash_of_loop` an aci loop linearised at the
origin (:func:`linearised_network`). :class:`NashResult` gives the values, gains, eigenvalues,
the best-response residual, each value's support, and its projection onto a basis
(:func:`project_value`). The linear network, its Lyapunov costs and best responses are
:mod:`aci.oracle`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .basis import QuadraticBasis
from .graph import Graph
from .oracle import (
    HURWITZ_MARGIN,
    LinearNetwork,
    best_response,
    detectable,
    is_hurwitz,
    learnt_cost_matrices,
    stabilisable,
)

# ----------------------------------------------------------------------------- the LQ graphical game
# docs/nash.md derives what follows. The error state is e = M x with M = (L + A0) kron I_n
# (LinearNetwork.upsilon), so e' = M Abar M^-1 e + sum_i Bhat_i u_i with Bhat_i = M B_i^x. Any
# feedback u_i = -K_i e is u_i = -(K_i M) x, values transform as P^x = M' P^e M, and the Lyapunov
# and Riccati equations are the same equations in either coordinate: the iterations below run on
# x (reusing the LinearNetwork's closed loop, Lyapunov costs and best responses) and the result
# is reported on e.

class NashError(ValueError):
    """The Nash oracle cannot answer: bad input, no admissible start, a scheme that does not
    converge or loses stability. The message says which and what to try."""


SCHEMES = ("policy_iteration", "best_responses")


def _agent_matrices(value, N: int, shape: tuple, name: str) -> np.ndarray:
    """``value`` as (N, *shape): one matrix for every agent, a list of one per agent, or a
    scalar, or a list of N scalars (times the identity, for square ``shape``)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and shape[0] == shape[1]:
        arr = arr * np.eye(shape[0])
    elif arr.shape == (N,) and shape[0] == shape[1]:
        arr = arr[:, None, None] * np.eye(shape[0])
    if arr.shape == shape:
        arr = np.broadcast_to(arr, (N, *shape))
    if arr.shape != (N, *shape):
        raise NashError(f"{name}: expected one {shape[0]} x {shape[1]} matrix, or a list of {N} "
                        f"(one per agent), got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise NashError(f"{name} must be finite")
    return np.array(arr)


def _check_weight(W: np.ndarray, name: str, *, definite: bool) -> None:
    """Symmetric and positive (semi)definite, else a :class:`NashError` naming it."""
    if not np.allclose(W, W.T, rtol=0, atol=1e-12 * max(1.0, np.abs(W).max())):
        raise NashError(f"{name} must be symmetric, got {np.round(W, 6).tolist()}")
    low = np.linalg.eigvalsh(W).min()
    scale = max(1.0, np.abs(W).max())
    if (definite and low <= 1e-12 * scale) or low < -1e-12 * scale:
        kind = "positive definite" if definite else "positive semidefinite"
        raise NashError(f"{name} must be {kind} (smallest eigenvalue {low:.3g})")


def graphical_game(A, B, adjacency, pinning, Q_own, Q_neighbour, R) -> LinearNetwork:
    """The LQ graphical game of linear agents on a pinned digraph, as a :class:`LinearNetwork`.

    ``x_i' = A_i x_i + B_i u_i``; agent ``i`` pays ``r_i = e_i' Q_own_i e_i + sum_{j in N_i}
    a_ij e_j' Q_ij e_j + u_i' R_i u_i`` (docs/method.md#cost; the weight ``a_ij`` as written there).

    Agents are 0-based and share ``n`` and ``m``; each matrix argument is one matrix for all
    agents or a list of one per agent (a scalar, or a list of scalars, means times the identity):

    - ``A`` (n, n) and ``B`` (n, m): the agents' models;
    - ``adjacency`` (N, N), ``a_ij > 0`` iff ``i`` hears ``j``; ``pinning`` (N,), ``a_i0``;
    - ``Q_own`` (n, n), symmetric >= 0; ``R`` (m, m), symmetric > 0;
    - ``Q_neighbour``: a mapping ``i -> {j: Q_ij}`` over in-neighbours ``j`` of ``i`` (missing
      ones are 0), or None.

    Raises :class:`~aci.graph.GraphError` for a graph in which some agent is not reachable from
    the leader (no spanning tree), :class:`NashError` for any other bad input.
    """
    graph = Graph(adjacency, pinning)
    N = graph.n_agents
    A0, B0 = np.asarray(A, float), np.asarray(B, float)
    if A0.ndim not in (2, 3) or A0.shape[-1] != A0.shape[-2]:
        raise NashError(f"A: expected (n, n) or (N, n, n), got shape {A0.shape}")
    n = A0.shape[-1]
    if B0.ndim not in (2, 3) or B0.shape[-2] != n:
        raise NashError(f"B: expected ({n}, m) or (N, {n}, m) for n = {n} states, got shape {B0.shape}")
    m = B0.shape[-1]
    A_ = _agent_matrices(A0, N, (n, n), "A")
    B_ = _agent_matrices(B0, N, (n, m), "B")
    Qo = _agent_matrices(Q_own, N, (n, n), "Q_own")
    R_ = _agent_matrices(R, N, (m, m), "R")
    Q_neighbour = {} if Q_neighbour is None else Q_neighbour
    if not isinstance(Q_neighbour, dict):
        raise NashError(f"Q_neighbour: expected a mapping i -> {{j: Q_ij}} (0-based), got "
                        f"{type(Q_neighbour).__name__}")
    K = graph.max_neighbourhood
    weights = np.zeros((N, K, n, n))
    for i in range(N):
        _check_weight(Qo[i], f"Q_own of agent {i + 1}", definite=False)
        _check_weight(R_[i], f"R of agent {i + 1}", definite=True)
        hood = graph.neighbourhood(i)
        weights[i, hood.index(i)] = Qo[i]
        row = Q_neighbour.get(i, {})
        if not isinstance(row, dict):
            raise NashError(f"Q_neighbour[{i}]: expected a mapping j -> Q_ij, got {row!r}")
        for j, Qij in row.items():
            if j not in graph.in_neighbours(i):
                raise NashError(f"Q_neighbour[{i}][{j}]: agent {j + 1} is not an in-neighbour of "
                                f"agent {i + 1} (0-based indices {graph.in_neighbours(i)} are)")
            Qij = _agent_matrices(Qij, 1, (n, n), f"Q_neighbour[{i}][{j}]")[0]
            _check_weight(Qij, f"Q_neighbour[{i}][{j}]", definite=False)
            weights[i, hood.index(j)] = graph.adjacency[i, j] * Qij
    return LinearNetwork(graph, A_, B_, weights, R_)


def linearised_network(loop) -> LinearNetwork:
    """The network of an aci ``ClosedLoop`` (or ``Experiment``) linearised at the origin.

    ``A_i = df_i/dx (0)``, ``B_i = g_i(0)`` (docs/nash.md): the jacobian of the whole network's
    drift at ``x = 0`` by autograd, whose off-diagonal agent blocks must vanish (an agent's drift
    reads its own state only), and the input gains at 0. Costs are the loop's
    ``state_weights`` and ``input_weights``. Raises :class:`NashError` where the dynamics have
    no linearisation (autograd fails, or it is not finite).
    """
    import copy

    import torch

    loop = getattr(loop, "loop", loop)
    N, n = loop.n_agents, loop.n_states
    model = copy.deepcopy(loop.dynamics).to(device="cpu", dtype=torch.float64)
    name = type(loop.dynamics).__name__
    zero = torch.zeros(N, n, dtype=torch.float64)
    try:
        J = torch.func.jacrev(lambda x: model.drift(x[None])[0])(zero)  # (N, n, N, n)
        G = model.input_gain(zero[None])[0]  # (N, n, m)
    except Exception as err:
        raise NashError(f"the dynamics {name} have no linearisation at the origin by autograd "
                        f"({type(err).__name__}: {err}); the Nash oracle needs linear agents or "
                        f"models whose drift and input_gain autograd can differentiate "
                        f"(torch operations)") from None
    J, G = J.detach().numpy(), G.detach().numpy()
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(G))):
        raise NashError(f"the dynamics {name} have no linearisation at the origin: the jacobian "
                        f"or g(0) is not finite")
    A = np.stack([J[i, :, i, :] for i in range(N)])
    coupled = max((np.abs(J[i, :, j, :]).max() for i in range(N) for j in range(N) if i != j),
                  default=0.0)
    if coupled > 0:
        raise NashError(f"the dynamics {name} couple agents' drifts (an off-diagonal jacobian "
                        f"block of size {coupled:.3g}); the oracle needs x_i' = f_i(x_i) + g_i u_i")
    return LinearNetwork(loop.graph, A, G, loop.state_weights.detach().cpu().double().numpy(),
                         loop.input_weights.detach().cpu().double().numpy())


def _riccati_gain(A, B, Q, R, what: str) -> np.ndarray:
    """``K = R^-1 B' P`` of the stabilising ARE solution, or a :class:`NashError` naming ``what``."""
    if not (stabilisable(A, B) and detectable(Q, A)):
        raise NashError(f"{what}: (A, B) is not stabilisable or (Q, A) not detectable, so its "
                        f"Riccati equation has no stabilising solution; pass start= (gains on e)")
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def cooperative_start(net: LinearNetwork, *, margin: float = 1.05) -> tuple[np.ndarray, float]:
    """The cooperative regulator (Zhang, Lewis, Das, IEEE TAC 2011; docs/nash.md).

    ``u_i = -c K_i e_i`` with ``K_i = R_i^-1 B_i' P_i``, ``P_i`` from agent ``i``'s own
    ``A_i' P + P A_i + Q_ii - P B_i R_i^-1 B_i' P = 0`` (input matrix ``B_i``, not the per-agent
    LQR start's ``(d_i + a_i0) B_i``), and one coupling for all,
    ``c = margin / (2 min_k Re lambda_k(L + A0))``. For identical agents LQR's gain margin makes
    the network Hurwitz for ``margin >= 1`` on every graph with a spanning tree; for
    heterogeneous agents it is a heuristic, and the caller checks the loop.

    Returns the gains on ``e``, (N, m, N n) (``K_i`` in block ``i``, zero elsewhere), and ``c``.
    As a value the same policy is ``V_i = e_i' (c / (d_i + a_i0)) P_i e_i``: its greedy policy
    ``-R_i^-1 Bhat_i' P e`` reads block ``i`` of ``Bhat_i``, which is ``(d_i + a_i0) B_i``.
    """
    g, n, N, m = net.graph, net.n_states, net.n_agents, net.n_inputs
    c = margin / (2 * np.linalg.eigvals(g.pinned_laplacian).real.min())
    K = np.zeros((N, m, N * n))
    for i in range(N):
        Q = net.state_weights[i, g.self_slot[i]]
        K[i, :, i * n:(i + 1) * n] = c * _riccati_gain(net.A[i], net.B[i], Q, net.R[i],
                                                       f"agent {i + 1}'s own LQR problem")
    return K, float(c)


@dataclass
class Projection:
    """A quadratic value ``e' P e`` projected onto a basis over the blocks ``agents``.

    ``weights`` (M,): the basis' weights matching ``e' P e``'s coefficients on its monomials
    (zero for the basis' monomials of degree > 2). ``residual``: the norm of the coefficients of
    the monomials the basis lacks, relative to the norm of all of ``e' P e``'s coefficients
    (0: the basis holds the value exactly). ``missing``: those monomials (``e3_2`` is agent 3's
    error, component 2; agents from 1) with their coefficients, largest first, above rounding
    (:func:`project_value`).
    """

    agents: list
    weights: np.ndarray
    residual: float
    missing: list


def _monomial_name(p: int, q: int, n: int) -> str:
    name = lambda k: f"e{k // n + 1}_{k % n + 1}"  # noqa: E731
    return f"{name(p)}^2" if p == q else f"{name(p)} {name(q)}"


def _basis_pairs(basis, n_blocks: int, n: int, cross_terms: bool) -> tuple[list, int]:
    """The basis' quadratic monomials as index pairs into ``E`` and its number of weights."""
    from .basis import PolynomialBasis

    if basis is None:
        pairs = QuadraticBasis.monomials(n_blocks, n, cross_terms)
        return pairs, len(pairs)
    if isinstance(basis, QuadraticBasis):
        pairs = list(zip(basis.first.tolist(), basis.second.tolist(), strict=True))
    elif isinstance(basis, PolynomialBasis):
        pairs = [tuple(t) for t in basis.index_2.tolist()]
    else:
        raise NashError(f"the projection needs a QuadraticBasis or PolynomialBasis, got "
                        f"{type(basis).__name__}")
    if (basis.n_blocks, basis.n_states) != (n_blocks, n):
        raise NashError(f"the basis has {basis.n_blocks} blocks of {basis.n_states} states; the "
                        f"projection is onto {n_blocks} agents' errors of {n}")
    return pairs, basis.n_basis


def project_value(P: np.ndarray, agents, n_states: int, basis=None, *,
                  cross_terms: bool = True, tol: float = 1e-12) -> Projection:
    """Project ``V(e) = e' P e`` (``P`` (N n, N n) on the network's error) onto a basis over the
    errors of ``agents`` (0-based, ``E``'s block order), by matching coefficients.

    ``e' P e = sum_{p <= q} c_pq e_p e_q`` with ``c_pp = P_pp``, ``c_pq = P_pq + P_qp``. The
    monomials are independent functions, so the weights that minimise the coefficient mismatch
    are ``c`` at the basis' monomials (:class:`~aci.basis.QuadraticBasis` order, or ``basis``'s
    own), and what is left is the coefficients at every other monomial (:class:`Projection`).
    ``basis``: a QuadraticBasis or PolynomialBasis over ``len(agents)`` blocks; None means
    ``QuadraticBasis(len(agents), n_states, cross_terms=cross_terms)``. ``missing`` lists the
    coefficients above ``tol`` times the norm of all (the residual counts every one).
    """
    P = np.asarray(P, float)
    n, agents = n_states, [int(a) for a in agents]
    if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] % n:
        raise NashError(f"P must be (N n, N n) for n = {n}, got shape {P.shape}")
    pairs, size = _basis_pairs(basis, len(agents), n, cross_terms)
    full = lambda p: agents[p // n] * n + p % n  # noqa: E731 - E index -> e index
    coeff = np.triu(P + P.T, 1) + np.diag(np.diag(P))  # c_pq for p <= q
    held = np.zeros(P.shape, dtype=bool)
    weights = np.zeros(size)
    for k, (p, q) in enumerate(pairs):
        a, b = sorted((full(p), full(q)))
        if held[a, b]:
            raise NashError(f"the basis repeats the monomial {_monomial_name(a, b, n)}")
        held[a, b] = True
        weights[k] = coeff[a, b]
    left = np.where(held, 0.0, coeff)
    total = np.linalg.norm(coeff)
    rows, cols = np.nonzero(np.abs(left) > tol * total)
    order = np.argsort(-np.abs(left[rows, cols]))
    missing = [(_monomial_name(rows[k], cols[k], n), float(left[rows[k], cols[k]])) for k in order]
    return Projection(agents, weights, float(np.linalg.norm(left) / total) if total > 0 else 0.0,
                      missing)


def upstream_agents(graph: Graph, i: int) -> list[int]:
    """Agent ``i`` and every agent with a directed path to it (0-based, sorted): the extended
    neighbourhood of docs/nash.md.

    Every Nash value reached from a start whose gains read only such sets lies on these errors
    (``support(i)`` is a subset; docs/nash.md#support says why), so a basis over them can hold it.
    """
    seen, frontier = {i}, [i]
    while frontier:
        for j in graph.in_neighbours(frontier.pop()):
            if j not in seen:
                seen.add(j)
                frontier.append(j)
    return sorted(seen)


def block_support(M: np.ndarray, n: int, tol: float = 1e-8, *, rows: bool = True) -> list[int]:
    """Agents whose ``n``-wide blocks of ``M`` reach ``tol * ||M||`` (Frobenius), sorted.

    For a value ``P`` (N n, N n): the agents whose errors ``e' P e`` depends on (a block
    ``(k, l)`` above the tolerance puts ``k`` and ``l`` in). ``rows=False`` reads column blocks
    only, for a gain ``K`` (m, N n): the agents whose errors the policy reads.
    """
    scale = np.linalg.norm(M)
    if scale == 0:
        return []
    N = M.shape[1] // n
    col = [np.linalg.norm(M[:, k * n:(k + 1) * n], axis=0) for k in range(N)]
    if not rows:
        return [k for k in range(N) if np.linalg.norm(col[k]) > tol * scale]
    big = [[np.linalg.norm(M[k * n:(k + 1) * n, l * n:(l + 1) * n]) > tol * scale for l in range(N)]
           for k in range(N)]
    return [k for k in range(N) if any(big[k][l] or big[l][k] for l in range(N))]


@dataclass
class NashResult:
    """A feedback Nash equilibrium of the LQ graphical game on the error state ``e`` (docs/nash.md).

    ``P`` (N, N n, N n): agent ``i``'s value ``V_i(e) = e' P_i e`` (the integral of ``r_i``);
    ``K`` (N, m, N n): the feedbacks ``u_i = -K_i e``, ``K_i = R_i^-1 Bhat_i' P_i``;
    ``eigenvalues`` (N n,): the closed loop ``M Abar M^-1 - sum_j Bhat_j K_j``'s;
    ``residuals`` (N,): ``||K_i - BR_i(K_-i)||`` (Frobenius), the best response by a Riccati
    equation (:func:`best_response`); ``value_residuals`` (N,): ``||P_i - P_i^BR||``;
    ``scheme``: the scheme that converged (``policy_iteration`` or ``best_responses``),
    ``iterations`` its iterations (sweeps for best responses) and ``max_real_parts`` the loop's
    largest real part after each; ``failures``: why the schemes tried before it failed;
    ``start`` (N, m, N n): the start's gains on ``e``, ``coupling``: its ``c`` (None for a given
    start).
    """

    network: LinearNetwork
    P: np.ndarray
    K: np.ndarray
    eigenvalues: np.ndarray
    residuals: np.ndarray
    value_residuals: np.ndarray
    scheme: str
    iterations: int
    max_real_parts: list
    failures: list
    start: np.ndarray
    coupling: float | None

    @property
    def residual(self) -> float:
        """The best-response residual ``max_i ||K_i - BR_i(K_-i)||``."""
        return float(self.residuals.max())

    @property
    def max_real_part(self) -> float:
        """The closed loop's largest real part (negative: Hurwitz)."""
        return float(self.eigenvalues.real.max())

    def support(self, i: int, tol: float = 1e-8) -> list[int]:
        """The agents (0-based) on whose errors agent ``i``'s value depends: blocks of ``P_i``
        above ``tol * ||P_i||``. A basis must cover them to hold the value."""
        return block_support(self.P[i], self.network.n_states, tol)

    def policy_support(self, i: int, tol: float = 1e-8) -> list[int]:
        """The agents whose errors agent ``i``'s Nash policy reads: column blocks of ``K_i``
        above ``tol * ||K_i||`` (block ``i`` and the agents that hear ``i``, through
        ``Bhat_i``; docs/nash.md)."""
        return block_support(self.K[i], self.network.n_states, tol, rows=False)

    def projection(self, i: int, basis=None, *, agents=None, cross_terms: bool = True) -> Projection:
        """Agent ``i``'s value projected onto a basis over ``agents`` (default: its neighbourhood
        ``sorted({i} | N_i)``, aci's ``E_i``); :func:`project_value`."""
        agents = self.network.graph.neighbourhood(i) if agents is None else agents
        return project_value(self.P[i], agents, self.network.n_states, basis, cross_terms=cross_terms)


def _policy_iteration(net: LinearNetwork, K: np.ndarray, tol: float, max_iter: int):
    """Simultaneous policy iteration on ``x``: every ``P_i`` by Lyapunov, then every ``K_i``.
    Returns ``(K, iterations, max real parts, None)`` or ``(.., reason)`` when it fails."""
    K = K.copy()
    history = []
    Bx = [net.input_matrix(i) for i in range(net.n_agents)]
    for it in range(1, max_iter + 1):
        P = learnt_cost_matrices(net, K)
        K_new = np.stack([np.linalg.solve(net.R[i], Bx[i].T @ P[i]) for i in range(net.n_agents)])
        change = max(np.linalg.norm(K_new[i] - K[i]) for i in range(net.n_agents))
        K = K_new
        history.append(float(np.linalg.eigvals(net.closed_loop(K)).real.max()))
        if not history[-1] < -HURWITZ_MARGIN:  # is_hurwitz on the eigenvalues just computed
            return K, it, history, (f"policy iteration lost stability at iteration {it} (largest "
                                    f"real part {history[-1]:+.4g})")
        if change <= tol * max(1.0, max(np.linalg.norm(k) for k in K)):
            return K, it, history, None
    return K, max_iter, history, (f"policy iteration did not converge in {max_iter} iterations "
                                  f"(last gain change {change:.3g})")


def _best_responses(net: LinearNetwork, K: np.ndarray, tol: float, max_iter: int):
    """Iterated best responses on ``x``, agent after agent (each a Riccati equation on the
    reduced network, :func:`best_response`); as :func:`_policy_iteration`."""
    K = K.copy()
    history = []
    for sweep in range(1, max_iter + 1):
        change = 0.0
        for i in range(net.n_agents):
            br = best_response(net, K, i)
            if br.gain is None:
                return K, sweep, history, (
                    f"best responses: agent {i + 1}'s Riccati equation at sweep {sweep} has no "
                    f"stabilising solution (stabilisable: {br.stabilisable}, detectable: "
                    f"{br.detectable})")
            change = max(change, np.linalg.norm(br.gain - K[i]))
            K[i] = br.gain
        history.append(float(np.linalg.eigvals(net.closed_loop(K)).real.max()))
        if not history[-1] < -HURWITZ_MARGIN:  # is_hurwitz on the eigenvalues just computed
            return K, sweep, history, (f"best responses lost stability at sweep {sweep} (largest "
                                       f"real part {history[-1]:+.4g})")
        if change <= tol * max(1.0, max(np.linalg.norm(k) for k in K)):
            return K, sweep, history, None
    return K, max_iter, history, (f"best responses did not converge in {max_iter} sweeps (last "
                                  f"gain change {change:.3g})")


def solve_nash(net: LinearNetwork, *, start=None, margin: float = 1.05, tol: float = 1e-12,
               max_iter: int = 200, schemes=SCHEMES) -> NashResult:
    """A feedback Nash equilibrium of the LQ graphical game of ``net`` (docs/nash.md).

    From ``start`` (gains on ``e``, (N, m, N n); default the cooperative regulator,
    :func:`cooperative_start` with ``margin``), the schemes in ``schemes`` are tried in order:
    simultaneous policy iteration, then iterated best responses from the same start. A scheme
    has converged when no gain moves by more than ``tol * max(1, max_i ||K_i||)`` in an
    iteration. The equilibrium need not be unique: this is the one reached from the start.

    Raises :class:`NashError` when the start does not stabilise the linear network, or when no
    scheme converges with a Hurwitz loop (the message gives each scheme's reason).
    """
    n, N, m = net.n_states, net.n_agents, net.n_inputs
    unknown = [s for s in schemes if s not in SCHEMES]
    if unknown or not schemes:
        raise NashError(f"schemes: choose from {SCHEMES}, got {list(schemes)}")
    if not (isinstance(max_iter, int) and max_iter >= 1) or not tol > 0:
        raise NashError(f"max_iter must be a positive integer and tol > 0 (got {max_iter}, {tol})")
    M = net.upsilon()
    coupling = None
    if start is None:
        start, coupling = cooperative_start(net, margin=margin)
    start = np.asarray(start, float)
    if start.shape != (N, m, N * n) or not np.all(np.isfinite(start)):
        raise NashError(f"start: expected finite gains on e of shape {(N, m, N * n)} "
                        f"(u_i = -start[i] e), got shape {start.shape}")
    K0 = start @ M  # the same feedbacks on x
    eig0 = np.linalg.eigvals(net.closed_loop(K0))
    if not is_hurwitz(net.closed_loop(K0)):
        which = "the cooperative regulator's" if coupling is not None else "the given start's"
        raise NashError(f"{which} closed loop is not Hurwitz (largest real part "
                        f"{eig0.real.max():+.4g}); the schemes need an admissible start: pass "
                        f"start= (gains on e that stabilise the linear network)"
                        + (f" or a larger margin (c = {coupling:.4g} now)" if coupling else ""))
    failures = []
    for scheme in schemes:
        run = _policy_iteration if scheme == "policy_iteration" else _best_responses
        K, iterations, history, failure = run(net, K0, tol, max_iter)
        if failure is None:
            break
        failures.append(failure)
    else:
        raise NashError("no scheme reached a Nash equilibrium from the start: " + "; ".join(failures)
                        + ". Try another start= or more max_iter")
    Minv = np.linalg.inv(M)
    Px = learnt_cost_matrices(net, K)
    P = np.stack([Minv.T @ p @ Minv for p in Px])
    P = 0.5 * (P + P.transpose(0, 2, 1))
    Ke = K @ Minv
    residuals, value_residuals = np.zeros(N), np.zeros(N)
    for i in range(N):
        br = best_response(net, K, i)
        if br.gain is None:
            residuals[i] = value_residuals[i] = np.inf
            continue
        residuals[i] = np.linalg.norm(Ke[i] - br.gain @ Minv)
        value_residuals[i] = np.linalg.norm(P[i] - Minv.T @ br.P @ Minv)
    return NashResult(net, P, Ke, np.linalg.eigvals(net.closed_loop(K)), residuals, value_residuals,
                      scheme, iterations, history, failures, start, coupling)


def nash_equilibrium(A, B, adjacency, pinning, Q_own, Q_neighbour, R, **options) -> NashResult:
    """The Nash oracle on plain matrices: :func:`graphical_game` (arguments, errors), then
    :func:`solve_nash` (``start``, ``margin``, ``tol``, ``max_iter``, ``schemes``)."""
    return solve_nash(graphical_game(A, B, adjacency, pinning, Q_own, Q_neighbour, R), **options)


def nash_of_loop(loop, *, linearise: bool = True, **options) -> NashResult:
    """The Nash oracle for an aci ``ClosedLoop`` or ``Experiment``: its agents linearised at the
    origin (:func:`linearised_network`), or, with ``linearise=False``, exactly linear agents only
    (:meth:`LinearNetwork.from_loop`, which refuses others); then :func:`solve_nash`."""
    loop = getattr(loop, "loop", loop)
    if linearise:
        net = linearised_network(loop)
    else:
        try:
            net = LinearNetwork.from_loop(loop)
        except ValueError as err:
            raise NashError(f"{err}; pass linearise=True for the network linearised at the "
                            f"origin") from None
    return solve_nash(net, **options)
