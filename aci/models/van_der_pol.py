"""The Van der Pol agent: an oscillator with nonlinear damping, forced on its velocity."""

from __future__ import annotations

import torch

from ..control_affine import ControlAffine


class VanDerPol(ControlAffine):
    """``x1' = x2``, ``x2' = mu (1 - x1^2) x2 - x1 + u`` (state ``[position, velocity]``, one input).

    ``f(x) = [x2, mu (1 - x1^2) x2 - x1]`` and ``g(x) = [0, 1]'``. The origin is an equilibrium,
    unstable for ``mu > 0`` (the unforced oscillator settles on its limit cycle). Regressor:
    ``f(x) = Y(x) theta`` with ``Y = [[x2, 0, 0], [0, x1, (1 - x1^2) x2]]`` and
    ``theta = [1, -1, mu]``.
    """

    n_states = 2
    n_inputs = 1

    def __init__(self, *, mu: float = 1.0):
        super().__init__()
        if isinstance(mu, bool) or not isinstance(mu, (int, float)) or not mu >= 0:
            raise ValueError(f"mu must be a number >= 0 (the damping's strength), got {mu!r}")
        self.mu = float(mu)
        self.register_buffer("theta", torch.tensor([1.0, -1.0, self.mu], dtype=torch.float64))

    def drift(self, x: torch.Tensor) -> torch.Tensor:  # (..., N, 2) -> (..., N, 2)
        position, velocity = x[..., 0], x[..., 1]
        return torch.stack([velocity, self.mu * (1 - position * position) * velocity - position], dim=-1)

    def input_gain(self, x: torch.Tensor) -> torch.Tensor:  # (..., N, 2) -> (..., N, 2, 1)
        column = torch.tensor([0.0, 1.0], dtype=x.dtype, device=x.device)
        return column.expand(*x.shape[:-1], 2)[..., None]

    def regressor(self, x: torch.Tensor) -> torch.Tensor:  # (..., N, 2) -> (..., N, 2, 3)
        position, velocity = x[..., 0], x[..., 1]
        zero = torch.zeros_like(position)
        return torch.stack([torch.stack([velocity, zero, zero], dim=-1),
                            torch.stack([zero, position, (1 - position * position) * velocity], dim=-1)], dim=-2)

    def true_parameters(self) -> torch.Tensor:
        """``theta* = [1, -1, mu]`` (3,)."""
        return self.theta
