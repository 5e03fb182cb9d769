"""Time integration of the closed loop: torchdiffeq's fixed-grid methods or the split scheme.

:class:`Integrator` advances the state over one recording interval; :func:`run_simulation` runs
a whole experiment interval by interval, checking for divergence and applying the critic's gain
reset between intervals (discrete events that must not happen at Runge-Kutta stage times) and
calling ``on_chunk`` every ``chunk`` seconds, where the caller logs, shows progress and
checkpoints. Nothing is logged from inside the right-hand side.

Fixed steps are the honest default: the identifier's ``sgn`` makes the right-hand side
discontinuous (docs/method.md#numerics), and adaptive step control chatters on it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torchdiffeq import odeint

from .compiling import compiled, steady_state
from .split import SplitRK4, march

TORCHDIFFEQ_METHODS = ("rk4", "euler", "midpoint", "heun2", "heun3")
METHODS = ("split_rk4", "rk4_fused", *TORCHDIFFEQ_METHODS)

def _uniform_grid(n_steps: int):
    """A torchdiffeq grid constructor: exactly ``n_steps`` equal steps between the end points."""

    def construct(func, y0, t):
        return torch.linspace(float(t[0]), float(t[-1]), n_steps + 1, dtype=t.dtype,
                              device=t.device)

    return construct


_ONE_THIRD, _TWO_THIRDS = 1 / 3, 2 / 3  # torchdiffeq's constants, for the same rounding


class FusedRK4:
    """torchdiffeq's ``rk4`` (the 3/8 rule, fourth order) as one step function.

    The same arithmetic as ``torchdiffeq._impl.rk_common.rk4_alt_step_func``, stage for stage, so
    the two agree to rounding (tests/test_solver.py). What differs is the cost: torchdiffeq runs
    each step's bookkeeping in Python and compiles only the right-hand side, four calls a step;
    here the whole step is one function, so ``torch.compile`` fuses the four stages into one call.
    At RK4's accurate step for the paper's gains (2.5e-5, 1.2 M steps for 30 s) that overhead is
    most of the cost.
    """

    order = 4

    def __init__(self, rhs, *, compile: bool = False):
        self.rhs = rhs
        self._step = compiled(self.step) if compile else self.step

    def step(self, t, y, h: float):
        """One step of size ``h`` from ``y`` at time ``t`` (a 0-d tensor)."""
        f = self.rhs
        k1 = f(t, y)
        k2 = f(t + h * _ONE_THIRD, y + h * k1 * _ONE_THIRD)
        k3 = f(t + h * _TWO_THIRDS, y + h * (k2 - k1 * _ONE_THIRD))
        k4 = f(t + h, y + h * (k1 - k2 + k3))
        return y + (k1 + 3 * (k2 + k3) + k4) * h * 0.125

    def integrate(self, t0, y, h, n_steps):
        """Advance ``y`` from ``t0`` by ``n_steps`` steps of size ``h``."""
        return march(self._step, t0, y, h, n_steps, like=y)


class Integrator:
    """Advances the closed loop over intervals with a fixed step.

    ``method`` is ``split_rk4`` (:class:`~aci.split.SplitRK4`), ``rk4_fused``
    (:class:`FusedRK4`, torchdiffeq's ``rk4`` in one step function) or a fixed-grid torchdiffeq
    method.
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
            self._stepper = SplitRK4(loop, compile=compile)
        elif method == "rk4_fused":
            self._stepper = FusedRK4(loop, compile=compile)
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
            if self.method in ("split_rk4", "rk4_fused"):
                # The configured step itself, not (t1 - t0) / n_steps: that float differs in its
                # last bits from interval to interval, and torch.compile would recompile for each.
                out = self._stepper.integrate(t0, y, self.step_size, n_steps)
            else:
                t = torch.tensor([t0, t1], dtype=y.dtype, device=y.device)
                out = odeint(self._rhs, y, t, method=self.method,
                             options={"grid_constructor": _uniform_grid(n_steps)})[-1]
        self._warm.add(key)
        return out




@dataclass
class SimulationResult:
    """What :func:`run_simulation` returns.

    ``times`` (T,), ``states`` (T, B, D); ``diverged_at`` (B,) holds the first recorded time at
    which a scenario diverged (NaN where it never did; see :func:`diverged_rows`), and
    ``divergence`` one message per diverged scenario. A diverged scenario's later records repeat
    its last good state, so that it can neither poison the batch nor look converged.
    ``interrupted``: ``stop()`` ended the run before ``duration``.
    """

    times: torch.Tensor
    states: torch.Tensor
    diverged_at: torch.Tensor
    divergence: dict
    interrupted: bool = False

    @property
    def any_diverged(self) -> bool:
        return bool(torch.isfinite(self.diverged_at).any())


# gamma_i's smallest eigenvalue may round to slightly below 0 once the least-squares flow has
# collapsed a direction (seen: -9.9e-14 with gamma(0) = 5000 I); eigenvalues are accurate to
# about eps * ||gamma||, so only values below -1e-9 * gamma(0) count as lost definiteness.
GAIN_TOLERANCE = 1e-9


def _indefinite(loop, gain: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N) bool of gains that lost positive definiteness, and the smallest eigenvalues."""
    smallest = loop.critic.smallest_gain_eigenvalue(gain)
    return smallest < -GAIN_TOLERANCE * loop.critic.initial_gain, smallest


def diverged_rows(loop, y: torch.Tensor, bound: float) -> torch.Tensor:
    """(B,) bool: scenarios whose state ``y`` (B, D) has diverged.

    A scenario has diverged when any state is non-finite, when some ``|x_i|`` exceeds ``bound``,
    or when some critic gain ``gamma_i`` is no longer positive definite (smallest eigenvalue of
    its real block below ``-GAIN_TOLERANCE * gamma(0)``). The exact least-squares flow keeps
    ``gamma_i`` positive definite (:mod:`aci.split`), so losing it is an integration failure,
    and it makes the critic climb the Bellman error instead of descending it.
    """
    parts = loop.layout.unpack(y)
    finite = torch.isfinite(y).all(dim=1)
    big = parts["x"].abs().amax(dim=(1, 2)) > bound
    indefinite = _indefinite(loop, parts["critic_gain"])[0].any(dim=1)
    return ~finite | big | indefinite


def divergence_message(loop, y_bad: torch.Tensor, t: float, bound: float) -> str:
    """Why the state ``y_bad`` (D,) diverged at ``t``: the agent, the quantity and the time."""
    parts = loop.layout.unpack(y_bad[None])
    for name, value in parts.items():
        bad = ~torch.isfinite(value[0])
        if bad.any():
            agent = int(bad.reshape(value.shape[1], -1).any(dim=1).nonzero()[0, 0]) + 1
            return f"agent {agent}: {name} became non-finite at t = {t:.3f} s"
    indefinite, smallest = _indefinite(loop, parts["critic_gain"])
    indefinite, smallest = indefinite[0], smallest[0]
    if bool(indefinite.any()):
        agent = int(indefinite.nonzero()[0, 0])
        return (f"agent {agent + 1}: the critic gain gamma lost positive definiteness (smallest "
                f"eigenvalue {float(smallest[agent]):.3g}) at t = {t:.3f} s")
    x = parts["x"][0]
    agent = int(x.abs().amax(dim=1).argmax()) + 1
    return (f"agent {agent}: |x| = {float(x.abs().max()):.3g} exceeded the divergence bound "
            f"{bound:g} at t = {t:.3f} s")


def run_simulation(loop, y0: torch.Tensor, *, duration: float, method: str = "rk4",
                   step_size: float = 1e-3, record_every: float = 0.01, chunk: float = 1.0,
                   t0: float = 0.0, on_chunk: Callable | None = None, start_index: int = 0,
                   times=None, states=None, diverged_at: torch.Tensor | None = None,
                   divergence: dict | None = None, stop: Callable | None = None,
                   compile: bool = False, divergence_bound: float = math.inf,
                   stop_when_all_diverged: bool = True,
                   integrator: Integrator | None = None, startup_duration: float = 0.0,
                   startup_substeps: int = 1) -> SimulationResult:
    """Integrate from ``t0`` to ``duration`` in intervals of ``record_every``.

    After each interval: the divergence check (:func:`diverged_rows`), the critic's gain reset
    and, every ``chunk`` seconds, ``on_chunk(k, t, y, times, states)`` with ``k`` the number of
    intervals done (logging, progress, checkpoints; it may raise to stop the run). Then
    ``stop()``, if given, may end the run at this record (``interrupted`` in the result).

    ``times``/``states`` (lists, appended to) and ``diverged_at`` (B,)/``divergence`` (dict) are
    updated in place when given, so the caller always holds the run so far. To continue an
    interrupted run, pass those of the run, ``start_index = len(states) - 1`` and
    ``y0 = states[-1]``: the continuation equals the
    uninterrupted run bitwise, as every interval depends only on its start state and index. The
    run stops early once every scenario has diverged. ``integrator`` reuses an
    :class:`Integrator` of ``loop`` (and what it has compiled); ``method``, ``step_size`` and
    ``compile`` are then its own.

    The intervals before ``startup_duration`` take ``startup_substeps`` steps per step, through
    an eager integrator: a compiled one for a second step size would cost a second compile
    (~30 s on 2 cores), more than the few hundred eager steps of a startup layer (~3 s).
    """
    n_records = round(duration / record_every)
    per_chunk = max(1, round(chunk / record_every))
    times = [t0] if times is None else times
    states = [y0.detach().clone()] if states is None else states
    if integrator is None:
        integrator = Integrator(loop, method=method, step_size=step_size, compile=compile)
    n_startup = round(startup_duration / record_every)
    startup = (Integrator(loop, method=integrator.method,
                          step_size=integrator.step_size / startup_substeps)
               if n_startup > 0 and startup_substeps > 1 else integrator)
    B = y0.shape[0]
    # Updated in place, like times and states, so the caller can checkpoint at any chunk.
    diverged_at = torch.full((B,), math.nan, dtype=torch.float64) if diverged_at is None \
        else diverged_at
    messages: dict = {} if divergence is None else divergence
    last_good = y0.detach().clone()
    y = y0
    interrupted = False
    with torch.no_grad():
        for k in range(start_index, n_records):
            ta, tb = t0 + k * record_every, t0 + (k + 1) * record_every
            y = (startup if k < n_startup else integrator)(y, ta, tb)
            # Checked before the gain reset, which would replace an indefinite gamma by gamma(0)
            # and so hide the failure.
            bad = diverged_rows(loop, y, divergence_bound)
            if bool(bad.any()):
                for b in bad.nonzero()[:, 0].tolist():
                    if b not in messages:
                        messages[b] = divergence_message(loop, y[b], tb, divergence_bound)
                        diverged_at[b] = tb
                frozen = torch.isfinite(diverged_at).to(y.device)[:, None]
                y = torch.where(frozen, last_good, y)
            y, _ = loop.reset_gains(y)
            last_good = y.detach().clone()
            states.append(last_good)
            times.append(tb)
            done = k + 1 == n_records or (stop_when_all_diverged and len(messages) == B)
            if on_chunk is not None and ((k + 1) % per_chunk == 0 or done):
                on_chunk(k + 1, tb, y, times, states)
            if done:
                break
            if stop is not None and stop():
                interrupted = True
                break
    return SimulationResult(torch.tensor(times, dtype=y0.dtype), torch.stack(states),
                            diverged_at, messages, interrupted)


def simulate(loop, y0: torch.Tensor, **kwargs):
    """:func:`run_simulation`, returning only ``(times (T,), states (T, B, D))``."""
    result = run_simulation(loop, y0, **kwargs)
    return result.times, result.states
