"""Agent dynamics ``x_i' = f_i(x_i) + g_i(x_i) u_i`` (paper Sec. III).

Every model acts on all agents at once: ``x`` has shape (..., N, n), ``drift(x)`` returns
(..., N, n) and ``input_gain(x)`` returns (..., N, n, m). Per-agent parameters carry the agent axis
first, so heterogeneous networks of one model family stay vectorised.
"""

from __future__ import annotations

import torch
from torch import nn


class ControlAffine(nn.Module):
    """Base class: control-affine dynamics with ``drift`` (f) and ``input_gain`` (g)."""

    n_states: int
    n_inputs: int

    def drift(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def input_gain(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f(x) + g(x) u`` with ``u`` of shape (..., N, m)."""
        return self.drift(x) + (self.input_gain(x) @ u[..., None])[..., 0]


class PaperAgent(ControlAffine):
    """The two-state agent of the paper's example (docs/method.md#agent; Vamvoudakis and Lewis 2010).

    ``f(x) = [-x1 + x2, -0.5 x1 - 0.5 x2 (1 - (cos(2 x1) + 2)^2)]``, ``g(x) = [0, cos(2 x1) + 2]'``.
    Alone with ``Q = I, R = 1`` its optimal value is ``V* = 0.5 x1^2 + x2^2`` and
    ``u* = -(cos(2 x1) + 2) x2``.
    """

    n_states = 2
    n_inputs = 1

    def drift(self, x):
        x1, x2 = x[..., 0], x[..., 1]
        c = torch.cos(2 * x1) + 2
        return torch.stack([-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - c**2)], dim=-1)

    def input_gain(self, x):
        c = torch.cos(2 * x[..., 0]) + 2
        return torch.stack([torch.zeros_like(c), c], dim=-1)[..., None]

    @staticmethod
    def optimal_value(x):
        """``V*(x) = 0.5 x1^2 + x2^2`` of the agent alone with ``Q = I, R = 1``."""
        return 0.5 * x[..., 0] ** 2 + x[..., 1] ** 2


class LinearAgent(ControlAffine):
    """``x' = A x + B u``; ``A`` (n, n) or (N, n, n), ``B`` (n, m) or (N, n, m)."""

    def __init__(self, A, B, dtype=torch.float64):
        super().__init__()
        A = torch.as_tensor(A, dtype=dtype)
        B = torch.as_tensor(B, dtype=dtype)
        self.register_buffer("A", A)
        self.register_buffer("B", B)
        self.n_states = A.shape[-1]
        self.n_inputs = B.shape[-1]

    def drift(self, x):
        return (self.A @ x[..., None])[..., 0]

    def input_gain(self, x):
        return self.B.expand(*x.shape[:-1], self.n_states, self.n_inputs)


DYNAMICS = {"paper": PaperAgent, "linear": LinearAgent}
