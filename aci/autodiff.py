"""Jacobians of row-wise functions by forward-mode automatic differentiation.

The bases and activations of ACI act on the last axis and are applied independently to every row
(scenario, agent). Their jacobians d f / d x, the paper's ``sigma'`` terms, are computed here by
forward-mode AD (``torch.autograd.forward_ad``): the input is repeated once per input coordinate,
each copy carrying one unit tangent, and one batched forward pass yields every column. This is
the same computation as ``torch.func.jacfwd`` without nested ``vmap`` levels, which cost
milliseconds of Python per call on small tensors.

The unit tangents depend only on the input's shape, dtype and device; in eager mode they are
built once per shape and cached (a right-hand-side evaluation would otherwise allocate and fill
them at every call). Under ``torch.compile`` they are built in the graph, where they cost nothing.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.autograd.forward_ad as fwAD

_TANGENT_CACHE: OrderedDict = OrderedDict()
_TANGENT_CACHE_SIZE = 64


def _build_tangents(shape, dtype, device) -> torch.Tensor:
    D = shape[-1]
    eye = torch.eye(D, dtype=dtype, device=device)
    # tangents[d] is e_d in every row: shape (D, ..., D)
    return eye.reshape(D, *([1] * (len(shape) - 1)), D).expand(D, *shape).contiguous()


def unit_tangents(x: torch.Tensor) -> torch.Tensor:
    """``(D, *x.shape)`` with ``out[d, ..., :] = e_d``; cached per shape, dtype and device.

    The cached tensor is shared: callers must not modify it (``make_dual`` does not).
    """
    if torch.compiler.is_compiling():
        return _build_tangents(tuple(x.shape), x.dtype, x.device)
    key = (tuple(x.shape), x.dtype, x.device)
    tangents = _TANGENT_CACHE.get(key)
    if tangents is None:
        tangents = _build_tangents(*key)
        _TANGENT_CACHE[key] = tangents
        if len(_TANGENT_CACHE) > _TANGENT_CACHE_SIZE:
            _TANGENT_CACHE.popitem(last=False)
    else:
        _TANGENT_CACHE.move_to_end(key)
    return tangents


def value_and_jacobian(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``fn(x)`` (..., M) and ``d fn / d x`` (..., M, D) for a row-wise ``fn`` and ``x`` (..., D)."""
    D = x.shape[-1]
    tangents = unit_tangents(x)
    primal = x.expand(D, *x.shape).contiguous()
    with fwAD.dual_level():
        out = fn(fwAD.make_dual(primal, tangents))
        value, jac = fwAD.unpack_dual(out)
    # value is the same for every tangent copy; jac[d] = d fn / d x_d
    return value[0], torch.movedim(jac, 0, -1)


def value_and_derivative(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``fn(x)`` and ``f'(x)`` (both shaped like ``x``) for an elementwise ``fn`` (``fn(x)_d = f(x_d)``).

    An elementwise function has a diagonal jacobian, so one forward-mode pass with the tangent
    of all ones gives every entry of its diagonal: ``D`` times less work than
    :func:`value_and_jacobian`, and the same numbers.
    """
    with fwAD.dual_level():
        out = fn(fwAD.make_dual(x, torch.ones_like(x)))
        value, derivative = fwAD.unpack_dual(out)
    return value, derivative



def value_and_directional_derivatives(fn, x: torch.Tensor, tangents: torch.Tensor):
    """``fn(x)`` (..., M) and the directional derivatives ``(d fn / d x) v_t`` (T, ..., M) for a
    row-wise ``fn``, ``x`` (..., D) and ``T`` tangents ``v_t`` (T, ..., D), one per copy of ``x``.

    The same forward-mode pass as :func:`value_and_jacobian`, with the given tangents in place
    of the ``D`` unit ones: where only ``T << D`` directions are needed (the regressor
    ``omega = sum_k (d sigma / d e_k) Upsilon_k``, one direction; ``L_sigma``, ``n``), it costs
    ``T / D`` of the full jacobian.
    """
    T = tangents.shape[0]
    primal = x.expand(T, *x.shape).contiguous()
    with fwAD.dual_level():
        out = fn(fwAD.make_dual(primal, tangents.contiguous()))
        value, derivative = fwAD.unpack_dual(out)
    return value[0], derivative
