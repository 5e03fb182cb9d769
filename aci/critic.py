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
It is a discrete event and is applied between integration chunks, never inside the right-hand
side.
"""

from __future__ import annotations

import torch
from torch import nn

from .basis import NetworkBasis
from .identifier import _per_agent
from .split import critic_flow


class Critic(nn.Module):
    """The critics of all agents.

    Parameters
    ----------
    basis : NetworkBasis
    eta_c, nu, forgetting, initial_gain, reset_floor : float or (N,)
        ``eta_c`` (the paper's ``phi_c``), ``nu``, ``lambda``, ``gamma(0) = initial_gain * I`` and
        the reset floor (0 disables the reset).
    """

    def __init__(self, basis: NetworkBasis, *, eta_c, nu, forgetting=0.0, initial_gain=5000.0,
                 reset_floor=0.0, dtype=torch.float64):
        super().__init__()
        self.basis = basis
        n = len(basis.bases)
        self.n_agents, self.n_basis = n, basis.n_basis
        for name, value in dict(eta_c=eta_c, nu=nu, forgetting=forgetting,
                                initial_gain=initial_gain, reset_floor=reset_floor).items():
            self.register_buffer(name, _per_agent(value, n, dtype))
        self.register_buffer("mask", basis.mask.to(dtype))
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
        g_omega = (gain @ omega[..., None])[..., 0]  # (B, N, M)
        normaliser = 1 + self.nu * (omega * g_omega).sum(-1)  # (B, N)
        eta = self.eta_c
        w_dot = -(eta * delta / normaliser)[..., None] * g_omega
        gain_dot = (eta * self.forgetting)[:, None, None] * gain \
            - (eta / normaliser)[..., None, None] * (g_omega[..., :, None] * g_omega[..., None, :])
        return w_dot, gain_dot

    def exact_flow(self, weights, gain, omega, r, h):
        """The flow of ``(Wc, gamma)`` over time ``h`` with ``omega`` and ``r`` held.

        With everything else frozen the critic subsystem has a closed form, derived in
        :mod:`aci.split`. Returns ``(weights, gain)`` after time ``h``.
        """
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

    def reset_gain(self, gain: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gain reset: ``gamma_i <- gamma_i(0)`` where ``lambda_min(gamma_i) < reset_floor``.

        Returns the new gain and a (B, N) bool tensor of the agents that were reset. A non-finite
        ``gamma_i`` is left alone (the divergence check reports it).
        """
        floor = self.reset_floor
        if not self.has_reset:
            return gain, torch.zeros(gain.shape[:2], dtype=torch.bool, device=gain.device)
        reset = (self.smallest_gain_eigenvalue(gain) < floor) & (floor > 0)
        fresh = self.initial_gain_matrix(gain.shape[0])
        return torch.where(reset[..., None, None], fresh, gain), reset
