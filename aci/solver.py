"""Time integration of the closed loop: torchdiffeq's fixed-grid methods or the split scheme.

:func:`integrate_interval` advances the state over one recording interval; :func:`simulate` runs
a whole experiment interval by interval, applying the critic's gain reset between intervals (a
discrete event that must not happen at Runge-Kutta stage times) and calling ``on_chunk`` every
``chunk`` seconds, where the caller logs, shows progress and checkpoints.

Fixed steps are the honest default: the identifier's ``sgn`` makes the right-hand side
discontinuous (SPEC section 8), and adaptive step control chatters on it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torchdiffeq import odeint

from .compiling import compiled, steady_state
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
        self.compile = compile
        self._warm: set = set()  # (shape, dtype, device) already integrated once
        if method == "split_rk4":
            self._split = SplitRK4(loop, compile=compile)
        else:
            self._rhs = compiled(loop) if compile else loop

    def steps_between(self, t0: float, t1: float) -> int:
        return max(1, round((t1 - t0) / self.step_size))

    def __call__(self, y, t0: float, t1: float):
        """Advance ``y`` (B, D) from ``t0`` to ``t1`` in ``round((t1 - t0) / step_size)`` steps."""
        n_steps = self.steps_between(t0, t1)
        key = (tuple(y.shape), y.dtype, y.device)
        fast = self.compile and key in self._warm
        with steady_state() if fast else contextlib.nullcontext():
            if self.method == "split_rk4":
                # The configured step itself, not (t1 - t0) / n_steps: that float differs in its
                # last bits from interval to interval, and torch.compile would recompile for each.
                out = self._split.integrate(t0, y, self.step_size, n_steps)
            else:
                t = torch.tensor([t0, t1], dtype=y.dtype, device=y.device)
                out = odeint(self._rhs, y, t, method=self.method,
                             options={"grid_constructor": _uniform_grid(n_steps)})[-1]
        self._warm.add(key)
        return out


def integrate_interval(loop, y, t0: float, t1: float, *, method: str, step_size: float):
    """Advance ``y`` (B, D) from ``t0`` to ``t1`` with ``round((t1 - t0) / step_size)`` steps."""
    return Integrator(loop, method=method, step_size=step_size)(y, t0, t1)


@dataclass
class SimulationResult:
    """What :func:`run_simulation` returns.

    ``times`` (T,), ``states`` (T, B, D); ``diverged_at`` (B,) holds the first recorded time at
    which a scenario's state was non-finite or beyond the bound (NaN where it never was), and
    ``divergence`` one message per diverged scenario. A diverged scenario's later records repeat
    its last finite state, so that it can neither poison the batch nor look converged.
    """

    times: torch.Tensor
    states: torch.Tensor
    diverged_at: torch.Tensor
    divergence: dict

    @property
    def any_diverged(self) -> bool:
        return bool(torch.isfinite(self.diverged_at).any())


def _diverged_rows(loop, y, bound):
    x = loop.layout.unpack(y)["x"]
    finite = torch.isfinite(y).all(dim=1)
    big = x.abs().amax(dim=(1, 2)) > bound
    return ~finite | big


def _divergence_message(loop, y_bad, t, bound):
    parts = loop.layout.unpack(y_bad[None])
    for name, value in parts.items():
        bad = ~torch.isfinite(value[0])
        if bad.any():
            agent = int(bad.reshape(value.shape[1], -1).any(dim=1).nonzero()[0, 0]) + 1
            return f"agent {agent}: {name} became non-finite at t = {t:.3f} s"
    x = parts["x"][0]
    agent = int(x.abs().amax(dim=1).argmax()) + 1
    return (f"agent {agent}: |x| = {float(x.abs().max()):.3g} exceeded the divergence bound "
            f"{bound:g} at t = {t:.3f} s")


def run_simulation(loop, y0: torch.Tensor, *, duration: float, method: str = "rk4",
                   step_size: float = 1e-3, record_every: float = 0.01, chunk: float = 1.0,
                   t0: float = 0.0, on_chunk: Callable | None = None, start_index: int = 0,
                   times=None, states=None, compile: bool = False,
                   divergence_bound: float = math.inf, stop_when_all_diverged: bool = True,
                   integrator: Integrator | None = None) -> SimulationResult:
    """Integrate from ``t0`` to ``duration`` in intervals of ``record_every``.

    Between intervals: the critic's gain reset, the divergence check, and, every ``chunk``
    seconds, ``on_chunk(k, t, y, times, states)`` (logging, progress, checkpoints; it may raise
    to stop the run). ``times``/``states`` (lists) and ``start_index`` continue an interrupted
    run. The run stops early once every scenario has diverged. ``integrator`` reuses an
    :class:`Integrator` of ``loop`` (and what it has compiled); ``method``, ``step_size`` and
    ``compile`` are then its own.
    """
    n_records = round(duration / record_every)
    per_chunk = max(1, round(chunk / record_every))
    times = [t0] if times is None else times
    states = [y0.detach().clone()] if states is None else states
    if integrator is None:
        integrator = Integrator(loop, method=method, step_size=step_size, compile=compile)
    B = y0.shape[0]
    diverged_at = torch.full((B,), math.nan, dtype=torch.float64)
    messages: dict = {}
    last_good = y0.detach().clone()
    y = y0
    with torch.no_grad():
        for k in range(start_index, n_records):
            ta, tb = t0 + k * record_every, t0 + (k + 1) * record_every
            y = integrator(y, ta, tb)
            y, _ = loop.reset_gains(y)
            bad = _diverged_rows(loop, y, divergence_bound)
            if bool(bad.any()):
                for b in bad.nonzero()[:, 0].tolist():
                    if b not in messages:
                        messages[b] = _divergence_message(loop, y[b], tb, divergence_bound)
                        diverged_at[b] = tb
                frozen = torch.isfinite(diverged_at).to(y.device)[:, None]
                y = torch.where(frozen, last_good, y)
            last_good = y.detach().clone()
            times.append(tb)
            states.append(last_good)
            done = k + 1 == n_records or (stop_when_all_diverged and len(messages) == B)
            if on_chunk is not None and ((k + 1) % per_chunk == 0 or done):
                on_chunk(k + 1, tb, y, times, states)
            if done:
                break
    return SimulationResult(torch.tensor(times, dtype=y0.dtype), torch.stack(states),
                            diverged_at, messages)


def simulate(loop, y0: torch.Tensor, **kwargs):
    """:func:`run_simulation`, returning only ``(times (T,), states (T, B, D))``."""
    result = run_simulation(loop, y0, **kwargs)
    return result.times, result.states
