"""Time integration of the closed loop: torchdiffeq's fixed-grid methods or the split scheme.

:func:`integrate_interval` advances the state over one recording interval; :func:`simulate` runs
a whole experiment interval by interval, applying the critic's gain reset between intervals (a
discrete event that must not happen at Runge-Kutta stage times) and calling ``on_chunk`` every
``chunk`` seconds, where the caller logs, shows progress and checkpoints.

Fixed steps are the honest default: the identifier's ``sgn`` makes the right-hand side
discontinuous (SPEC section 8), and adaptive step control chatters on it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torchdiffeq import odeint

from .split import SplitRK4

TORCHDIFFEQ_METHODS = ("rk4", "euler", "midpoint", "heun2", "heun3")
METHODS = ("split_rk4", *TORCHDIFFEQ_METHODS)


def _uniform_grid(n_steps: int):
    """A torchdiffeq grid constructor: exactly ``n_steps`` equal steps between the end points."""

    def construct(func, y0, t):
        return torch.linspace(float(t[0]), float(t[-1]), n_steps + 1, dtype=t.dtype,
                              device=t.device)

    return construct


class Integrator:
    """Advances the closed loop over intervals with a fixed step.

    ``method`` is ``split_rk4`` (:class:`~aci.split.SplitRK4`) or a fixed-grid torchdiffeq method.
    With ``compile`` the right-hand side (or the split step) goes through ``torch.compile``.
    """

    def __init__(self, loop, *, method: str = "rk4", step_size: float = 1e-3,
                 compile: bool = False):
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
        self.loop, self.method, self.step_size = loop, method, step_size
        if method == "split_rk4":
            self._split = SplitRK4(loop, compile=compile)
        else:
            self._rhs = torch.compile(loop, dynamic=False) if compile else loop

    def steps_between(self, t0: float, t1: float) -> int:
        return max(1, round((t1 - t0) / self.step_size))

    def __call__(self, y, t0: float, t1: float):
        """Advance ``y`` (B, D) from ``t0`` to ``t1`` in ``round((t1 - t0) / step_size)`` steps."""
        n_steps = self.steps_between(t0, t1)
        h = (t1 - t0) / n_steps
        if self.method == "split_rk4":
            return self._split.integrate(t0, y, h, n_steps)
        t = torch.tensor([t0, t1], dtype=y.dtype, device=y.device)
        out = odeint(self._rhs, y, t, method=self.method,
                     options={"grid_constructor": _uniform_grid(n_steps)})
        return out[-1]


def integrate_interval(loop, y, t0: float, t1: float, *, method: str, step_size: float):
    """Advance ``y`` (B, D) from ``t0`` to ``t1`` with ``round((t1 - t0) / step_size)`` steps."""
    return Integrator(loop, method=method, step_size=step_size)(y, t0, t1)


def simulate(loop, y0: torch.Tensor, *, duration: float, method: str = "rk4",
             step_size: float = 1e-3, record_every: float = 0.01, chunk: float = 1.0,
             t0: float = 0.0, on_chunk: Callable | None = None, start_index: int = 0,
             times=None, states=None, compile: bool = False):
    """Integrate from ``t0`` to ``duration`` and return ``(times (T,), states (T, B, D))``.

    ``on_chunk(k, t, y, times, states)`` is called after every ``chunk`` seconds of simulated time
    with the recording so far; it may raise to stop the run. ``times``/``states`` (lists) and
    ``start_index`` continue an interrupted run.
    """
    n_records = round(duration / record_every)
    per_chunk = max(1, round(chunk / record_every))
    times = [t0] if times is None else times
    states = [y0.detach().clone()] if states is None else states
    integrator = Integrator(loop, method=method, step_size=step_size, compile=compile)
    y = y0
    with torch.no_grad():
        for k in range(start_index, n_records):
            ta, tb = t0 + k * record_every, t0 + (k + 1) * record_every
            y = integrator(y, ta, tb)
            y, _ = loop.reset_gains(y)
            times.append(tb)
            states.append(y.detach().clone())
            if on_chunk is not None and ((k + 1) % per_chunk == 0 or k + 1 == n_records):
                on_chunk(k + 1, tb, y, times, states)
    return torch.tensor(times, dtype=y0.dtype), torch.stack(states)

