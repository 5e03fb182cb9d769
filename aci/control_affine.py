"""The base class of every agent model, :class:`ControlAffine` (``x_i' = f_i(x_i) + g_i(x_i) u_i``), and its error.

Below :mod:`aci.dynamics` (the registry and the checks), so that a model in its own file under
``aci/models/`` imports it without importing the registry that names the model.
"""

from __future__ import annotations

import torch
from torch import nn


class DynamicsError(ValueError):
    """An invalid model in a config; ``field`` names the config field (``kind``, ``options``)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


class ControlAffine(nn.Module):
    """Base class: control-affine dynamics with ``drift`` (f) and ``input_gain`` (g).

    A subclass sets ``n_states`` (n) and ``n_inputs`` (m) and implements ``drift`` and
    ``input_gain`` on the last axes, row by row, for any leading shape (..., N, n). Both must be
    differentiable by autograd (``initial_weights: lqr`` linearises them at the origin) and
    ``drift(0) = 0``: the leader sits at the origin, which must be an equilibrium.
    """

    n_states: int
    n_inputs: int

    def drift(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def input_gain(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def regressor(self, x: torch.Tensor) -> torch.Tensor:
        """``Y(x)`` (..., N, n, p) with ``f(x) = Y(x) theta*`` (docs/method.md#extrapolation): the drift, linear in
        its ``p`` unknown parameters. A model that has none raises ``NotImplementedError``."""
        raise NotImplementedError(
            f"{type(self).__name__} offers no regressor; the concurrent identifier and "
            f"extrapolation with it need one")

    def true_parameters(self) -> torch.Tensor:
        """``theta*`` (p,), or (N, p) for per-agent parameters: ``drift(x) == Y(x) @ theta*``;
        by default the model's ``theta`` attribute."""
        theta = getattr(self, "theta", None)
        if isinstance(theta, torch.Tensor):
            return theta
        raise NotImplementedError(
            f"{type(self).__name__} offers no regressor; the concurrent identifier and "
            f"extrapolation with it need one")

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f(x) + g(x) u`` with ``u`` of shape (..., N, m)."""
        return self.drift(x) + (self.input_gain(x) @ u[..., None])[..., 0]
