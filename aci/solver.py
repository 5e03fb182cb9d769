"""Time integration of the closed loop: the step grid, the events, and the methods' registry.

:class:`Integrator` advances the state with a fixed step and applies the closed loop's discrete
events (the critic's gain reset) on the step grid, between steps, never at Runge-Kutta stage
times (:mod:`aci.events`). :func:`run_simulation` runs a whole experiment record by record,
checking for divergence at each record and calling ``on_chunk`` every ``chunk`` seconds, where
the caller logs, shows progress and checkpoints. Records only observe: a run's numbers do not
depend on ``record_every``. Nothing is logged from inside the right-hand side.

Fixed steps are the honest default: the identifier's ``sgn`` makes the right-hand side
discontinuous (docs/method.md#numerics), and adaptive step control chatters on it.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from .closed_loop import StiffData
from .compiling import compiled, steady_state
from .events import Schedule
from .multistep import MultiStep
from .values import ConfigError, Errors, positive

METHODS = {
    "split_rk4": "aci.solvers.split_rk4:SplitRK4Method",
    "rk4_fused": "aci.solvers.rk4_fused:FusedRK4",
    "rk4": "aci.solvers.torchdiffeq:RK4",
    "euler": "aci.solvers.torchdiffeq:Euler",
    "midpoint": "aci.solvers.torchdiffeq:Midpoint",
    "heun2": "aci.solvers.torchdiffeq:Heun2",
    "heun3": "aci.solvers.torchdiffeq:Heun3",
}
"""Registered integration methods (``solver.method``): ``name -> "aci.solvers.FILE:Class"``, an
:class:`aci.solvers.Method` in its own file, imported when a config names it (or the class
itself; docs/architecture.md#add-a-solver-method)."""


def method_class(name: str):
    """The :class:`aci.solvers.Method` subclass registered as ``name`` in :data:`METHODS`."""
    entry = METHODS[name]
    if not isinstance(entry, str):
        return entry
    module, _, attr = entry.partition(":")
    return getattr(importlib.import_module(module), attr)


class Integrator:
    """Advances the closed loop with a fixed step, applying its discrete events on the step grid.

    ``method`` names an :class:`aci.solvers.Method` in :data:`METHODS`: ``split_rk4``
    (:class:`~aci.split.SplitRK4`), ``rk4_fused`` (torchdiffeq's ``rk4`` in one step function)
    or a fixed-grid torchdiffeq method. The method integrates between two events; the grid and
    the events are the integrator's. With ``compile`` the right-hand side (or the step, and the
    events) go through ``torch.compile``.

    Step ``k`` (counted from ``t = 0``) starts at ``t = k * step_size``; after it the events of
    ``loop.events()`` whose interval divides ``k`` are applied (:mod:`aci.events`). Both depend
    on ``k`` alone, so integrating ``[t0, t1]`` in one call or in many gives the same numbers,
    bit for bit. ``events=False`` integrates without them.

    Compiled, a method that allows it (``many_steps``: ``split_rk4``, ``rk4_fused``) runs the
    steps between two events as one compiled call (:class:`MultiStep`) where gradients are off (``torch.no_grad``, as in
    :func:`run_simulation`); ``multistep=False``, or gradients on, calls the compiled step once
    per step instead (the same numbers, bit for bit; slower for small batches).
    """

    def __init__(self, loop, *, method: str = "rk4", step_size: float = 1e-3,
                 compile: bool = False, events: bool = True, multistep: bool = True):
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
        self.loop, self.method, self.step_size = loop, method, step_size
        self.compile = compile
        self._warm: set = set()  # (shape, dtype, device) already integrated once
        self._stepper = method_class(method)(loop, compile=compile)
        self._multistep = None
        if compile and multistep and self._stepper.many_steps:
            self._multistep = MultiStep(self._stepper.one_step)
        self.schedule = Schedule(loop.events() if events else [], step_size)
        if compile and hasattr(loop, "compile_events"):
            loop.compile_events()
        self._apply = {e.name: self._compiled_event(e) if compile and e.compile else e.apply
                       for e in self.schedule.events}
        self.last_event_info = None
        """``(k, info)``: what the last event that returned something returned, after step k."""

    def with_step_size(self, step_size: float) -> Integrator:
        """An integrator of the same loop, method and events at another step size.

        On the multi-step path it shares this one's compiled loop, whose step size is an input
        (:class:`MultiStep`): the startup layer's finer step costs no second compile (with
        gradients on it takes the per-step path, and compiles its step again). Otherwise it is
        an eager integrator: a second compile would cost more than the few hundred steps of a
        startup layer save.
        """
        if self._multistep is None:
            return Integrator(self.loop, method=self.method, step_size=step_size,
                              events=bool(self.schedule))
        other = copy.copy(self)
        other.step_size = step_size
        other.schedule = Schedule(self.schedule.events, step_size, device=self.schedule.device)
        other._warm = set()
        other.last_event_info = None
        return other

    @staticmethod
    def _compiled_event(event):
        # t is left out: a float argument would be a guard of the compiled graph, and every new
        # value a recompile. A compiled event does not read it (Event's contract).
        fn = compiled(lambda y, due: event.apply(y, due, None))
        return lambda y, due, t: fn(y, due)

    def steps_between(self, t0: float, t1: float) -> int:
        return max(1, round((t1 - t0) / self.step_size))

    def step_index(self, t: float) -> int:
        """The global index of the step that starts at ``t``."""
        return round(t / self.step_size)

    def __call__(self, y, t0: float, t1: float):
        """Advance ``y`` (B, D) from ``t0`` to ``t1`` in ``round((t1 - t0) / step_size)`` steps."""
        return self.advance(y, t0, t1)[0]

    def advance(self, y, t0: float, t1: float, cache=None):
        """:meth:`__call__` that also takes and returns the split step's carried evaluation.

        ``cache`` is what an earlier call returned for the state it returned (``None``: start
        afresh). A caller that changes the state in a way the right-hand side reads must pass
        ``None``. Methods that carry nothing return ``None``.
        """
        n_steps = self.steps_between(t0, t1)
        k, end = self.step_index(t0), self.step_index(t0) + n_steps
        key = (tuple(y.shape), y.dtype, y.device)
        fast = self.compile and key in self._warm
        if self.schedule.device != y.device:
            self.schedule = Schedule(self.schedule.events, self.step_size, device=y.device)
        if hasattr(self.loop, "at_time"):  # the link failures' graph of t0 (aci.link_failures)
            self.loop.at_time(t0)
        state = self._stepper.split_state(y)
        while k < end:
            event_at = self.schedule.next_after(k)
            stop = end if event_at is None else min(end, event_at)
            # Guards are skipped for the steps only: an event may compile its first version
            # later in the run (the extrapolation's evaluation, at its first redraw).
            with steady_state() if fast else contextlib.nullcontext():
                state, cache = self._march(state, k, stop - k, cache)
            k = stop
            if k == event_at:
                state, cache = self._events(state, k, cache)
        out = self._stepper.merge_state(state)
        self._warm.add(key)
        return out, cache

    def _march(self, state, k0: int, n_steps: int, cache):
        multistep = self._multistep if not torch.is_grad_enabled() else None
        return self._stepper.march(state, k0, n_steps, self.step_size, cache, multistep)

    def _events(self, state, k: int, cache):
        y = self._stepper.merge_state(state)
        for event, due in self.schedule.due(k):
            y, info = self._apply[event.name](y, due, k * self.step_size)
            if info is not None:
                self.last_event_info = (k, info)
            if event.changes_rates:
                cache = None
        return self._stepper.split_state(y), cache


def steps_taken(duration: float, step_size: float, startup_duration: float = 0.0,
                startup_substeps: int = 1) -> int:
    """The integration steps of a run of ``duration`` seconds, the startup layer's included."""
    startup = min(duration, startup_duration)
    fine = round(startup / step_size * startup_substeps) if startup_substeps > 1 else 0
    coarse = round((duration - (startup if startup_substeps > 1 else 0.0)) / step_size)
    return fine + coarse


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


def _indefinite(loop, gain: torch.Tensor, smallest: torch.Tensor | None = None):
    """(B, N) bool of gains that lost positive definiteness, and the smallest eigenvalues."""
    if smallest is None:
        smallest = loop.critic.smallest_gain_eigenvalue(gain)
    return loop.critic.lost_definiteness(smallest), smallest


def diverged_rows(loop, y: torch.Tensor, bound: float,
                  smallest: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) bool: scenarios whose state ``y`` (B, D) has diverged.

    A scenario has diverged when any state is non-finite, when some ``|x_i|`` exceeds ``bound``,
    or when some critic gain ``gamma_i`` is no longer positive definite
    (:meth:`aci.critic.Critic.lost_definiteness`). The exact least-squares flow keeps
    ``gamma_i`` positive definite (:mod:`aci.split`), so losing it is an integration failure,
    and it makes the critic climb the Bellman error instead of descending it. ``smallest``
    (B, N): those eigenvalues where already known (the gain reset computes them).
    """
    parts = loop.layout.unpack(y)
    finite = torch.isfinite(y).all(dim=1)
    big = parts["x"].abs().amax(dim=(1, 2)) > bound
    if "critic_gain" not in parts:  # gamma = gamma(0), positive definite
        return ~finite | big
    indefinite = _indefinite(loop, parts["critic_gain"], smallest)[0].any(dim=1)
    return ~finite | big | indefinite


def _agent_problems(loop, y: torch.Tensor, bound: float) -> list[tuple[int, str]]:
    """``(agent, what)`` for every agent of the state ``y`` (D,) that has diverged."""
    parts = loop.layout.unpack(y[None])
    out = {}
    for name, value in parts.items():
        bad = ~torch.isfinite(value[0]).reshape(value.shape[1], -1).all(dim=1)
        for agent in bad.nonzero()[:, 0].tolist():
            out.setdefault(agent, f"{name} became non-finite")
    indefinite, smallest = _indefinite(loop, parts["critic_gain"]) if "critic_gain" in parts \
        else (torch.zeros(1, loop.n_agents, dtype=torch.bool), None)
    for agent in indefinite[0].nonzero()[:, 0].tolist():
        out.setdefault(agent, f"the critic gain gamma lost positive definiteness (smallest "
                              f"eigenvalue {float(smallest[0, agent]):.3g})")
    x = parts["x"][0].abs().amax(dim=1)
    for agent in (x > bound).nonzero()[:, 0].tolist():
        out.setdefault(agent, f"|x| = {float(x[agent]):.3g} exceeded the divergence bound "
                              f"{bound:g}")
    return sorted(out.items())


def divergence_message(loop, y_bad: torch.Tensor, t: float, bound: float,
                       y_before: torch.Tensor | None = None) -> str:
    """Why the state ``y_bad`` (D,) diverged at ``t``: the agent, the quantity and the time.

    Within one step a diverging agent's non-finite values reach the agents that hear it, so
    several agents may look diverged at once. Where ``y_before`` (D,), the last good state, is
    given, the agent named is the one whose state was largest there, among those diverged at
    ``t`` (the one that led); otherwise the lowest-numbered.
    """
    problems = _agent_problems(loop, y_bad, bound)
    if not problems:
        return f"diverged at t = {t:.3f} s"
    agent, what = problems[0]
    if y_before is not None and len(problems) > 1:
        parts = loop.layout.unpack(y_before[None])
        size = torch.zeros(loop.n_agents, dtype=y_before.dtype, device=y_before.device)
        for value in parts.values():
            size = torch.maximum(size, value[0].reshape(loop.n_agents, -1).abs().amax(dim=1))
        agent, what = max(problems, key=lambda p: float(size[p[0]]))
    return f"agent {agent + 1}: {what} at t = {t:.3f} s"


def first_divergence(integrator: Integrator, y_good: torch.Tensor, ta: float, tb: float,
                     bound: float) -> tuple[str, float]:
    """Replay ``[ta, tb]`` from the good state ``y_good`` (1, D) step by step: the message of
    :func:`divergence_message` at the first step that diverged, and that step's end time.

    Eager and with a fresh evaluation at each step, so it may differ from the run in the last
    bits; it only locates the failure.
    """
    loop = integrator.loop
    eager = Integrator(loop, method=integrator.method, step_size=integrator.step_size)
    h = integrator.step_size
    y, k0 = y_good, integrator.step_index(ta)
    for k in range(k0, k0 + integrator.steps_between(ta, tb)):
        y_next = eager(y, k * h, (k + 1) * h)
        if bool(diverged_rows(loop, y_next, bound)[0]):
            message = divergence_message(loop, y_next[0], (k + 1) * h, bound, y[0])
            return f"{message} (seen at the record t = {tb:.3f} s)", (k + 1) * h
        y = y_next
    # the replay did not diverge (it differs from the run in rounding): report the record
    return divergence_message(loop, y[0], tb, bound, y_good[0]), tb


def run_simulation(loop, y0: torch.Tensor, *, duration: float, method: str = "rk4",
                   step_size: float = 1e-3, record_every: float = 0.01, chunk: float = 1.0,
                   t0: float = 0.0, on_chunk: Callable | None = None, start_index: int = 0,
                   times=None, states=None, diverged_at: torch.Tensor | None = None,
                   divergence: dict | None = None, stop: Callable | None = None,
                   compile: bool = False, divergence_bound: float = math.inf,
                   stop_when_all_diverged: bool = True,
                   integrator: Integrator | None = None, startup_duration: float = 0.0,
                   startup_substeps: int = 1, solver_state: dict | None = None) -> SimulationResult:
    """Integrate from ``t0`` to ``duration``, recording every ``record_every``.

    The discrete events (the critic's gain reset) happen inside the integration, on the step
    grid (:class:`Integrator`); the records only observe. After each record: the divergence
    check (:func:`diverged_rows`) and, every ``chunk`` seconds,
    ``on_chunk(k, t, y, times, states)`` with ``k`` the number of records done (logging,
    progress, checkpoints; it may raise to stop the run). Then ``stop()``, if given, may end the
    run at this record (``interrupted`` in the result).

    ``times``/``states`` (lists, appended to), ``diverged_at`` (B,)/``divergence`` (dict) and
    ``solver_state`` (dict: the split step's carried evaluation, :meth:`Integrator.advance`) are
    updated in place when given, so the caller always holds the run so far. To continue an
    interrupted run, pass those of the run, ``start_index = len(states) - 1`` and
    ``y0 = states[-1]``: the continuation equals the uninterrupted run bitwise. A scenario that
    diverged is frozen at its last good state from then on (a resumed one too). The run stops
    early once every scenario has diverged. ``integrator`` reuses an :class:`Integrator` of
    ``loop`` (and what it has compiled); ``method``, ``step_size`` and ``compile`` are then its
    own.

    The time before ``startup_duration`` is integrated at ``step_size / startup_substeps``
    (:meth:`Integrator.with_step_size`): compiled, through the main step's compiled loop, or
    eagerly where that loop is not used.
    """
    n_records = round(duration / record_every)
    per_chunk = max(1, round(chunk / record_every))
    times = [t0] if times is None else times
    states = [y0.detach().clone()] if states is None else states
    if integrator is None:
        integrator = Integrator(loop, method=method, step_size=step_size, compile=compile)
    layered = startup_duration > 0 and startup_substeps > 1
    startup = integrator.with_step_size(integrator.step_size / startup_substeps) if layered \
        else None
    B = y0.shape[0]
    # Updated in place, like times and states, so the caller can checkpoint at any chunk.
    diverged_at = torch.full((B,), math.nan, dtype=torch.float64) if diverged_at is None \
        else diverged_at
    messages: dict = {} if divergence is None else divergence
    solver_state = {} if solver_state is None else solver_state
    carried = solver_state.get("carried")
    last_good = y0.detach().clone()
    y = y0
    interrupted = False

    def advance(y, ta, tb, carried):
        """``[ta, tb]`` through the startup layer and/or the main integrator."""
        pieces = [(startup, "startup", ta, min(tb, startup_duration)),
                  (integrator, "main", max(ta, startup_duration), tb)] if layered \
            else [(integrator, "main", ta, tb)]
        for integ, name, a, b in pieces:
            if b - a <= 1e-12 * max(1.0, abs(b)):
                continue
            cache = carried[1] if carried is not None and carried[0] == name else None
            y, cache = integ.advance(y, a, b, cache)
            carried = (name, cache)
        return y, carried

    with torch.no_grad():
        for k in range(start_index, n_records):
            ta, tb = t0 + k * record_every, t0 + (k + 1) * record_every
            y, carried = advance(y, ta, tb, carried)
            info = None
            used = startup if layered and tb <= startup_duration + 1e-12 else integrator
            if used.last_event_info is not None and \
                    used.last_event_info[0] == used.step_index(tb):
                info = used.last_event_info[1]
            bad = diverged_rows(loop, y, divergence_bound, info)
            if bool(bad.any()):
                for b in bad.nonzero()[:, 0].tolist():
                    if b not in messages:
                        messages[b], _ = first_divergence(used, last_good[b:b + 1], ta, tb,
                                                          divergence_bound)
                        diverged_at[b] = tb
            frozen = torch.isfinite(diverged_at)
            if bool(frozen.any()):  # diverged_at lives on the host: no device synchronisation
                # Rows do not interact, so the others' carried evaluation stays valid; the
                # frozen rows' is stale, and they are put back here after every record.
                y = torch.where(frozen.to(y.device)[:, None], last_good, y)
            last_good = y.detach().clone()
            solver_state["carried"] = carried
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


def export_solver_state(solver_state: dict) -> dict:
    """``run_simulation``'s ``solver_state`` as plain data on the CPU (for a checkpoint)."""
    carried = solver_state.get("carried")
    if carried is None or carried[1] is None:
        return {}
    name, (rate, aux) = carried
    return {"integrator": name, "rate": rate.detach().cpu(),
            "aux": [None if a is None else a.detach().cpu() for a in aux]}


def import_solver_state(plain: dict, device) -> dict:
    """The inverse of :func:`export_solver_state`, on ``device``."""
    if not plain:
        return {}
    aux = StiffData._make([None if a is None else a.to(device) for a in plain["aux"]])
    return {"carried": (plain["integrator"], (plain["rate"].to(device), aux))}


def simulate(loop, y0: torch.Tensor, **kwargs):
    """:func:`run_simulation`, returning only ``(times (T,), states (T, B, D))``."""
    result = run_simulation(loop, y0, **kwargs)
    return result.times, result.states


# ---------------------------------------------------------------------------- config checks
def check_solver_config(s) -> None:
    """The ``solver`` section: positive times on one grid, a known method."""
    errors = Errors()
    for name, allow_inf in (("step_size", False), ("duration", False), ("record_every", False),
                            ("chunk", False), ("divergence_bound", True)):
        with errors.check():
            positive(getattr(s, name), f"solver.{name}", allow_inf=allow_inf)
    errors.raise_any()
    for name, value, unit in (("record_every", s.record_every, s.step_size),
                              ("chunk", s.chunk, s.record_every),
                              ("duration", s.duration, s.record_every)):
        ratio = value / unit
        with errors.check():
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
                raise ConfigError(
                    f"solver.{name}: must be a whole multiple of "
                    f"{'step_size' if name == 'record_every' else 'record_every'} ({unit:g}), "
                    f"got {value:g}"
                )
    with errors.check():
        positive(s.startup_duration, "solver.startup_duration", allow_zero=True)
        # A config that never wrote the key meets the default's 20 ms layer here: say so.
        default = next(f.default for f in dataclasses.fields(s) if f.name == "startup_duration")
        hint = (" (the default startup layer, that of configs/five_agents.yaml; set "
                "solver.startup_duration: 0 to run without it)" if s.startup_duration == default else "")
        if s.startup_duration > s.duration:
            raise ConfigError(f"solver.startup_duration: must not exceed duration ({s.duration:g}), "
                              f"got {s.startup_duration:g}{hint}")
        ratio = s.startup_duration / s.step_size
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise ConfigError(f"solver.startup_duration: must be a whole multiple of step_size "
                              f"({s.step_size:g}), got {s.startup_duration:g}{hint}")
    with errors.check():
        if not 1 <= s.startup_substeps <= 1_000_000:
            raise ConfigError(f"solver.startup_substeps: must be an integer in [1, 1e6] (1: the "
                              f"normal step), got {s.startup_substeps}")
    with errors.check():
        if s.checkpoint_every < 0:
            raise ConfigError(
                f"solver.checkpoint_every: must be a number of chunks >= 0 (0: only at the end), "
                f"got {s.checkpoint_every}"
            )
    with errors.check():
        if not (s.compile is True or s.compile is False or s.compile == "auto"):
            raise ConfigError(f"solver.compile: must be true, false or auto (compile when the run "
                              f"is long enough to repay it), got {s.compile!r}")
    with errors.check():
        if s.method not in METHODS:
            raise ConfigError(f"solver.method: unknown {s.method!r}; valid: {', '.join(METHODS)}")
    errors.raise_any()
