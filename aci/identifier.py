"""State-derivative estimators (paper Sec. IV-A, docs/method.md#identifier).

:class:`DynamicNeuralIdentifier` is the dynamic neural network with RISE feedback of Bhasin et al.
(2013), one per agent, all agents vectorised. :class:`ExactIdentifier` returns the true closed-loop
derivative instead; it is for ablations and for tests against known answers.

Both expose ``initial_state(x0, generator)`` and ``derivatives(x, u, u_applied, state)``, which
returns ``Fhat`` (B, N, n) and the time derivative of the identifier's own state (a dict of tensors
whose keys are ODE state components; empty for the exact identifier).
"""

from __future__ import annotations

import torch
from torch import nn

from .autodiff import value_and_derivative, value_and_jacobian
from .dynamics import ControlAffine

ELEMENTWISE_ACTIVATIONS = (nn.Sigmoid, nn.Tanh, nn.ReLU, nn.LeakyReLU, nn.ELU, nn.SiLU, nn.GELU,
                           nn.Softplus, nn.Identity)
"""Activations applied entry by entry: their jacobian is diagonal (one forward-mode pass)."""


def _per_agent(value, n_agents, dtype):
    t = torch.as_tensor(value, dtype=dtype)
    return t.expand(n_agents).clone() if t.ndim == 0 else t


class ExactIdentifier(nn.Module):
    """``Fhat_i = f_i(x_i) + g_i(x_i) u_i``: the identifier replaced by the true drift."""

    state_shapes: dict = {}

    def __init__(self, dynamics: ControlAffine):
        super().__init__()
        self.dynamics = dynamics

    def initial_state(self, x0, generator=None):
        return {}

    def derivatives(self, x, u, u_applied, state, g=None):
        g = self.dynamics.input_gain(x) if g is None else g
        return self.dynamics.drift(x) + (g @ u[..., None])[..., 0], {}


class DynamicNeuralIdentifier(nn.Module):
    """DNN state-derivative estimator with RISE feedback (docs/method.md#identifier).

    ``xhat' = Wf' s(Vf' xhat) + g(x) u_applied + mu``,
    ``mu = k_f (xtilde - xtilde(0)) + v``, ``v' = (k_f alpha_f + gamma_f) xtilde + beta_1f sgn(xtilde)``,
    ``Wf' = proj(Gamma_wf s' Vf' xhat' xtilde')``, ``Vf' = proj(Gamma_vf xhat' xtilde' Wf' s')``,
    with ``xtilde = x - xhat`` and ``s(z) = [act(z); 1]``. ``s'`` is the jacobian of the activation,
    from autograd, with a zero bias row. The estimate under the policy (no probe) is
    ``Fhat = Wf' s(Vf' xhat) + g(x) u + mu``.

    State components (per scenario ``B`` and agent ``N``): ``xhat`` (B, N, n), ``identifier_W``
    (B, N, M_f + 1, n), ``identifier_V`` (B, N, n, M_f), ``rise_v`` (B, N, n) and ``xtilde0``
    (B, N, n), constant, kept in the state so that a batch of scenarios and a resumed run carry it.

    Gains are scalars or per-agent tensors (N,). ``weight_bound`` bounds the Frobenius norm of each
    weight matrix by projection (``inf``: inactive, and not evaluated). ``s'`` comes from one
    forward-mode pass when the activation is elementwise (``elementwise``; by default, when it is
    one of :data:`ELEMENTWISE_ACTIVATIONS`), else from one pass per hidden unit. An elementwise
    ``s'`` is diagonal and is kept as its diagonal: its products with vectors are entrywise.
    """

    def __init__(self, dynamics: ControlAffine, n_agents: int, *, n_hidden: int = 5,
                 k_f=600.0, alpha_f=300.0, gamma_f=5.0, beta_1f=0.2, gamma_wf=0.1,
                 gamma_vf=0.1, weight_bound=float("inf"), init_range: float = 1.0,
                 activation: nn.Module | None = None, elementwise: bool | None = None,
                 dtype=torch.float64):
        super().__init__()
        self.dynamics = dynamics
        self.n_agents, self.n_hidden = n_agents, n_hidden
        self.n_states = dynamics.n_states
        self.init_range = init_range
        self.activation = nn.Sigmoid() if activation is None else activation
        if elementwise is None:
            elementwise = isinstance(self.activation, ELEMENTWISE_ACTIVATIONS)
        self.elementwise = elementwise
        for name, value in dict(k_f=k_f, alpha_f=alpha_f, gamma_f=gamma_f, beta_1f=beta_1f,
                                gamma_wf=gamma_wf, gamma_vf=gamma_vf,
                                weight_bound=weight_bound).items():
            self.register_buffer(name, _per_agent(value, n_agents, dtype))
        self.has_bound = bool(torch.isfinite(self.weight_bound).any())
        n, m = self.n_states, n_hidden
        self.state_shapes = {"xhat": (n,), "identifier_W": (m + 1, n),
                             "identifier_V": (n, m), "rise_v": (n,), "xtilde0": (n,)}

    def initial_state(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """``xhat(0) = x(0)`` (so ``xtilde(0) = 0``), weights uniform in ``[-r, r]``, ``v(0) = 0``."""
        B, N, n = x0.shape
        m, r = self.n_hidden, self.init_range

        def uniform(*shape):
            u = torch.rand(*shape, generator=generator, dtype=x0.dtype, device="cpu")
            return ((2 * u - 1) * r).to(x0.device)

        xhat = x0.clone()
        return {"xhat": xhat, "identifier_W": uniform(B, N, m + 1, n),
                "identifier_V": uniform(B, N, n, m), "rise_v": torch.zeros_like(x0),
                "xtilde0": x0 - xhat}

    def _features(self, z):
        """``s(z)`` (..., M_f + 1) and ``s'(z)``: (..., M_f), its diagonal, for an elementwise
        activation, else (..., M_f + 1, M_f) with a zero bias row. ``s'`` from autograd."""
        if self.elementwise:
            a, slope = value_and_derivative(self.activation, z)
            return torch.cat([a, torch.ones_like(a[..., :1])], dim=-1), slope
        a, jac = value_and_jacobian(self.activation, z)
        s = torch.cat([a, torch.ones_like(a[..., :1])], dim=-1)
        ds = torch.cat([jac, torch.zeros_like(jac[..., :1, :])], dim=-2)
        return s, ds

    def _weight_rates(self, W, V, ds, xhat_dot, xtilde):
        """``Wf' = Gamma_wf s' Vf' xhat' xtilde'`` (M_f+1, n), ``Vf' = Gamma_vf xhat' xtilde' Wf' s'``
        (n, M_f), per scenario and agent, before projection."""
        V_xhat_dot = (V.transpose(-1, -2) @ xhat_dot[..., None])[..., 0]  # (B, N, M_f)
        W_xtilde = (W @ xtilde[..., None])[..., 0]  # (B, N, M_f + 1)
        if self.elementwise:  # s' = [diag(slope); 0]
            a = torch.cat([ds * V_xhat_dot, torch.zeros_like(V_xhat_dot[..., :1])], dim=-1)
            b = W_xtilde[..., :-1] * ds
        else:
            a = (ds @ V_xhat_dot[..., None])[..., 0]
            b = (W_xtilde[..., None, :] @ ds)[..., 0, :]
        W_dot = self.gamma_wf[:, None, None] * (a[..., :, None] * xtilde[..., None, :])
        V_dot = self.gamma_vf[:, None, None] * (xhat_dot[..., :, None] * b[..., None, :])
        return W_dot, V_dot

    @staticmethod
    def _project(weights, rate, bound):
        """Keep ``||weights||_F <= bound``: drop the outward radial part of ``rate`` on the boundary."""
        flat_w = weights.flatten(-2)
        flat_r = rate.flatten(-2)
        norm2 = (flat_w * flat_w).sum(-1)
        outward = (flat_w * flat_r).sum(-1)
        active = (norm2 >= bound**2) & (outward > 0)
        radial = torch.where(active, outward / norm2.clamp_min(1e-300), torch.zeros_like(norm2))
        return rate - radial[..., None, None] * weights

    def derivatives(self, x, u, u_applied, state, g=None):
        """``Fhat`` (B, N, n) and the identifier's state derivatives (docs/method.md#identifier)."""
        g = self.dynamics.input_gain(x) if g is None else g
        xhat, W, V, v = state["xhat"], state["identifier_W"], state["identifier_V"], state["rise_v"]
        xtilde = x - xhat
        z = (V.transpose(-1, -2) @ xhat[..., None])[..., 0]  # Vf' xhat, (B, N, M_f)
        s, ds = self._features(z)
        fhat = (W.transpose(-1, -2) @ s[..., None])[..., 0]
        k = self.k_f[:, None]
        mu = k * (xtilde - state["xtilde0"]) + v
        g_u = (g @ u[..., None])[..., 0]
        g_u_applied = (g @ u_applied[..., None])[..., 0]
        xhat_dot = fhat + g_u_applied + mu
        F_hat = fhat + g_u + mu
        v_dot = (k * self.alpha_f[:, None] + self.gamma_f[:, None]) * xtilde \
            + self.beta_1f[:, None] * torch.sign(xtilde)
        W_dot, V_dot = self._weight_rates(W, V, ds, xhat_dot, xtilde)
        if self.has_bound:
            W_dot = self._project(W, W_dot, self.weight_bound)
            V_dot = self._project(V, V_dot, self.weight_bound)
        return F_hat, {"xhat": xhat_dot, "identifier_W": W_dot, "identifier_V": V_dot,
                       "rise_v": v_dot, "xtilde0": torch.zeros_like(xtilde)}
