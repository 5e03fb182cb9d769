"""Initial critic and actor weights beyond a number or a list: ``lqr``, ``cooperative``, ``nash`` and the block
shorthand.

``initial_weights: lqr`` (a deviation from the paper, whose weights start at one) gives agent i
the value ``V_i0 = e_i' P_i e_i`` of the LQR problem

    e_i' = A_i e_i + (d_i + a_i0) B_i u_i,   cost  integral of  e_i' Q_ii e_i + u_i' R_i u_i,

where ``A_i = df_i/dx (0)`` and ``B_i = g_i(0)`` linearise agent i's own model at the origin
(:func:`aci.dynamics.linearisation`, autograd) and ``P_i`` solves the continuous algebraic
Riccati equation (scipy). This treats the neighbours as already at consensus (``x_j' = 0`` in
``e_i' = (d_i + a_i0) x_i' - sum_j a_ij x_j'``): it is the agent's own stabilising feedback, not
a solution of the coupled problem, so the coupled start may still be inadmissible where agents
hear each other in a cycle; ``python -m aci.check`` tests it on the linearised network.

In a quadratic (or polynomial) basis ``V_i0`` is exact: the own-error block's monomials get
``P_aa`` (squares) and ``2 P_ab`` (products), every other weight 0; the actor's policy is then
``u_i = -(d_i + a_i0) R_i^-1 B_i' P_i e_i`` near the origin, the LQR feedback. Other bases get
the least-squares fit of ``V_i0`` on 2000 points uniform in ``[-3, 3]^D`` (the procedure of
experiments/deeper_critic.py), with the smallest ridge that keeps ``||W|| <= max_norm``.

``initial_weights: cooperative`` (also a deviation from the paper) is the cooperative regulator of
Zhang, Lewis and Das, "Optimal design for synchronization of cooperative systems: state feedback,
observer and output feedback", IEEE TAC 56(8), 2011 (docs/extending.md#cooperative). For
identical linear agents ``(A, B)``, take ``P`` from ``A'P + PA + Q - P B R^-1 B' P = 0`` and ``K = R^-1 B' P``; then
``u_i = -c K e_i`` stabilises the network on every graph with a spanning tree when

    c >= c_min = 1 / (2 min_k Re lambda_k(L + G)),

because the network's loop ``I (x) A - c (L + G) (x) B K`` has the eigenvalues of
``A - c lambda_k B K``, Hurwitz for ``Re(c lambda_k) >= 1/2`` by LQR's gain margin:
``(A - s B K)* P + P (A - s B K) = -Q - (2 Re s - 1) K' R K < 0``. The actor's policy
``u_i = -1/2 R_i^-1 g_i' L_sigma_i Wa_i`` (:mod:`aci.actor`) with only the own block of
``Wa_i`` nonzero, ``Wa_i' sigma_i = e_i' P_w e_i``, has ``(d sigma_i / d e_i)' Wa_i = 2 P_w e_i``
and ``(d sigma_i / d e_j)' Wa_i = 0`` for ``j != i``, so ``L_sigma_i Wa_i = 2 (d_i + a_i0) P_w e_i``
and, near the origin (``g_i(x_i) = B_i + O(x)``),

    u_i = -(d_i + a_i0) R_i^-1 B_i' P_w e_i.

``u_i = -c K_i e_i`` therefore needs ``P_w = c / (d_i + a_i0) P_i``: the own block holds the
Riccati solution scaled by ``c / (d_i + a_i0)``, every other weight 0, critic and actor alike.
Because the actor's form carries the factor ``d_i + a_i0``, the own block ``P_w = s P`` with one
scale ``s`` for every agent gives the loop ``I (x) A - s (D + G)(L + G) (x) B K``, governed by
``(D + G)(L + G)`` (a nonsingular M-matrix as well), Hurwitz for
``s >= 1 / (2 min_k Re lambda_k((D + G)(L + G)))``; :func:`coupling_gain` takes either matrix.
``lqr`` is neither: it solves the Riccati equation with the input matrix ``(d_i + a_i0) B_i``, so
with every ``d_i + a_i0 = s`` equal its loop is ``I (x) A - (D + G)^-1 (L + G) (x) s B K~``
(``K~ = R^-1 (s B)' P~``, ``P~`` its Riccati solution), and
LQR's gain margin covers it only while ``min_k Re lambda_k((D + G)^-1 (L + G)) >= 1/2``: always on
a graph without cycles (that matrix is then triangular with a unit diagonal), not on every cycle.
``c = COUPLING_MARGIN c_min`` (1.05, as the independent study of the any-graph issue); any
larger c works as well for identical agents. Heterogeneous agents get each agent's own ``(A_i, B_i)``, ``Q_ii``, ``R_i``
Riccati solution with the graph's c, a heuristic: the network's linearised loop
``blockdiag(A_i) - c blockdiag(B_i K_i) ((L + G) (x) I_n)`` is tested, and if it is not
Hurwitz, c is doubled, up to ``2^MAX_DOUBLINGS`` times; if none is, the option is a clear
error. The loop tested is the one ``python -m aci.check`` linearises for exact (quadratic,
polynomial) bases; for other bases the value ``e_i' P_w e_i`` is fitted, as for ``lqr``.

``initial_weights: nash`` (a deviation from the paper, like the two above) starts every agent at
its value in the feedback Nash equilibrium of the network's LQ graphical game, linearised at the
origin (:func:`aci.nash.solve_nash` on ``A_i = df_i/dx (0)``, ``B_i = g_i(0)`` and the config's
``Q_ii``, ``a_ij Q_ij``, ``R_i``; docs/nash.md), projected onto the agent's basis: ``V_i = e' P_i e``
with ``e' P_i e = sum_{p <= q} c_pq e_p e_q`` gets the weight ``c_pq`` at each of the basis'
monomials ``E_p E_q`` (:func:`aci.nash.project_value`), and the monomials the basis lacks are
dropped (the projection's residual says how much of the value that is). Where the basis covers the
value's support (``basis.support: extended`` always does) the start is the Nash equilibrium of
the linearised network itself: the actor's policy is ``u_i = -K_i e`` near the origin. Where it
does not, the projected policies are a different feedback, which need not stabilise:
``python -m aci.check`` reports each residual and the projected start's linearised loop. Only
bases with the quadratic monomials can hold the value (quadratic, polynomial; higher monomials
get 0); the agents must share ``n`` and ``m``.

The shorthand ``{own: [w...], other: 0}`` sets the own-error block's quadratic monomials (in the
basis' order: ``e_i1^2 .. e_in^2``, then ``e_ij e_ik`` for ``j < k``) and every other weight
(default 0); e.g. ``{own: [0.5, 1, 0]}`` is the single-agent W* in the own block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .basis import QuadraticBasis
from .values import ConfigError, matrix, weights_vector
from .warm_start import is_warm_start, run_weights

SHORTHAND_KEYS = ("own", "other")
FIT_POINTS = 2000
FIT_BOX = 3.0
COUPLING_MARGIN = 1.05
"""``c = COUPLING_MARGIN / (2 min_k Re lambda_k(L + G))``: 5% above the cooperative regulator's
bound, so that rounding cannot put an eigenvalue on the axis (the any-graph issue's independent study used 1.05)."""
MAX_DOUBLINGS = 6
"""Heterogeneous agents: c is doubled at most this many times (to 64 c) until the linearised
network is Hurwitz."""


class InitialWeightsError(ValueError):
    """Initial weights that cannot be built; the message says why and what to do."""


@dataclass(frozen=True)
class LQRSolution:
    """Agent i's LQR problem on its own error: ``A`` (n, n), ``B = (d_i + a_i0) g_i(0)`` (n, m),
    ``P`` (n, n) and the closed loop's eigenvalues ``eig(A - B R^-1 B' P)``."""

    A: np.ndarray
    B: np.ndarray
    P: np.ndarray
    closed_loop_eigenvalues: np.ndarray


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``P`` of ``A'P + PA - P B R^-1 B' P + Q = 0`` and ``eig(A - B R^-1 B' P)``.

    Raises :class:`InitialWeightsError` when ``(A, B)`` is not stabilisable (PBH test: a mode
    with ``Re(lambda) >= 0`` that ``B`` cannot reach) or scipy is missing. ``Q > 0`` makes the
    pair detectable.
    """
    try:
        from scipy.linalg import solve_continuous_are
    except ImportError:  # pragma: no cover - scipy is in the dev and lqr extras
        raise InitialWeightsError("initial_weights: lqr needs scipy; install it with "
                                  "pip install 'aci[lqr]' (or pip install scipy)") from None
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if lam.real >= -1e-9:
            pbh = np.hstack([A - lam * np.eye(n), B])
            if np.linalg.matrix_rank(pbh, tol=1e-9 * max(1.0, np.abs(pbh).max())) < n:
                raise InitialWeightsError(
                    f"the linearisation at the origin is not stabilisable: the mode lambda = "
                    f"{lam.real:.4g}{lam.imag:+.4g}j of A = {np.round(A, 6).tolist()} is not "
                    f"reached by B = {np.round(B, 6).tolist()} (PBH rank < {n}); no linear feedback "
                    f"stabilises it, so give initial weights by hand")
    try:
        P = solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise InitialWeightsError(f"the Riccati equation of the linearisation has no stabilising "
                                  f"solution ({err})") from None
    K = np.linalg.solve(R, B.T @ P)
    eig = np.linalg.eigvals(A - B @ K)
    if not np.all(eig.real < 0):
        raise InitialWeightsError(f"the LQR feedback of the linearisation does not stabilise it "
                                  f"(eigenvalues {np.round(eig, 4).tolist()})")
    return (P + P.T) / 2, eig


def agent_lqr(model, graph, i: int, Q: np.ndarray, R: np.ndarray) -> LQRSolution:
    """Agent ``i``'s (0-based) LQR problem on ``e_i`` with the neighbours at consensus."""
    from .dynamics import linearisation

    A, g0 = (t.numpy() for t in linearisation(model))
    B = (graph.in_degree[i] + graph.pinning[i]) * g0
    P, eig = lqr(A, B, Q, R)
    return LQRSolution(A, B, P, eig)


def coupling_gain(matrix: np.ndarray, margin: float = COUPLING_MARGIN) -> float:
    """``c = margin / (2 min_k Re lambda_k(matrix))`` (Zhang, Lewis, Das 2011; docs/extending.md#cooperative).

    ``matrix`` (N, N) is ``L + G`` for ``u_i = -c K e_i``, or ``(D + G)(L + G)`` for own blocks
    ``s P`` in the actor's form (module docstring). ``margin = 1`` is the bound itself, at which
    the identical-agent loop is still Hurwitz (Q > 0). Raises :class:`InitialWeightsError` when an
    eigenvalue has ``Re <= 0``: the graph then has no spanning tree from the leader.
    """
    lam = np.linalg.eigvals(np.asarray(matrix, dtype=float))
    smallest = float(lam.real.min())
    if not smallest > 0:
        raise InitialWeightsError(f"min Re lambda(L + G) = {smallest:.4g} <= 0: some agent is not "
                                  f"reachable from the leader, and no coupling gain helps")
    return margin / (2 * smallest)


@dataclass(frozen=True)
class CooperativeStart:
    """The network's cooperative start (module docstring).

    ``c``: the coupling gain used; ``c_min = 1 / (2 min_k Re lambda_k(L + G))``; ``riccati``:
    each agent's :class:`LQRSolution` of ``(A_i, B_i = g_i(0), Q_ii, R_i)``, unscaled; ``tried``:
    ``(c, largest real part of the linearised network)`` for each c tried, the last one ``c``'s.
    """

    c: float
    c_min: float
    riccati: tuple
    tried: tuple

    @property
    def doublings(self) -> int:
        return len(self.tried) - 1

    @property
    def largest_real_part(self) -> float:
        return self.tried[-1][1]


@dataclass(frozen=True)
class CooperativeSolution:
    """Agent i's share of the cooperative start: ``P = c / (d_i + a_i0) P_i`` (n, n), the value
    its own block holds, which makes the actor's policy ``u_i = -c K_i e_i`` near the origin;
    ``riccati`` its ``P_i``; ``network`` the :class:`CooperativeStart`."""

    P: np.ndarray
    riccati: LQRSolution
    network: CooperativeStart


def network_largest_real_part(A_blocks, BK_blocks, pinned_laplacian: np.ndarray, c: float,
                              spectrum: np.ndarray | None = None) -> float:
    """``max Re lambda`` of :func:`network_loop`.

    With ``spectrum``, the eigenvalues ``lambda_k`` of ``L + G``, the agents must be identical
    (one ``A``, one ``B K``): the loop ``I (x) A - c (L + G) (x) B K`` is then similar to a block
    triangular matrix with the blocks ``A - c lambda_k B K`` (a Schur form of ``L + G``, Fax and
    Murray 2004), so its spectrum is theirs: ``N`` eigenproblems of ``n x n`` instead of one of
    ``N n x N n`` (O(N) after the O(N^3) ``spectrum``, which is 8x cheaper at n = 2; the same
    value to rounding, tests/test_cooperative.py).
    """
    if spectrum is None:
        return float(np.linalg.eigvals(network_loop(A_blocks, BK_blocks, pinned_laplacian, c)).real.max())
    A, BK = np.asarray(A_blocks[0], dtype=complex), np.asarray(BK_blocks[0], dtype=complex)
    blocks = A[None] - c * np.asarray(spectrum)[:, None, None] * BK[None]
    return float(np.linalg.eigvals(blocks).real.max())


def network_loop(A_blocks, BK_blocks, pinned_laplacian: np.ndarray, c: float) -> np.ndarray:
    """``blockdiag(A_i) - c blockdiag(B_i K_i) ((L + G) (x) I_n)`` (N n, N n): the linearised
    network under ``u_i = -c K_i e_i`` (``e = ((L + G) (x) I_n) x``, ``x_i' = A_i x_i + B_i u_i``)."""
    from scipy.linalg import block_diag

    n = A_blocks[0].shape[0]
    return block_diag(*A_blocks) - c * block_diag(*BK_blocks) @ np.kron(pinned_laplacian, np.eye(n))


_COOPERATIVE_CACHE: list = []  # (cfg, graph, adjacency, pinning, CooperativeStart): one solve per config


def cooperative_start(cfg, graph) -> CooperativeStart:
    """The coupling gain and every agent's Riccati solution for ``cfg`` on ``graph``.

    ``c = COUPLING_MARGIN c_min``, doubled (at most ``MAX_DOUBLINGS`` times) while the linearised
    network :func:`network_loop` has an eigenvalue with ``Re >= 0``. Raises
    :class:`InitialWeightsError` when none is Hurwitz or an agent's linearisation is not
    stabilisable.
    """
    # Every agent asks (and the validation and the build each once): the graph object is looked
    # up first, so that the N x N comparison is not made N times.
    for entry in _COOPERATIVE_CACHE:
        if entry[0] is cfg and (entry[1] is graph or (np.array_equal(entry[2], graph.adjacency)
                                                      and np.array_equal(entry[3], graph.pinning))):
            return entry[4]
    from .dynamics import build_dynamics, linearisation

    riccati, input_feedback = [], []
    solved: dict = {}  # agents of the same model, Q and R share one linearisation and Riccati solve
    for j, (agent, dyn) in enumerate(zip(cfg.agents, cfg.agent_dynamics(), strict=True)):
        key = (repr(dyn), repr(agent.Q), repr(agent.R))
        if key not in solved:
            model = build_dynamics(dyn)
            A, B = (t.numpy() for t in linearisation(model))
            Q = matrix(agent.Q, model.n_states, f"agents.{j + 1}.Q")
            R = matrix(agent.R, model.n_inputs, f"agents.{j + 1}.R")
            try:
                P, eig = lqr(A, B, Q, R)
            except InitialWeightsError as err:
                raise InitialWeightsError(f"agent {j + 1}: {err}") from None
            solved[key] = (LQRSolution(A, B, P, eig), B @ np.linalg.solve(R, B.T @ P))  # B_i K_i
        riccati.append(solved[key][0])
        input_feedback.append(solved[key][1])
    c_min = coupling_gain(graph.pinned_laplacian, margin=1.0)
    tried = []
    # identical agents: the network's spectrum from N blocks of n x n, not one of N n x N n
    spectrum = np.linalg.eigvals(graph.pinned_laplacian) if len(solved) == 1 else None
    for k in range(MAX_DOUBLINGS + 1):
        c = COUPLING_MARGIN * c_min * 2**k
        tried.append((c, network_largest_real_part([r.A for r in riccati], input_feedback,
                                                   graph.pinned_laplacian, c, spectrum)))
        if tried[-1][1] < 0:
            break
    else:
        listed = ", ".join(f"c = {c:.4g}: {re:+.4g}" for c, re in tried)
        raise InitialWeightsError(
            f"no coupling gain makes the linearised network Hurwitz (largest real parts {listed}); "
            f"c >= c_min = 1 / (2 min Re lambda(L + G)) = {c_min:.4g} is a guarantee only for "
            f"identical agents, and these agents' linearisations differ too much for one gain: "
            f"give initial weights by hand and check them with python -m aci.check")
    start = CooperativeStart(c, c_min, tuple(riccati), tuple(tried))
    _COOPERATIVE_CACHE[:] = [(cfg, graph, graph.adjacency.copy(), graph.pinning.copy(), start),
                             *_COOPERATIVE_CACHE[:3]]
    return start


def agent_cooperative(cfg, graph, i: int) -> CooperativeSolution:
    """Agent ``i``'s (0-based) :class:`CooperativeSolution`: its own block ``c / (d_i + a_i0) P_i``."""
    start = cooperative_start(cfg, graph)
    scale = start.c / (graph.in_degree[i] + graph.pinning[i])
    return CooperativeSolution(scale * start.riccati[i].P, start.riccati[i], start)


def linear_network(cfg, graph):
    """The config's network linearised at the origin, as an :class:`aci.oracle.LinearNetwork`:
    ``A_i = df_i/dx (0)``, ``B_i = g_i(0)`` per agent (:func:`aci.dynamics.linearisation`), the
    state weights per critic-support slot as :func:`aci.experiment.build` lays them out (``Q_ii``
    at ``i``'s slot, ``a_ij Q_ij`` at an in-neighbour's, 0 at a wider support's other slots) and
    ``R_i``. Raises :class:`InitialWeightsError` when the agents differ in ``n`` or ``m``."""
    from .dynamics import build_dynamics, linearisation
    from .oracle import LinearNetwork

    A, B, R = [], [], []
    for dyn in cfg.agent_dynamics():
        a, b = (t.numpy() for t in linearisation(build_dynamics(dyn)))
        A.append(a)
        B.append(b)
    if len({a.shape for a in A}) > 1 or len({b.shape for b in B}) > 1:
        raise InitialWeightsError(f"the Nash oracle needs agents of one size; these have (n, m) = "
                                  f"{[b.shape for b in B]}: give initial weights by hand")
    n, m = B[0].shape
    weights = np.zeros((graph.n_agents, graph.max_neighbourhood, n, n))
    for i, agent in enumerate(cfg.agents):
        for slot, j in enumerate(graph.support(i)):
            if j == i:
                weights[i, slot] = matrix(agent.Q, n, f"agents.{i + 1}.Q")
            elif (j + 1) in agent.Q_neighbours:
                weights[i, slot] = graph.adjacency[i, j] * matrix(
                    agent.Q_neighbours[j + 1], n, f"agents.{i + 1}.Q_neighbours")
        R.append(matrix(agent.R, m, f"agents.{i + 1}.R"))
    return LinearNetwork(graph, np.stack(A), np.stack(B), weights, np.stack(R))


@dataclass(frozen=True)
class NashSolution:
    """Agent ``agent``'s (0-based) share of the Nash start: ``projection``
    (:class:`aci.oracle.Projection`) of its Nash value onto its basis over ``E_i``, and ``network``
    the :class:`aci.nash.NashResult` of the linearised network (scheme, iterations, loop
    eigenvalues, best-response residual)."""

    agent: int
    projection: object
    network: object

    @property
    def P(self) -> np.ndarray:
        """The Nash value's matrix ``P_i`` on the network's error ``e`` (N n, N n)."""
        return self.network.P[self.agent]


_NASH_CACHE: list = []  # (cfg, adjacency, pinning, supports, NashResult): one solve per config


def nash_start(cfg, graph):
    """The feedback Nash equilibrium of ``cfg``'s network linearised at the origin
    (:func:`linear_network`, then :func:`aci.nash.solve_nash` from the cooperative regulator).
    Raises :class:`InitialWeightsError` with the oracle's reason when it finds none."""
    for entry in _NASH_CACHE:
        if (entry[0] is cfg and np.array_equal(entry[1], graph.adjacency)
                and np.array_equal(entry[2], graph.pinning) and entry[3] == graph.supports):
            return entry[4]
    from .nash import NashError, solve_nash

    try:
        result = solve_nash(linear_network(cfg, graph))
    except NashError as err:
        raise InitialWeightsError(f"the Nash oracle found no equilibrium of the network "
                                  f"linearised at the origin: {err}") from None
    _NASH_CACHE[:] = [(cfg, graph.adjacency.copy(), graph.pinning.copy(), list(graph.supports), result),
                      *_NASH_CACHE[:3]]
    return result


def agent_nash(cfg, graph, i: int, basis) -> NashSolution:
    """Agent ``i``'s (0-based) Nash value projected onto ``basis`` over ``graph.support(i)``."""
    from .nash import project_value

    result = nash_start(cfg, graph)
    projection = project_value(result.P[i], graph.support(i), result.network.n_states, basis)
    return NashSolution(i, projection, result)


def quadratic_monomials(basis_cfg, n_blocks: int, n: int):
    """The ``(p, q)`` index pairs of the basis' quadratic monomials ``E_p E_q`` (its first
    weights), or None for a basis without them (mlp, user classes)."""
    if basis_cfg.kind in ("quadratic", "polynomial"):
        return QuadraticBasis.monomials(n_blocks, n, basis_cfg.cross_terms)
    return None


def own_block_weights(own: np.ndarray, pairs, slot: int, n: int, size: int,
                      other: float = 0.0) -> np.ndarray:
    """Weights with the own block's quadratic monomials (slot ``slot``) set from ``own``, in
    the basis' order (squares, then products ``j < k``), every other weight ``other``."""
    w = np.full(size, float(other))
    lo, hi = slot * n, (slot + 1) * n
    own_index = [k for k, (p, q) in enumerate(pairs) if lo <= p < hi and lo <= q < hi]
    w[own_index] = own
    return w


def value_weights(P: np.ndarray, pairs, slot: int, n: int, size: int) -> np.ndarray:
    """Exact weights of ``e_slot' P e_slot`` in a basis whose first monomials are ``pairs``."""
    w = np.zeros(size)
    lo = slot * n
    for k, (p, q) in enumerate(pairs):
        if lo <= p < lo + n and lo <= q < lo + n:
            a, b = p - lo, q - lo
            w[k] = P[a, a] if a == b else 2 * P[a, b]
    return w


def fitted_value_weights(basis, P: np.ndarray, slot: int, n: int, n_blocks: int,
                         max_norm: float = math.inf, seed: int = 0) -> tuple[np.ndarray, float]:
    """Least-squares weights of ``basis`` for the value ``e_slot' P e_slot`` on 2000 points
    uniform in [-3, 3]^D, ridge ``lam = rho tr(F'F) / M`` with the smallest ``rho`` in 0, 1e-10,
    ..., 1 whose weights have ``||w|| <= max_norm`` (as experiments/deeper_critic.py); also the
    relative RMS error of the fitted value."""
    gen = torch.Generator().manual_seed(seed)
    D = n_blocks * n
    E = 2 * FIT_BOX * torch.rand(FIT_POINTS, D, generator=gen, dtype=torch.float64) - FIT_BOX
    e = E[:, slot * n:(slot + 1) * n]
    target = ((e @ torch.as_tensor(P)) * e).sum(-1)
    with torch.no_grad():
        F = basis(E).to(torch.float64)
    w, error = bounded_least_squares(F, target, max_norm)
    return w.numpy(), error


def bounded_least_squares(F: torch.Tensor, target: torch.Tensor, max_norm: float):
    """``argmin ||F w - target||`` with the smallest ridge (relative to ``trace(F'F) / M``, from
    0 up to 1) whose solution has ``||w|| <= max_norm``; and the relative RMS error of the fit."""
    gram, M = F.T @ F, F.shape[1]
    for rho in (0.0, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2, 1.0):
        lam = rho * torch.trace(gram) / M
        w = torch.linalg.solve(gram + lam * torch.eye(M, dtype=gram.dtype), F.T @ target)
        if w.norm() <= max_norm:
            break
    return w, ((F @ w - target).norm() / target.norm()).item()


@dataclass(frozen=True)
class InitialWeights:
    """Resolved initial weights of one agent and how they were made (``source``: ``given``,
    ``shorthand``, ``lqr``, ``cooperative``, ``nash`` or ``from_run``; ``fit_error``: the relative RMS error of a
    fitted value; ``lqr``: the Riccati solution used, ``cooperative``: the cooperative start's
    share, ``nash``: the Nash start's share)."""

    weights: np.ndarray
    source: str
    lqr: LQRSolution | None = None
    fit_error: float = 0.0
    cooperative: CooperativeSolution | None = None
    nash: NashSolution | None = None


def _solved(solve, where: str, kind: str):
    """``solve()`` of an initial-weights design (``lqr``, ``cooperative``, ``nash``), its failures
    as one :class:`ConfigError` naming ``where`` and ``kind``."""
    try:
        return solve()
    except InitialWeightsError as err:
        raise ConfigError(f"{where}: {kind}: {err}") from None
    except ConfigError:
        raise
    except Exception as err:  # user model code that autograd cannot linearise
        raise ConfigError(f"{where}: {kind}: linearising the model at the origin by autograd "
                          f"failed: {type(err).__name__}: {err}; use torch operations in "
                          f"drift and input_gain, or give the weights by hand") from None


def resolve(value, *, where: str, size: int, basis_cfg, basis_module, n_blocks: int, n: int,
            slot: int, lqr_solution=None, max_norm: float = math.inf,
            cooperative_solution=None, nash_solution=None, agent: int = 0,
            part: str = "critic") -> InitialWeights:
    """The initial weights that ``value`` (a number, a list, ``lqr``, ``cooperative``, ``nash``,
    the shorthand or ``{from_run: DIR}``, agent ``agent``'s ``part`` weights of a run:
    :mod:`aci.warm_start`) means.

    ``lqr_solution``, ``cooperative_solution`` and ``nash_solution`` are callables returning the
    agent's :class:`LQRSolution`, :class:`CooperativeSolution` and :class:`NashSolution`
    (``nash_solution(basis_module)``; computed only when asked). Raises
    :class:`aci.config.ConfigError` naming ``where``.
    """
    if is_warm_start(value):
        return InitialWeights(run_weights(value, where=where, agent=agent, part=part, size=size,
                                          basis_kind=basis_cfg.kind), "from_run")
    kind = value.strip().lower() if isinstance(value, str) else None
    if kind == "nash":
        if quadratic_monomials(basis_cfg, n_blocks, n) is None:
            raise ConfigError(f"{where}: nash: the Nash value of the linearised network is a quadratic "
                              f"form, which only a basis with the quadratic monomials holds (quadratic "
                              f"or polynomial); this basis is {basis_cfg.kind!r}: use a quadratic basis "
                              f"(basis.support: extended holds the value exactly), or lqr or "
                              f"cooperative, whose value is fitted to any basis")
        solution = _solved(lambda: nash_solution(basis_module), where, kind)
        return InitialWeights(np.asarray(solution.projection.weights, float), "nash", nash=solution)
    if kind in ("lqr", "cooperative"):
        solution = _solved(lqr_solution if kind == "lqr" else cooperative_solution, where, kind)
        riccati = solution if kind == "lqr" else solution.riccati
        cooperative = solution if kind == "cooperative" else None
        pairs = quadratic_monomials(basis_cfg, n_blocks, n)
        if pairs is not None:
            return InitialWeights(value_weights(solution.P, pairs, slot, n, size), kind, riccati,
                                  cooperative=cooperative)
        w, error = fitted_value_weights(basis_module, solution.P, slot, n, n_blocks, max_norm)
        return InitialWeights(w, kind, riccati, error, cooperative)
    if isinstance(value, dict):
        unknown = [k for k in value if k not in SHORTHAND_KEYS]
        if unknown or "own" not in value:
            raise ConfigError(f"{where}: the block shorthand is {{own: [...], other: 0}} (own: the "
                              f"own-error block's quadratic weights; other: every other weight); "
                              f"got keys {list(value)}")
        pairs = quadratic_monomials(basis_cfg, n_blocks, n)
        if pairs is None:
            raise ConfigError(f"{where}: the block shorthand needs a quadratic or polynomial basis "
                              f"(this one is {basis_cfg.kind!r}); give {size} weights, a scalar or lqr")
        n_own = n + math.comb(n, 2)
        own = weights_vector(value["own"], n_own, f"{where}.own")
        other = value.get("other", 0.0)
        if isinstance(other, bool) or not isinstance(other, (int, float)) or not math.isfinite(other):
            raise ConfigError(f"{where}.other: expected a finite number, got {other!r}")
        return InitialWeights(own_block_weights(own, pairs, slot, n, size, other), "shorthand")
    if isinstance(value, str) and not _is_number_text(value):
        raise ConfigError(f"{where}: expected a number, a list of {size} weights, lqr, cooperative, "
                          f"nash or {{own: [...]}}; got {value!r}")
    return InitialWeights(weights_vector(value, size, where), "given")


def _is_number_text(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def agent_initial_weights(cfg, graph, i: int, part: str, *, model=None, basis=None) -> InitialWeights:
    """Agent ``i``'s (0-based) resolved ``critic`` or ``actor`` initial weights of ``cfg``.

    ``model`` and ``basis``: agent i's model and basis module in float64, where the caller has
    them (the check pass, :func:`aci.validate.validate`); built from ``cfg`` otherwise.
    A fitted (non-quadratic) LQR value keeps ``||W|| <= actor.bound / 2``, inside the actor's
    projection ball with room to move (experiments/deeper_critic.py's choice).
    """
    from .basis import build_basis
    from .dynamics import build_dynamics

    agent = cfg.agents[i]
    hood = graph.support(i)  # the basis slots; the own block sits at i's slot
    model = build_dynamics(cfg.agent_dynamics()[i]) if model is None else model
    n, m = model.n_states, model.n_inputs
    basis = build_basis(agent.basis, len(hood), n) if basis is None else basis
    with torch.no_grad():
        size = basis(torch.zeros(len(hood) * n, dtype=torch.float64)).shape[-1]
    value = getattr(agent, part).initial_weights
    return resolve(value, where=f"agents.{i + 1}.{part}.initial_weights", size=size,
                   basis_cfg=agent.basis, basis_module=basis, n_blocks=len(hood), n=n,
                   slot=hood.index(i), max_norm=agent.actor.bound / 2, agent=i, part=part,
                   lqr_solution=lambda: agent_lqr(model, graph, i, matrix(agent.Q, n, "Q"),
                                                  matrix(agent.R, m, "R")),
                   cooperative_solution=lambda: agent_cooperative(cfg, graph, i),
                   nash_solution=lambda module: agent_nash(cfg, graph, i, module))


def check_initial_weights(cfg, graph, i: int, errors, *, model=None,
                          basis=None) -> tuple[InitialWeights | None, InitialWeights | None]:
    """Agent ``i``'s ``critic.initial_weights`` and ``actor.initial_weights`` (0-based ``i``):
    each resolves (:func:`agent_initial_weights`, with ``model`` and ``basis`` if given), and
    ``Wa(0)`` lies in the actor's projection ball. Each error goes to ``errors``
    (:class:`aci.values.Errors`). Returns the resolved ``(critic, actor)`` weights, None for
    one that failed."""
    where, bound = f"agents.{i + 1}", cfg.agents[i].actor.bound
    critic = actor = None
    with errors.check():
        critic = agent_initial_weights(cfg, graph, i, "critic", model=model, basis=basis)
    with errors.check():
        resolved = agent_initial_weights(cfg, graph, i, "actor", model=model, basis=basis)
        wa = resolved.weights
        if np.linalg.norm(wa) > bound:
            raise ConfigError(
                f"{where}.actor.initial_weights: ||Wa(0)|| = {np.linalg.norm(wa):.4g} lies outside "
                f"the projection ball ||Wa|| <= actor.bound = {bound:g}; start inside it"
            )
        actor = resolved
    return critic, actor
