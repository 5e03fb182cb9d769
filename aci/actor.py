"""Actor: the policy that follows the critic (paper eqs. (muhat), (WaHatdot); docs/method.md#critic-and-actor).

``u_i = -1/2 R_i^{-1} g_i(x_i)' L_sigma_i Wa_i`` with
``L_sigma_i = (a_i0 + d_i) (d sigma_i / d e_i)' - sum_{j in N_i} a_ji (d sigma_i / d e_j)'`` (n, M_i),
and ``Wa_i' = proj(-eta_a (Wa_i - Wc_i))``, the projection keeping ``||Wa_i|| <= bound``.

Optional (``eta_a1 > 0``; off by default): Bhasin et al.'s extra term
``-eta_a1 / sqrt(1 + omega' omega) * G_sigma (Wa - Wc) delta`` with
``G_sigma = L_sigma' g R^{-1} g' L_sigma``.
"""

from __future__ import annotations

import torch
from torch import nn

from .identifier import _per_agent


class Actor(nn.Module):
    """The actors of all agents; weights (B, N, M) padded like the critic's."""

    def __init__(self, n_agents: int, *, eta_a, bound=float("inf"), eta_a1=0.0, eta_a2=0.0,
                 dtype=torch.float64):
        super().__init__()
        for name, value in dict(eta_a=eta_a, bound=bound, eta_a1=eta_a1, eta_a2=eta_a2).items():
            self.register_buffer(name, _per_agent(value, n_agents, dtype))
        self.has_extra_term = bool((self.eta_a1 > 0).any())
        self.has_bound = bool(torch.isfinite(self.bound).any())

    @staticmethod
    def policy_jacobian(jacobian, policy_coefficients):
        """``L_sigma_i`` (B, N, n, M) from ``d sigma_i / d e_k`` (B, N, M, K, n).

        ``policy_coefficients`` (N, K) holds ``a_i0 + d_i`` at the slot of ``i`` and ``-a_ji`` at
        the slot of ``j`` (``GraphOperators.policy_coefficients``).
        """
        return torch.einsum("nk,bnmkd->bndm", policy_coefficients, jacobian)

    @staticmethod
    def policy(L_sigma, g, R_inv, weights):
        """``u_i = -1/2 R_i^{-1} g_i' L_sigma_i Wa_i``; (B, N, m)."""
        grad = (L_sigma @ weights[..., None])  # (B, N, n, 1)
        return -0.5 * (R_inv @ (g.transpose(-1, -2) @ grad))[..., 0]

    @staticmethod
    def input_metric(L_sigma, g, R_inv):
        """``G_i = L_sigma_i' g_i R_i^-1 g_i' L_sigma_i`` (..., M, M); ``u' R u = Wa' G Wa / 4``."""
        gl = g.transpose(-1, -2) @ L_sigma  # (..., m, M)
        return gl.transpose(-1, -2) @ (R_inv @ gl)

    def extrapolated_derivative(self, weights, critic_weights, *, L_sigma, g, R_inv, omega,
                                rho, point_L_sigma, point_g, point_omega, point_rho, eta_c,
                                eta_c2):
        """``Wa'`` of the authors' law with extrapolation (docs/method.md#extrapolation), projected like
        :meth:`derivative`:

        ``Wa' = -eta_a (Wa - Wc) - eta_a2 Wa + eta_c G Wa omega' Wc / (4 rho)
        + (eta_c2 / (4P)) sum_k G^k Wa omega^k' Wc / rho^k`` (aci's ``eta_a`` is the authors'
        ``eta_a1``). Trajectory terms (B, N, ...), the points' (B, P, N, ...).
        """
        P = point_omega.shape[1]
        G = self.input_metric(L_sigma, g, R_inv)
        G_pts = self.input_metric(point_L_sigma, point_g, R_inv)  # (B, P, N, M, M)
        rate = -self.eta_a[:, None] * (weights - critic_weights) - self.eta_a2[:, None] * weights
        G_wa = (G @ weights[..., None])[..., 0]
        rate = rate + (eta_c * (omega * critic_weights).sum(-1) / (4 * rho))[..., None] * G_wa
        Gp_wa = torch.einsum("bpnml,bnl->bpnm", G_pts, weights)
        scale = eta_c2 * (point_omega * critic_weights[:, None]).sum(-1) / (4 * P * point_rho)
        rate = rate + torch.einsum("bpn,bpnm->bnm", scale, Gp_wa)
        return self._project(weights, rate)

    def derivative(self, weights, critic_weights, *, L_sigma=None, g=None, R_inv=None,
                   omega=None, delta=None):
        """``Wa' = proj(-eta_a (Wa - Wc) [- eta_a1 ...])``; (B, N, M)."""
        diff = weights - critic_weights
        rate = -self.eta_a[:, None] * diff
        if self.has_extra_term:
            gl = g.transpose(-1, -2) @ L_sigma  # (B, N, m, M)
            G_sigma = gl.transpose(-1, -2) @ (R_inv @ gl)
            scale = self.eta_a1 / torch.sqrt(1 + (omega * omega).sum(-1))
            rate = rate - (scale * delta)[..., None] * (G_sigma @ diff[..., None])[..., 0]
        return self._project(weights, rate)

    def _project(self, weights, rate):
        """``proj``: the outward radial part of ``rate`` removed where ``||Wa|| >= bound``."""
        if not self.has_bound:
            return rate
        norm2 = (weights * weights).sum(-1)
        outward = (weights * rate).sum(-1)
        active = (norm2 >= self.bound**2) & (outward > 0)
        radial = torch.where(active, outward / norm2.clamp_min(1e-300), torch.zeros_like(norm2))
        return rate - radial[..., None] * weights
