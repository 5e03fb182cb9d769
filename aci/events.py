"""Discrete events of the closed loop, on the integration step grid.

An event changes the state between two integration steps, never at a Runge-Kutta stage time:
the critic's gain reset (``critic.reset_every``), and any later event of the same kind (a redraw
of extrapolation points, an update of a history stack). Its times are whole multiples of its
interval, counted in steps from ``t = 0``, so they depend on the model and the step size alone:
not on how often the run records, logs or checkpoints, and not on whether it was resumed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Event:
    """A discrete event every ``interval[i]`` seconds for agent ``i``.

    ``apply(y, due, t) -> (y, info)`` takes the flat state (B, D), a (N,) bool tensor of the
    agents whose interval ends now and the time ``t`` (a float, the step grid's: draws keyed
    by the event's index use ``round(t / interval)``), and returns the new state and a tensor
    (or ``None``) that the integrator keeps for the caller (the gain reset's ``lambda_min``).
    With ``compile`` it goes through ``torch.compile`` when the integrator compiles: it must then
    be branch-free in the data (no host synchronisation), and it receives ``t = None``. The
    events here run eagerly: the gain reset costs 158 us eagerly per call (3,000 calls in the
    main job, 0.5 s), and its compile 8-10 s on a fresh cache and ~2 s in every process on a
    warm one (tracing again before the cache lookup; docs/results/performance.md#cold-start).
    ``changes_rates``: whether the right-hand side reads what the event changes,
    so that an evaluation made before the event cannot be reused after it.
    ``at``: one-shot times instead of (or besides) the intervals, each a whole number of steps
    (a link failure, :mod:`aci.link_failures`); ``due`` is then ``None``. The integrator never
    applies an event at step 0 (events come after a step): ``t = 0`` belongs to the initial state.
    """

    name: str
    interval: tuple[float, ...]
    apply: Callable
    changes_rates: bool = True
    compile: bool = False
    at: tuple[float, ...] = ()


def steps_per_interval(interval: float, step_size: float) -> int:
    """``interval / step_size`` as a whole number; ``ValueError`` if it is not one."""
    ratio = interval / step_size
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"an event interval of {interval:g} s is not a whole number of steps of "
                         f"{step_size:g} s")
    return steps


def steps_at(time: float, step_size: float) -> int:
    """``time / step_size`` as a whole number ``>= 0``; ``ValueError`` if it is not one."""
    ratio = time / step_size
    steps = round(ratio)
    if steps < 0 or abs(ratio - steps) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"an event time of {time:g} s is not a whole number of steps of "
                         f"{step_size:g} s")
    return steps


class Schedule:
    """Which events are due after global step ``k`` (steps of ``step_size`` counted from t = 0).

    ``due(k)`` lists ``(event, mask)`` with ``mask`` an (N,) bool tensor on ``device``; masks are
    made once per pattern, so a run makes no new tensors (and no host-to-device copies) for them.
    """

    def __init__(self, events: list[Event], step_size: float, device=None):
        self.events = list(events)
        self.periods = [[steps_per_interval(v, step_size) for v in e.interval] for e in self.events]
        self.one_shot = [sorted({steps_at(v, step_size) for v in e.at}) for e in self.events]
        self.device = device
        self._masks: dict = {}

    def __bool__(self) -> bool:
        return bool(self.events)

    def due(self, k: int) -> list:
        out = []
        for event, periods, once in zip(self.events, self.periods, self.one_shot, strict=True):
            if k in once:
                out.append((event, None))
                continue
            if not periods:
                continue
            pattern = tuple(k % p == 0 for p in periods)
            if any(pattern):
                key = (event.name, pattern)
                if key not in self._masks:
                    self._masks[key] = torch.tensor(pattern, device=self.device)
                out.append((event, self._masks[key]))
        return out

    def next_after(self, k: int) -> int | None:
        """The first global step index ``> k`` at which some event is due (``None``: none)."""
        steps = [(k // p + 1) * p for periods in self.periods for p in periods]
        steps += [next(s for s in once if s > k) for once in self.one_shot if once and once[-1] > k]
        return min(steps) if steps else None
