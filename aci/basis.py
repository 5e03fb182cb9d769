"""Critic bases ``sigma_i(E_i)`` (paper eq. (V*NN)) and their evaluation over a network.

A basis is any ``nn.Module`` mapping the flattened neighbourhood error ``E_i`` of shape
(..., K_i * n) to features (..., M_i). The critic is linear in its weights, ``Vhat_i = Wc_i'
sigma_i(E_i)``; what computes ``sigma_i`` is free. The jacobians ``d sigma_i / d e_k`` come from
forward-mode autograd (:mod:`aci.autodiff`), never from hand-written derivatives.

:class:`NetworkBasis` evaluates the bases of all agents: agents whose basis modules compute the
same function (same class, neighbourhood size and tensors) are evaluated in one batched call; the
outputs are zero-padded to ``M = max_i M_i`` features and ``K`` neighbourhood slots. A basis
class may also stack agents whose bases differ (``QuadraticBasis.batched``): the whole network of
quadratic bases, of any neighbourhood sizes and with or without cross terms, is then one call.

:data:`BASES` is the registry used by configs (``basis.kind``): ``quadratic`` (the paper's
table), ``polynomial`` (monomials of total degree 2..d), ``mlp`` (a fixed random network); a
``kind`` of the form ``module:Class`` names a user class. :func:`build_basis` builds one agent's
basis from its :class:`~aci.config.BasisConfig`. Every basis vanishes with its gradient at
``E = 0``: quadratic and polynomial bases by their monomials, the others through
:class:`Centered`.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Sequence

import torch
from torch import nn

from .autodiff import value_and_directional_derivatives, value_and_jacobian
from .bases import BasisError
from .bases.centered import Centered, weighted_gradient  # noqa: F401  (aci.basis.weighted_gradient)
from .bases.mlp import ACTIVATION_DERIVATIVES, ACTIVATIONS, MLPBasis  # noqa: F401
from .bases.polynomial import PolynomialBasis  # noqa: F401
from .bases.quadratic import QuadraticBasis, StackedQuadraticBasis  # noqa: F401
from .plugins import NOT_RELOADABLE, PythonObject, import_user_class, not_reloadable_message
from .values import ConfigError


class NetworkBasis(nn.Module):
    """All agents' bases, evaluated together with their jacobians.

    Parameters
    ----------
    bases : sequence of nn.Module, one per agent
        Agent ``i``'s basis maps (..., K_i * n) to (..., M_i).
    neighbourhood_sizes : sequence of int
        ``K_i = |{i} | N_i|``.
    n_states : int
        ``n``.
    """

    def __init__(self, bases: Sequence[nn.Module], neighbourhood_sizes: Sequence[int],
                 n_states: int, dtype=torch.float64):
        super().__init__()
        self.bases = nn.ModuleList(bases)
        self.n_states = n_states
        self.neighbourhood_sizes = [int(k) for k in neighbourhood_sizes]
        self.n_basis_per_agent = []
        for i, (basis, k) in enumerate(zip(self.bases, self.neighbourhood_sizes, strict=True)):
            with torch.no_grad():
                out = basis(torch.zeros(k * n_states, dtype=dtype))
            if out.ndim != 1:
                raise ValueError(
                    f"agent {i + 1}: the basis must map a vector of size {k * n_states} to a "
                    f"vector of features, got output shape {tuple(out.shape)}"
                )
            self.n_basis_per_agent.append(out.shape[0])
        self.n_basis = max(self.n_basis_per_agent)
        self.max_neighbourhood = max(self.neighbourhood_sizes)
        mask = torch.zeros(len(bases), self.n_basis, dtype=torch.bool)
        for i, m in enumerate(self.n_basis_per_agent):
            mask[i, :m] = True
        self.register_buffer("mask", mask)
        self._build_groups()

    def _signature(self, i):
        """Agents whose bases compute the same function share one batched evaluation."""
        basis = self.bases[i]
        tensors = tuple((name, tuple(t.shape), t.dtype, t.detach().cpu().numpy().tobytes())
                        for name, t in itertools.chain(basis.named_parameters(),
                                                       basis.named_buffers()))
        return type(basis), repr(basis), tensors, self.neighbourhood_sizes[i]

    def _build_groups(self):
        """``groups``: agents computing the same function; ``units``: what one call evaluates.

        A basis class with a ``batched(bases, neighbourhood_sizes, n_states)`` classmethod
        evaluates all its agents in one call, whatever their sizes (one unit per class); other
        classes get one unit per group of identical bases.
        """
        groups: dict = {}
        for i in range(len(self.bases)):
            groups.setdefault(self._signature(i), []).append(i)
        self.groups = list(groups.values())
        by_class: dict = {}
        for members in self.groups:
            by_class.setdefault(type(self.bases[members[0]]), []).append(members)
        units = []  # (module, members, K_u, M_u)
        for cls, class_groups in by_class.items():
            if hasattr(cls, "batched") and len(class_groups) > 1:
                members = sorted(i for g in class_groups for i in g)
                sizes = [self.neighbourhood_sizes[i] for i in members]
                module = cls.batched([self.bases[i] for i in members], sizes, self.n_states)
                units.append((module, members, max(sizes),
                              max(self.n_basis_per_agent[i] for i in members)))
            else:
                for members in class_groups:
                    units.append((self.bases[members[0]], members,
                                  self.neighbourhood_sizes[members[0]],
                                  self.n_basis_per_agent[members[0]]))
        self.unit_modules = nn.ModuleList([u[0] for u in units])
        self.unit_members = [u[1] for u in units]
        self.unit_slots = [u[2] for u in units]
        self.unit_features = [u[3] for u in units]
        order = [i for members in self.unit_members for i in members]
        inverse = torch.empty(len(order), dtype=torch.long)
        inverse[torch.tensor(order)] = torch.arange(len(order))
        self.register_buffer("inverse_order", inverse)
        for u, members in enumerate(self.unit_members):
            self.register_buffer(f"unit_{u}_index", torch.tensor(members))
        # One unit over all agents in order, reading every slot: no gather, pad or reorder.
        self.single_unit = (len(units) == 1 and order == list(range(len(self.bases)))
                            and self.unit_slots[0] == self.max_neighbourhood)

    def forward(self, E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features and jacobians for every agent.

        Parameters
        ----------
        E : tensor (B, N, K, n)
            Padded neighbourhood errors (``GraphOperators.gather_neighbourhood(e)``).

        Returns
        -------
        sigma : tensor (B, N, M)
            ``sigma_i(E_i)``, zero beyond ``M_i``.
        jacobian : tensor (B, N, M, K, n)
            ``d sigma_i / d e_k`` for each neighbourhood slot ``k`` (forward-mode autograd), zero
            beyond ``M_i`` and ``K_i``.
        """
        n, M, K = self.n_states, self.n_basis, self.max_neighbourhood
        B = E.shape[0]
        if self.single_unit:
            sig, jac = value_and_jacobian(self.unit_modules[0], E.flatten(-2))
            return sig, jac.reshape(B, -1, M, K, n)
        sigmas, jacobians = [], []
        for u, members in enumerate(self.unit_members):
            k_u, m_u = self.unit_slots[u], self.unit_features[u]
            index = getattr(self, f"unit_{u}_index")
            E_u = E[:, index, :k_u, :].reshape(B, len(members), k_u * n)
            sig, jac = value_and_jacobian(self.unit_modules[u], E_u)
            jac = jac.reshape(B, len(members), m_u, k_u, n)
            sigmas.append(nn.functional.pad(sig, (0, M - m_u)))
            jacobians.append(nn.functional.pad(jac, (0, 0, 0, K - k_u, 0, M - m_u)))
        if len(sigmas) == 1:
            sigma, jacobian = sigmas[0], jacobians[0]
        else:
            sigma, jacobian = torch.cat(sigmas, dim=1), torch.cat(jacobians, dim=1)
        return sigma[:, self.inverse_order], jacobian[:, self.inverse_order]

    def directional(self, E: torch.Tensor, tangents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features and directional derivatives for every agent, without the full jacobian.

        Parameters
        ----------
        E : tensor (B, N, K, n)
            Padded neighbourhood errors, as in :meth:`forward`.
        tangents : tensor (T, B, N, K, n)
            ``T`` directions ``v_t`` per agent, laid out like ``E``.

        Returns
        -------
        sigma : tensor (B, N, M)
        derivatives : tensor (T, B, N, M)
            ``sum_k (d sigma_i / d e_k) v_{t,k}``: :meth:`forward`'s jacobian contracted with
            each direction, by one forward-mode pass with ``T`` tangents instead of ``K n``
            (:func:`aci.autodiff.value_and_directional_derivatives`).
        """
        M = self.n_basis
        B, T = E.shape[0], tangents.shape[0]
        if self.single_unit:
            return value_and_directional_derivatives(self.unit_modules[0], E.flatten(-2), tangents.flatten(-2))
        sigmas, derivatives = [], []
        for u, members in enumerate(self.unit_members):
            k_u, m_u = self.unit_slots[u], self.unit_features[u]
            index = getattr(self, f"unit_{u}_index")
            E_u = E[:, index, :k_u, :].reshape(B, len(members), -1)
            V_u = tangents[:, :, index, :k_u, :].reshape(T, B, len(members), -1)
            sig, der = value_and_directional_derivatives(self.unit_modules[u], E_u, V_u)
            sigmas.append(nn.functional.pad(sig, (0, M - m_u)))
            derivatives.append(nn.functional.pad(der, (0, M - m_u)))
        if len(sigmas) == 1:
            sigma, derivative = sigmas[0], derivatives[0]
        else:
            sigma, derivative = torch.cat(sigmas, dim=1), torch.cat(derivatives, dim=2)
        return sigma[:, self.inverse_order], derivative[:, :, self.inverse_order]




# ---------------------------------------------------------------------------- the registry
def _reject_unused(cfg, kind: str, used: tuple[str, ...]) -> None:
    """Fields of :class:`~aci.config.BasisConfig` that ``kind`` does not use must stay unset."""
    for name in ("degree", "hidden", "activation", "seed", "options"):
        if name not in used and getattr(cfg, name) is not None:
            raise BasisError(name, f"not used by basis kind {kind!r} (got {getattr(cfg, name)!r}); "
                                   f"remove it")


def _integer(value, field: str, minimum: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise BasisError(field, f"must be an integer >= {minimum} ({what}), got {value!r}")
    return value


def quadratic_basis(cfg, n_blocks: int, n_states: int, dtype) -> nn.Module:
    """``kind: quadratic`` (fields: ``cross_terms``): :class:`QuadraticBasis`, the paper's table."""
    _reject_unused(cfg, "quadratic", ())
    return QuadraticBasis(n_blocks, n_states, cross_terms=cfg.cross_terms, dtype=dtype)


MAX_POLYNOMIAL_FEATURES = 2000
"""The critic's gain is M x M per agent: far beyond this it would not fit in memory."""


def polynomial_basis(cfg, n_blocks: int, n_states: int, dtype) -> nn.Module:
    """``kind: polynomial`` (fields: ``degree`` >= 2, ``cross_terms``): :class:`PolynomialBasis`."""
    _reject_unused(cfg, "polynomial", ("degree",))
    if cfg.degree is None:
        raise BasisError("degree", "missing: kind polynomial needs the highest total degree, an "
                                   "integer >= 2 (monomials of degree 2..degree)")
    degree = _integer(cfg.degree, "degree", 2, "monomials of degree 2..degree; no linear terms")
    size = PolynomialBasis.size(n_blocks, n_states, min(degree, 64), cfg.cross_terms)
    if degree > 64 or size > MAX_POLYNOMIAL_FEATURES:
        raise BasisError("degree", f"degree {degree} gives more than {MAX_POLYNOMIAL_FEATURES} "
                                   f"monomials for {n_blocks} blocks of {n_states} states; lower it")
    return PolynomialBasis(n_blocks, n_states, degree=degree, cross_terms=cfg.cross_terms, dtype=dtype)


MAX_WIDTH = 2000
"""Widest hidden layer of ``kind: mlp`` (the last width is M, and the critic's gain is M x M)."""


def mlp_basis(cfg, n_blocks: int, n_states: int, dtype) -> nn.Module:
    """``kind: mlp`` (fields: ``hidden`` widths, ``activation`` = softplus, ``seed`` = 0):
    :class:`MLPBasis` inside :class:`Centered`."""
    _reject_unused(cfg, "mlp", ("hidden", "activation", "seed"))
    hidden = cfg.hidden
    if hidden is None:
        raise BasisError("hidden", "missing: kind mlp needs the hidden widths, e.g. [16] or [16, 16] "
                                   "(the last width is the number of features M)")
    if isinstance(hidden, int) and not isinstance(hidden, bool):
        hidden = [hidden]
    if not isinstance(hidden, (list, tuple)) or not hidden or not all(
            isinstance(w, int) and not isinstance(w, bool) and 1 <= w <= MAX_WIDTH for w in hidden):
        raise BasisError("hidden", f"must be a non-empty list of integer widths in [1, {MAX_WIDTH}], "
                                   f"got {cfg.hidden!r}")
    activation = "softplus" if cfg.activation is None else cfg.activation
    if not isinstance(activation, str) or activation not in ACTIVATIONS:
        extra = " (relu is not continuously differentiable)" if activation == "relu" else ""
        raise BasisError("activation", f"unknown {activation!r}{extra}; valid: {', '.join(ACTIVATIONS)}")
    seed = 0 if cfg.seed is None else cfg.seed
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise BasisError("seed", f"must be an integer in [0, 2**63), got {seed!r}")
    D = n_blocks * n_states
    return Centered(MLPBasis(D, list(hidden), activation=activation, seed=seed, dtype=dtype), D, dtype)


def user_basis(cfg, n_blocks: int, n_states: int, dtype) -> nn.Module:
    """``kind: "module:Class"`` (field: ``options``, keyword arguments): a user's ``nn.Module``.

    Built as ``Class(n_blocks, n_states, **options)`` and cast to ``dtype``; wrapped in
    :class:`Centered` unless it already vanishes with its gradient at ``E = 0``.
    """
    kind = cfg.kind
    _reject_unused(cfg, kind, ("options",))
    options = {} if cfg.options is None else cfg.options
    if isinstance(kind, PythonObject) and isinstance(kind.value, nn.Module):  # an instance, built
        if options:
            raise BasisError("options", f"{kind!r} is an instance, already built; options are the "
                                        f"keyword arguments of a class, got {options!r}")
        basis = copy.deepcopy(kind.value)
    else:
        cls = kind.value if isinstance(kind, PythonObject) else import_user_class(
            kind, error=BasisError, noun="user class", label="basis", example="mypkg.features:MyBasis")
        if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
            raise BasisError("kind", f"{kind!r} is not an nn.Module subclass or instance (got {cls!r}); a "
                                     f"basis maps (..., K_i * n) to (..., M_i) in forward()")
        if not isinstance(options, dict) or not all(isinstance(k, str) for k in options):
            raise BasisError("options", f"must be a mapping of keyword arguments for {kind}, got {options!r}")
        try:
            basis = cls(n_blocks, n_states, **options)
        except Exception as err:
            raise BasisError("options", f"{cls.__name__}({n_blocks}, {n_states}, **{options!r}) failed: "
                                        f"{type(err).__name__}: {err}") from None
    if not isinstance(basis, nn.Module):
        raise BasisError("kind", f"{kind!r} did not construct an nn.Module")
    basis = basis.to(dtype)
    D = n_blocks * n_states
    with torch.no_grad():
        try:
            value, jacobian = value_and_jacobian(basis, torch.zeros(D, dtype=dtype))
        except Exception as err:
            raise BasisError("kind", f"{kind!r} cannot be evaluated with its jacobian by forward-mode "
                                     f"autograd at E = 0 ({D} zeros): {type(err).__name__}: {err}") from None
    if bool((value == 0).all()) and bool((jacobian == 0).all()):
        return basis
    return Centered(basis, D, dtype)


BASES = {
    "quadratic": quadratic_basis,
    "polynomial": polynomial_basis,
    "mlp": mlp_basis,
    "even_powers": "aci.bases.even_powers:even_powers_basis",
}
"""Registered basis kinds: ``name -> builder(BasisConfig, n_blocks, n_states, dtype) -> nn.Module``,
or ``name -> "aci.bases.FILE:builder"``, a builder in its own file under ``aci/bases/``, imported
when a config names it (docs/architecture.md#add-a-basis).

A ``kind`` containing ``:`` is a user class instead (:func:`user_basis`)."""


def build_basis(cfg, n_blocks: int, n_states: int, dtype=torch.float64) -> nn.Module:
    """Agent basis of a :class:`~aci.config.BasisConfig` for ``n_blocks`` blocks of ``n_states``.

    Raises :class:`BasisError` (naming the field) for an invalid config.
    """
    kind = cfg.kind
    if isinstance(kind, str) and kind.startswith(NOT_RELOADABLE):
        raise BasisError("kind", not_reloadable_message(kind))
    if isinstance(kind, PythonObject) or (isinstance(kind, str) and ":" in kind):
        return user_basis(cfg, n_blocks, n_states, dtype)
    if kind not in BASES:
        raise BasisError("kind", f"unknown {kind!r}; valid: {', '.join(BASES)}, or a user class "
                                 f"'module:Class'")
    builder = BASES[kind]
    if isinstance(builder, str):  # a registered file of aci/bases/, imported on first use
        builder = import_user_class(builder, error=BasisError, noun="registered basis", label="basis",
                                    example="aci.bases.even_powers:even_powers_basis")
    return builder(cfg, n_blocks, n_states, dtype)


# ---------------------------------------------------------------------------- config checks
BASIS_SAMPLES = 64
"""At least this many random points ``E ~ N(0, I)`` for the load-time checks of a basis."""


BASIS_RANK_RTOL = 1e-12
"""A singular value of the sampled features below this fraction of the largest counts as zero:
exactly dependent features leave ~1e-16 (rounding); genuinely independent ones, far more."""


def basis_size(basis, n_blocks: int, n: int, where: str) -> int:
    """``M_i`` of an agent's basis, after checking what the theory needs of it
    (:func:`checked_basis`)."""
    return checked_basis(basis, n_blocks, n, where)[1]


def checked_basis(basis, n_blocks: int, n: int, where: str) -> tuple[nn.Module, int]:
    """An agent's basis module in float64 and its size ``M_i``, after checking what the theory
    needs of it.

    The critic ``Vhat_i = Wc_i' sigma_i(E_i)`` must vanish at the origin (``sigma(0) = 0``, so
    ``V_i(0) = 0``), its policy ``u_i = -1/2 R^-1 g' grad Vhat_i`` must vanish there too
    (``d sigma / d E (0) = 0``: the origin stays an equilibrium), ``sigma`` must be
    differentiable by forward-mode autograd (the actor and the regressor use its jacobian),
    act row by row on batches, and its features must be linearly independent (otherwise the
    least-squares critic has a direction no data can excite). The points are drawn from a fixed
    generator: the check is deterministic and leaves the global RNG alone.
    """
    try:
        module = build_basis(basis, n_blocks, n, torch.float64)
    except BasisError as err:
        raise ConfigError(f"{where}.{err.field}: {err}") from None
    kind = basis.kind
    D = n_blocks * n
    with torch.no_grad():
        try:
            at_zero, jac_zero = value_and_jacobian(module, torch.zeros(D, dtype=torch.float64))
            at_zero = module(torch.zeros(D, dtype=torch.float64))
        except Exception as err:
            raise ConfigError(f"{where}.kind: the basis {kind!r} cannot be evaluated with its jacobian "
                              f"by forward-mode autograd on E_i of size {D}: {type(err).__name__}: "
                              f"{err}") from None
    if at_zero.ndim != 1 or at_zero.shape[0] < 1:
        raise ConfigError(f"{where}.kind: {kind!r} must map E_i to a non-empty vector of "
                          f"features, got shape {tuple(at_zero.shape)}")
    M = at_zero.shape[0]
    # A feature that is not zero at e = 0 gives V_i(0) != 0 for generic weights, and Wc' omega
    # never sees a constant; 1e-12 is far above the rounding of any basis evaluated at exact zeros.
    if not bool((at_zero.abs() <= 1e-12).all()):
        raise ConfigError(
            f"{where}.kind: the basis {kind!r} is not zero at the origin: sigma(0) = "
            f"{at_zero.tolist()}; every feature must vanish at E_i = 0 so that V_i(0) = 0"
        )
    if not bool((jac_zero.abs() <= 1e-12).all()):
        raise ConfigError(
            f"{where}.kind: the basis {kind!r} has a non-zero gradient at the origin (max |d sigma / "
            f"d E (0)| = {jac_zero.abs().max().item():.3g}); then u_i(0) != 0 for generic weights and "
            f"e = 0 is not an equilibrium: remove the linear part (aci.basis.Centered)"
        )
    gen = torch.Generator().manual_seed(0)
    points = torch.randn(max(BASIS_SAMPLES, 2 * M), D, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        try:
            sampled = module(points)
            rows = torch.stack([module(p) for p in points[:3]])
            nested = module(points[:6].reshape(2, 3, D))
        except Exception as err:
            raise ConfigError(f"{where}.kind: the basis {kind!r} fails on a batch of E_i of shape "
                              f"(..., {D}): {type(err).__name__}: {err}") from None
    if sampled.shape != (points.shape[0], M) or nested.shape != (2, 3, M) or not torch.allclose(
            sampled[:3], rows, rtol=1e-10, atol=1e-12) or not torch.allclose(
            nested.reshape(6, M), sampled[:6], rtol=1e-10, atol=1e-12):
        raise ConfigError(f"{where}.kind: the basis {kind!r} must act on the last axis, row by row: "
                          f"(..., {D}) -> (..., {M}), the same for a row alone as in a batch")
    if not bool(torch.isfinite(sampled).all()):
        raise ConfigError(f"{where}.kind: the basis {kind!r} is not finite at E_i ~ N(0, I)")
    s = torch.linalg.svdvals(sampled)
    rank = int((s > BASIS_RANK_RTOL * s[0]).sum()) if s[0] > 0 else 0
    if rank < M:
        raise ConfigError(
            f"{where}.kind: the basis {kind!r} has linearly dependent features: rank {rank} of "
            f"{M} on {points.shape[0]} random points E_i ~ N(0, I) (smallest singular value "
            f"{(s[-1] / s[0]).item() if s[0] > 0 else 0.0:.2e} of the largest); the least-squares "
            f"critic cannot tell them apart: drop features or make them independent"
        )
    return module, M
