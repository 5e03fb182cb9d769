"""Critic: value-function weights updated by least squares with forgetting on the Bellman error.

Paper eqs. (HiHat)-(Gammadot), docs/method.md#critic-and-actor. For agent ``i``, with the regressor
``omega_i = sum_{k in {i} | N_i} (d sigma_i / d e_k) Upsilon_k(Fhat)`` (M_i,):

- Bellman error ``delta_i = r_i + Wc_i' omega_i``;
- ``Wc_i' = -eta_c gamma_i omega_i delta_i / (1 + nu omega_i' gamma_i omega_i)``;
- ``gamma_i' = -eta_c (-lambda gamma_i + gamma_i omega_i omega_i' gamma_i / (1 + nu omega_i' gamma_i omega_i))``.

Weights are padded to ``M = max_i M_i``: ``weights`` (B, N, M), ``gain`` (B, N, M, M). Padded
features are identically zero, so padded weights never move and ``gain`` stays block-diagonal
between real and padded entries (``gain(0)`` is diagonal).

The optional gain reset (docs/method.md#critic-and-actor) puts ``gamma_i`` back to ``gamma_i(0)`` when the smallest
eigenvalue of its real block (:meth:`Critic.smallest_gain_eigenvalue`) drops below ``reset_floor``.
It is a discrete event on the integration step grid, every ``reset_every`` seconds
(:meth:`aci.closed_loop.ClosedLoop.events`), never inside the right-hand side.
"""

from __future__ import annotations

import importlib

import torch
from torch import nn

from .basis import NetworkBasis
from .identifier import _per_agent
from .linalg import spectral_norm
from .split import critic_flow
from .values import ConfigError, positive

GAIN_LAWS = {
    "seed": "aci.gain_laws.seed:Seed",
    "scaled_forgetting": "aci.gain_laws.scaled_forgetting:ScaledForgetting",
    "authors_2016": "aci.gain_laws.authors_2016:Authors2016",
    "authors_2018": "aci.gain_laws.authors_2018:Authors2018",
}
"""Registered gain laws (``critic.gain_law``, with extrapolation's ``flow`` update):
``name -> "aci.gain_laws.FILE:Class"``, an :class:`aci.gain_laws.GainLaw` in its own file,
imported when a config names it (or the class itself; docs/architecture.md#add-a-critic-update)."""


def gain_law_class(name: str):
    """The :class:`aci.gain_laws.GainLaw` subclass registered as ``name`` in :data:`GAIN_LAWS`."""
    entry = GAIN_LAWS[name]
    if not isinstance(entry, str):
        return entry
    module, _, attr = entry.partition(":")
    return getattr(importlib.import_module(module), attr)


INDEFINITE_TOLERANCE = 1e-9
"""``gamma_i``'s smallest eigenvalue may round to slightly below 0 once the least-squares flow
has collapsed a direction (seen: -9.9e-14 with gamma(0) = 5000 I); eigenvalues are accurate to
about eps * ||gamma||, so only values below ``-INDEFINITE_TOLERANCE * gamma(0)`` count as lost
definiteness."""


class Critic(nn.Module):
    """The critics of all agents.

    Parameters
    ----------
    basis : NetworkBasis
    eta_c, nu, forgetting, initial_gain, reset_floor, reset_every : float or (N,)
        ``eta_c`` (the paper's ``phi_c``), ``nu``, ``lambda``, ``gamma(0) = initial_gain * I``,
        the reset floor (0 disables the reset) and the reset's interval in seconds.
    """

    def __init__(self, basis: NetworkBasis, *, eta_c, nu, forgetting=0.0, initial_gain=5000.0,
                 reset_floor=0.0, reset_every=0.01, eta_c2=0.0, gain_law="seed", beta=0.0,
                 gamma_bar=float("inf"), flows=True, dtype=torch.float64):
        super().__init__()
        self.basis = basis
        n = len(basis.bases)
        self.n_agents, self.n_basis = n, basis.n_basis
        for name, value in dict(eta_c=eta_c, nu=nu, forgetting=forgetting,
                                initial_gain=initial_gain, reset_floor=reset_floor).items():
            self.register_buffer(name, _per_agent(value, n, dtype))
        self.register_buffer("mask", basis.mask.to(dtype))
        # seconds per agent; the integrator turns them into whole numbers of steps
        # Python floats, not ``dtype``: in float32 0.01 s would no longer be 20 steps of 5e-4
        self.reset_every = tuple(float(v) for v in _per_agent(reset_every, n, torch.float64))
        for name, value in dict(eta_c2=eta_c2, beta=beta, gamma_bar=gamma_bar).items():
            self.register_buffer(name, _per_agent(value, n, dtype))
        laws = [gain_law] * n if isinstance(gain_law, str) else list(gain_law)
        unknown = sorted(set(laws) - set(GAIN_LAWS))
        if unknown:
            raise ValueError(f"unknown gain law {unknown[0]!r}; valid: {', '.join(GAIN_LAWS)}")
        names = list(dict.fromkeys(laws))  # the laws in use, in agent order
        self.gain_laws = tuple(gain_law_class(name) for name in names)
        """The :class:`aci.gain_laws.GainLaw` classes in use; agent i follows
        ``gain_laws[gain_law_index[i]]``."""
        self.register_buffer("gain_law_index", torch.tensor([names.index(v) for v in laws]))
        self.register_buffer("squared_normaliser", torch.tensor([self.gain_laws[names.index(v)].squared
                                                                 for v in laws]))
        self.register_buffer("bounded_gain", torch.tensor([self.gain_laws[names.index(v)].bounded
                                                           for v in laws]))
        self.has_bounded_gain = bool(self.bounded_gain.any())
        """Whether some agent's gain freezes above ``gamma_bar``."""
        self.flows = bool(flows)
        """False when the critic is set by least squares at events (extrapolation's
        ``evaluation`` update): then it has no rate between them."""
        self.has_reset = bool((self.reset_floor > 0).any())
        self.has_forgetting = bool((self.forgetting > 0).any())

    def initial_gain_matrix(self, batch: int) -> torch.Tensor:
        """``gamma(0) = initial_gain * I`` on the real entries, (B, N, M, M)."""
        eye = torch.diag_embed(self.mask) * self.initial_gain[:, None, None]
        return eye.expand(batch, *eye.shape).clone()

    def regressor(self, jacobian, upsilon_fhat_hood):
        """``omega_i = sum_k (d sigma_i / d e_k) Upsilon_k(Fhat)``.

        ``jacobian`` (B, N, M, K, n); ``upsilon_fhat_hood`` (B, N, K, n) -> (B, N, M).
        """
        return torch.einsum("bnmkd,bnkd->bnm", jacobian, upsilon_fhat_hood)

    @staticmethod
    def bellman_error(r, omega, weights):
        """``delta_i = r_i + Wc_i' omega_i`` (paper eq. (delta)); (B, N)."""
        return r + (weights * omega).sum(-1)

    def derivatives(self, weights, gain, omega, delta):
        """``(Wc', gamma')`` of the least-squares update with forgetting (paper eq. (Gammadot))."""
        if not self.flows:
            return torch.zeros_like(weights), torch.zeros_like(gain)
        g_omega = (gain @ omega[..., None])[..., 0]  # (B, N, M)
        normaliser = 1 + self.nu * (omega * g_omega).sum(-1)  # (B, N)
        eta = self.eta_c
        w_dot = -(eta * delta / normaliser)[..., None] * g_omega
        gain_dot = -(eta / normaliser)[..., None, None] * (g_omega[..., :, None] * g_omega[..., None, :])
        if self.has_forgetting:
            gain_dot = gain_dot + (eta * self.forgetting)[:, None, None] * gain
        return w_dot, gain_dot

    def extrapolated_derivatives(self, weights, gain, omega, delta, point_omega, point_delta):
        """``Wc'``, ``gamma'`` with the extrapolated terms (docs/method.md#extrapolation).

        ``Wc' = -gamma [eta_c omega delta / rho + (eta_c2 / P) sum_k omega^k delta^k / rho^k]``
        for every law. The gain follows, per agent, its law (``critic.gain_law``, an
        :class:`aci.gain_laws.GainLaw` of :data:`GAIN_LAWS`):
        ``gamma' = g gamma - gamma [a omega omega' / rho^p + (b / P) sum_k omega^k omega^k' /
        (rho^k)^p] gamma`` with the law's ``a``, ``b``, ``g`` and ``p``:

        - ``seed``: section 4's law with the points' term added, ``a = eta_c``, ``b = eta_c2``,
          ``g = eta_c lambda``, ``p = 1``;
        - ``scaled_forgetting`` (the specification's first line, not the authors' code):
          ``a = eta_c``, ``b = eta_c2``, ``g = beta``, ``p = 2``;
        - ``authors_2016`` (their single-agent code): ``a = 1``, ``b = 0`` (no points' term),
          ``g = beta``, ``p = 2``;
        - ``authors_2018`` (their network code): ``a = b = 1``, ``g = beta``, ``p = 2``.

        A bounded law (every one but the seed's) freezes the gain (``gamma' = 0``) while its
        spectral norm exceeds ``gamma_bar``. ``omega`` (B, N, M), ``delta`` (B, N);
        ``point_omega`` (B, P, N, M), ``point_delta`` (B, P, N). Returns ``Wc'``, ``gamma'`` and the normalisers ``rho``
        (B, N) and ``rho^k`` (B, P, N), which the actor's law reads too.
        """
        P = point_omega.shape[1]
        g_omega = (gain @ omega[..., None])[..., 0]
        rho = 1 + self.nu * (omega * g_omega).sum(-1)  # (B, N)
        g_pts = torch.einsum("bnml,bpnl->bpnm", gain, point_omega)
        rho_pts = 1 + self.nu * (point_omega * g_pts).sum(-1)  # (B, P, N)
        c, c2 = self.eta_c, self.eta_c2
        w_dot = -(c * delta / rho)[..., None] * g_omega \
            - torch.einsum("bpn,bpnm->bnm", c2 * point_delta / rho_pts, g_pts) / P
        own_scale, pts_scale, rate = self._gain_coefficients()
        own = self._normalised(own_scale, rho)
        pts = self._normalised(pts_scale, rho_pts)
        collapse = own[..., None, None] * (g_omega[..., :, None] * g_omega[..., None, :]) \
            + torch.einsum("bpn,bpnm,bpnl->bnml", pts, g_pts, g_pts) / P
        growth = rate[:, None, None] * gain
        gain_dot = growth - collapse
        if self.has_bounded_gain:
            norm = spectral_norm(gain)  # (B, N); NaN, not an error, for a diverged gain
            frozen = self.bounded_gain & (norm > self.gamma_bar)
            gain_dot = torch.where(frozen[..., None, None], torch.zeros_like(gain_dot), gain_dot)
        return w_dot, gain_dot, rho, rho_pts

    def _gain_coefficients(self):
        """The laws' ``(a, b, g)`` per agent, (N,) each: each agent's from its own law."""
        out = None
        for j, law in enumerate(self.gain_laws):
            values = [torch.as_tensor(v, dtype=self.eta_c.dtype, device=self.eta_c.device)
                      .expand_as(self.eta_c) for v in law.coefficients(self)]
            if out is None:
                out = values
            else:
                mine = self.gain_law_index == j
                out = [torch.where(mine, new, old) for new, old in zip(values, out, strict=True)]
        return out

    def _normalised(self, scale, rho):
        """``scale / rho^p`` with each agent's ``p``; ``scale`` (N,), ``rho`` (..., N)."""
        if len(self.gain_laws) == 1:  # a Python flag: no tensor read on the host in the step
            return scale / rho**2 if self.gain_laws[0].squared else scale / rho
        return torch.where(self.squared_normaliser, scale / rho**2, scale / rho)

    def exact_flow(self, weights, gain, omega, r, h):
        """The flow of ``(Wc, gamma)`` over time ``h`` with ``omega`` and ``r`` held.

        With everything else frozen the critic subsystem has a closed form, derived in
        :mod:`aci.split`. Returns ``(weights, gain)`` after time ``h``.
        """
        if not self.flows:
            return weights, gain
        return critic_flow(weights, gain, omega, r, h, eta_c=self.eta_c, nu=self.nu,
                           forgetting=self.forgetting if self.has_forgetting else None)

    def smallest_gain_eigenvalue(self, gain: torch.Tensor) -> torch.Tensor:
        """``lambda_min`` of each agent's real ``M_i x M_i`` block of ``gamma_i``; (B, N).

        Padded rows and columns of ``gain`` are zero and never move, so they would always be the
        minimum. They are lifted above every eigenvalue of the real block (by the Gershgorin bound
        ``max_r sum_c |gamma_rc|``, of the size of the real block: no loss of precision). NaN
        where ``gamma_i`` is not finite (that is reported as non-finite, not as indefinite).
        """
        finite = torch.isfinite(gain).all(-1).all(-1)
        g = torch.where(finite[..., None, None], gain, torch.zeros_like(gain))
        lift = g.abs().sum(-1).amax(-1) + 1
        g = g + torch.diag_embed((1 - self.mask) * lift[..., None])
        smallest = torch.linalg.eigvalsh(g)[..., 0]
        return torch.where(finite, smallest, torch.full_like(smallest, float("nan")))

    def lost_definiteness(self, smallest: torch.Tensor) -> torch.Tensor:
        """(B, N) bool: gains whose smallest eigenvalue ``smallest`` (B, N) lies below
        ``-INDEFINITE_TOLERANCE * gamma(0)``: positive definiteness lost, beyond rounding."""
        return smallest < -INDEFINITE_TOLERANCE * self.initial_gain

    def reset_gain(self, gain: torch.Tensor, due: torch.Tensor | None = None):
        """Gain reset: ``gamma_i <- gamma_i(0)`` where ``lambda_min(gamma_i) < reset_floor``.

        ``due`` (N,) bool limits it to the agents whose reset interval ends now (default: all).
        Returns the new gain, a (B, N) bool tensor of the agents that were reset, and
        ``lambda_min`` of every gain after the reset (B, N). A gain that lost positive
        definiteness (below ``-INDEFINITE_TOLERANCE * gamma(0)``) or is not finite is left
        alone: it is an integration failure, for the divergence check to report, not a reset.
        """
        floor = self.reset_floor
        smallest = self.smallest_gain_eigenvalue(gain)
        lost = self.lost_definiteness(smallest)
        reset = (smallest < floor) & (floor > 0) & ~lost  # NaN compares False: left alone
        if due is not None:
            reset = reset & due
        fresh = self.initial_gain_matrix(gain.shape[0])
        # gamma(0) = c I on the real block: its smallest eigenvalue is c, exactly
        smallest = torch.where(reset, self.initial_gain.expand_as(smallest), smallest)
        return torch.where(reset[..., None, None], fresh, gain), reset, smallest


# ---------------------------------------------------------------------------- config checks
RENAMED_GAIN_LAWS = {"bounded_forgetting": "scaled_forgetting"}
"""Old ``critic.gain_law`` names and what they became: ``bounded_forgetting`` was the specification's line,
which is not the authors' code (their laws are ``authors_2016`` and ``authors_2018``)."""


def check_gain_config(cfg, c, a, where: str) -> None:
    """The critic ``c`` and actor ``a`` gains of agent ``where`` (``agents.i``) that the gain laws use."""
    positive(c.eta_c2, f"{where}.critic.eta_c2", allow_zero=True)
    positive(c.beta, f"{where}.critic.beta", allow_zero=True)
    positive(c.gamma_bar, f"{where}.critic.gamma_bar", allow_inf=True)
    positive(a.eta_a2, f"{where}.actor.eta_a2", allow_zero=True)
    if c.gain_law in RENAMED_GAIN_LAWS:
        raise ConfigError(f"{where}.critic.gain_law: {c.gain_law!r} is now called "
                          f"{RENAMED_GAIN_LAWS[c.gain_law]!r} (the same law: the specification's line with eta_c and "
                          f"eta_c2 factors, which is not the authors' code); the authors' laws are "
                          f"'authors_2016' and 'authors_2018'")
    if c.gain_law not in GAIN_LAWS:
        raise ConfigError(f"{where}.critic.gain_law: must be one of {', '.join(GAIN_LAWS)}, got "
                          f"{c.gain_law!r}")
    flow = cfg.extrapolation.enabled and cfg.extrapolation.update == "flow"
    if not flow:
        for name, value, default in (("critic.eta_c2", c.eta_c2, 0.0),
                                     ("critic.gain_law", c.gain_law, "seed"),
                                     ("actor.eta_a2", a.eta_a2, 0.0)):
            if value != default:
                raise ConfigError(f"{where}.{name}: only used by extrapolation's flow update "
                                  f"(extrapolation.enabled: true, extrapolation.update: flow); "
                                  f"got {value!r}")
    gain_law_class(c.gain_law).check(c.gain_law, c, where)
