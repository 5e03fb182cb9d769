"""torchdiffeq's fixed-grid methods (``rk4``, ``euler``, ``midpoint``, ``heun2``, ``heun3``) on the step grid."""

from __future__ import annotations

import torch

from ..compiling import compiled
from . import Method


def _grid(k0: int, n_steps: int, h: float):
    """A torchdiffeq grid constructor: the step grid ``(k0 + j) h``, ``j = 0..n_steps``.

    Each time is a function of its global step index alone, so the grid (and the result) does
    not depend on how the run is cut into intervals.
    """

    def construct(func, y0, t):
        return torch.tensor([(k0 + j) * h for j in range(n_steps + 1)], dtype=t.dtype,
                            device=t.device)

    return construct


class TorchdiffeqMethod(Method):
    """``torchdiffeq.odeint`` with the fixed-grid method ``name``, one call per interval between
    events; with ``compile`` the right-hand side goes through ``torch.compile``. A subclass per
    method sets ``name``, ``order`` and ``stability_interval`` (for these s-stage methods of
    order s, where ``|1 + z + ... + z^s / s!| <= 1``)."""

    name: str = ""
    """torchdiffeq's name of the method."""

    def __init__(self, loop, *, compile: bool = False):
        self._rhs = compiled(loop) if compile else loop

    def march(self, state, k0: int, n_steps: int, h: float, cache, multistep):
        # imported here: torchdiffeq imports scipy.integrate (~0.4 s), which the split and fused
        # methods, the main job's included, never use
        from torchdiffeq import odeint

        t = torch.tensor([k0 * h, (k0 + n_steps) * h], dtype=state.dtype, device=state.device)
        out = odeint(self._rhs, state, t, method=self.name,
                     options={"grid_constructor": _grid(k0, n_steps, h)})[-1]
        return out, None


class RK4(TorchdiffeqMethod):
    name, order, stability_interval, state_stages = "rk4", 4, 2.7853, 4


class Euler(TorchdiffeqMethod):
    name, order, stability_interval, state_stages = "euler", 1, 2.0, 1


class Midpoint(TorchdiffeqMethod):
    name, order, stability_interval, state_stages = "midpoint", 2, 2.0, 2


class Heun2(TorchdiffeqMethod):
    name, order, stability_interval, state_stages = "heun2", 2, 2.0, 2


class Heun3(TorchdiffeqMethod):
    name, order, stability_interval, state_stages = "heun3", 3, 2.5127, 3
