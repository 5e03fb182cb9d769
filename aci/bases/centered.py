"""Any smooth function as a critic basis: :class:`Centered` removes its first-order Taylor part at
0; :func:`weighted_gradient`, ``d (w' sigma) / d E`` of any basis, in closed form where it has one."""

from __future__ import annotations

import torch
from torch import nn

from ..autodiff import value_and_jacobian


class Centered(nn.Module):
    """``sigma(E) = f(E) - f(0) - f'(0) E``: ``f`` without its first-order Taylor part at 0.

    This makes any smooth ``f`` a valid critic basis by construction: ``sigma(0) = 0`` (so
    ``Vhat(0) = 0``) and ``d sigma / d E (0) = 0`` (so the policy ``u = -1/2 R^-1 g' grad Vhat``
    vanishes at ``e = 0`` and the origin stays an equilibrium). Only the affine part is removed:
    the curvature of ``f`` at 0, which sets the local (LQR-like) value, is kept, and ``sigma``
    need not be even. (The alternative ``f(E) + f(-E) - 2 f(0)`` also has a zero gradient, but
    costs two evaluations and can only represent even value functions.) For a convex ``f``, e.g.
    softplus units, each ``sigma_m`` is convex and non-negative.

    Buffers ``value_at_zero`` (M,) and ``jacobian_at_zero`` (M, D), computed once.
    """

    def __init__(self, inner: nn.Module, n_inputs: int, dtype=torch.float64):
        super().__init__()
        self.inner = inner
        with torch.no_grad():
            value, jacobian = value_and_jacobian(inner, torch.zeros(n_inputs, dtype=dtype))
        self.register_buffer("value_at_zero", value.clone())
        self.register_buffer("jacobian_at_zero", jacobian.clone())

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        return self.inner(E) - self.value_at_zero - E @ self.jacobian_at_zero.T

    def weighted_gradient(self, E: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``d (w' sigma(E)) / d E = d (w' f(E)) / d E - f'(0)' w`` (:func:`weighted_gradient` of ``f``)."""
        return weighted_gradient(self.inner, E, weights) - weights @ self.jacobian_at_zero


def weighted_gradient(basis: nn.Module, E: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``d (w' sigma(E)) / d E`` (..., D) of a row-wise basis at ``E`` (..., D), weights (..., M).

    The basis's own closed form where it has one (``weighted_gradient``: polynomial, MLP,
    :class:`Centered`), else its forward-mode jacobian contracted with ``w``. The frozen gauge
    calls it at every RK4 stage for each agent whose policy is not linear in ``x``.
    """
    if hasattr(basis, "weighted_gradient"):
        return basis.weighted_gradient(E, weights)
    _, jac = value_and_jacobian(basis, E)  # (..., M, D)
    return (weights[..., None] * jac).sum(-2)
