"""Jacobians of row-wise functions by forward-mode automatic differentiation.

The bases and activations of ACI act on the last axis and are applied independently to every row
(scenario, agent). Their jacobians d f / d x, the paper's ``sigma'`` terms, are computed here by
forward-mode AD (``torch.autograd.forward_ad``): the input is repeated once per input coordinate,
each copy carrying one unit tangent, and one batched forward pass yields every column. This is
the same computation as ``torch.func.jacfwd`` without nested ``vmap`` levels, which cost
milliseconds of Python per call on small tensors.
"""

from __future__ import annotations

import torch
import torch.autograd.forward_ad as fwAD


def value_and_jacobian(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``fn(x)`` (..., M) and ``d fn / d x`` (..., M, D) for a row-wise ``fn`` and ``x`` (..., D)."""
    D = x.shape[-1]
    eye = torch.eye(D, dtype=x.dtype, device=x.device)
    # tangents[d] is e_d in every row: shape (D, ..., D)
    tangents = eye.reshape(D, *([1] * (x.ndim - 1)), D).expand(D, *x.shape).contiguous()
    primal = x.expand(D, *x.shape).contiguous()
    with fwAD.dual_level():
        out = fn(fwAD.make_dual(primal, tangents))
        value, jac = fwAD.unpack_dual(out)
    # value is the same for every tangent copy; jac[d] = d fn / d x_d
    return value[0], torch.movedim(jac, 0, -1)
