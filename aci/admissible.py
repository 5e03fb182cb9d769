"""Initial critic and actor weights beyond a number or a list: ``lqr`` and the block shorthand.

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

SHORTHAND_KEYS = ("own", "other")
FIT_POINTS = 2000
FIT_BOX = 3.0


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
    ``shorthand`` or ``lqr``; ``fit_error``: the relative RMS error of a fitted LQR value)."""

    weights: np.ndarray
    source: str
    lqr: LQRSolution | None = None
    fit_error: float = 0.0


def resolve(value, *, where: str, size: int, basis_cfg, basis_module, n_blocks: int, n: int,
            slot: int, lqr_solution=None, max_norm: float = math.inf) -> InitialWeights:
    """The initial weights that ``value`` (a number, a list, ``lqr`` or the shorthand) means.

    ``lqr_solution`` is a callable returning the agent's :class:`LQRSolution` (computed only
    when asked). Raises :class:`aci.config.ConfigError` naming ``where``.
    """
    from .config import ConfigError, weights_vector

    if isinstance(value, str) and value.strip().lower() == "lqr":
        try:
            solution = lqr_solution()
        except InitialWeightsError as err:
            raise ConfigError(f"{where}: lqr: {err}") from None
        except ConfigError:
            raise
        except Exception as err:  # user model code that autograd cannot linearise
            raise ConfigError(f"{where}: lqr: linearising the model at the origin by autograd "
                              f"failed: {type(err).__name__}: {err}; use torch operations in "
                              f"drift and input_gain, or give the weights by hand") from None
        pairs = quadratic_monomials(basis_cfg, n_blocks, n)
        if pairs is not None:
            return InitialWeights(value_weights(solution.P, pairs, slot, n, size), "lqr", solution)
        w, error = fitted_value_weights(basis_module, solution.P, slot, n, n_blocks, max_norm)
        return InitialWeights(w, "lqr", solution, error)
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
        raise ConfigError(f"{where}: expected a number, a list of {size} weights, lqr or "
                          f"{{own: [...]}}; got {value!r}")
    return InitialWeights(weights_vector(value, size, where), "given")


def _is_number_text(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def agent_initial_weights(cfg, graph, i: int, part: str) -> InitialWeights:
    """Agent ``i``'s (0-based) resolved ``critic`` or ``actor`` initial weights of ``cfg``.

    A fitted (non-quadratic) LQR value keeps ``||W|| <= actor.bound / 2``, inside the actor's
    projection ball with room to move (experiments/deeper_critic.py's choice).
    """
    from .basis import build_basis
    from .config import agent_dynamics, matrix
    from .dynamics import build_dynamics

    agent = cfg.agents[i]
    hood = graph.support(i)  # the basis slots; the own block sits at i's slot
    model = build_dynamics(agent_dynamics(cfg)[i])
    n, m = model.n_states, model.n_inputs
    basis = build_basis(agent.basis, len(hood), n)
    with torch.no_grad():
        size = basis(torch.zeros(len(hood) * n, dtype=torch.float64)).shape[-1]
    value = getattr(agent, part).initial_weights
    return resolve(value, where=f"agents.{i + 1}.{part}.initial_weights", size=size,
                   basis_cfg=agent.basis, basis_module=basis, n_blocks=len(hood), n=n,
                   slot=hood.index(i), max_norm=agent.actor.bound / 2,
                   lqr_solution=lambda: agent_lqr(model, graph, i, matrix(agent.Q, n, "Q"),
                                                  matrix(agent.R, m, "R")))
