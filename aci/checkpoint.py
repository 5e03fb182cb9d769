"""Checkpoints: what a run needs to continue exactly where it stopped, and nothing more.

A run's state at record ``k`` is the full flat ODE state ``y(t_k)`` (B, D): the agents, the
identifiers (their random initial weights included, so nothing is re-drawn), the critics, the
actors and the accumulated costs (:mod:`aci.state`). Integration from record ``k`` on depends only
on ``y(t_k)`` and ``k`` (the interval ``[t_k, t_k+1]`` is computed from ``k``), so a run resumed
from a checkpoint equals the uninterrupted run bitwise with the fixed-step methods of
:mod:`aci.solver`.

The records themselves live in ``trajectory.parts`` (then ``trajectory.npz``), not here. The
checkpoint keeps the states of the evaluation block the run stopped in (:func:`aci.trajectory.block_start`, at most
:data:`aci.trajectory.BLOCK_RECORDS` records, the last one ``y(t_k)``): a resumed run evaluates
that block again as a whole, so its ``trajectory.npz`` is bitwise the uninterrupted run's, and
takes the records before the block from ``trajectory.parts`` (:mod:`aci.records`).

``checkpoint.pt`` (``torch.save``, written atomically) holds a :class:`Checkpoint` as plain data.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from .trajectory import atomic_write, block_start

CHECKPOINT = "checkpoint.pt"
"""The checkpoint's file name inside a run directory."""

FORMAT = 2
"""2: ``states`` holds the records from ``first_record`` on; 1 (still read): every record."""

STATUSES = ("running", "interrupted", "diverged", "complete")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable, or does not belong to the run's config."""


@dataclass
class Checkpoint:
    """A run after ``record_index`` recorded intervals.

    ``times`` (k+1,) are the times of every record so far; ``states`` (k+1-first_record, B, D)
    the states of records ``first_record..k``, ``states[-1]`` the state to continue from.
    ``diverged_at`` (B,) and ``divergence`` carry the divergence check's findings;
    ``wall_time_s`` the wall time spent so far; ``config`` the resolved config (YAML); ``status``
    one of :data:`STATUSES`.
    """

    times: torch.Tensor
    states: torch.Tensor
    config: str
    status: str = "running"
    wall_time_s: float = 0.0
    diverged_at: torch.Tensor | None = None
    divergence: dict = field(default_factory=dict)
    solver_state: dict = field(default_factory=dict)
    """The split integrator's carried evaluation (:func:`aci.solver.export_solver_state`): a
    resumed run continues with it, as the uninterrupted run does, instead of a fresh one."""
    first_record: int = 0
    format: int = FORMAT

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        if self.diverged_at is None:
            self.diverged_at = torch.full((self.states.shape[1],), math.nan, dtype=torch.float64)
        if self.first_record + len(self.states) != len(self.times) or len(self.states) == 0:
            raise ValueError(f"states of records {self.first_record}.."
                             f"{self.first_record + len(self.states) - 1} do not end at the last "
                             f"of {len(self.times)} records")

    @property
    def record_index(self) -> int:
        """``k``: the records ``0..k`` are done."""
        return len(self.times) - 1

    @property
    def time(self) -> float:
        return float(self.times[-1])

    @property
    def state(self) -> torch.Tensor:
        """``y(t_k)`` (B, D), the state to continue from."""
        return self.states[-1]

    @classmethod
    def from_run(cls, times: list, states: list, *, offset: int = 0, **kwargs) -> Checkpoint:
        """From the lists that :func:`aci.solver.run_simulation` appends to (``states[j]`` is
        record ``offset + j``): keeps the states of the evaluation block of the last record."""
        k = len(times) - 1
        first = max(block_start(k, *states[-1].shape), offset)
        return cls(times=torch.tensor(times, dtype=torch.float64),
                   states=torch.stack(states[first - offset:]).detach().cpu(), first_record=first,
                   **kwargs)

    def save(self, path: Path) -> None:
        data = asdict(self)
        data["diverged_at"] = self.diverged_at.cpu()
        atomic_write(path, lambda f: torch.save(data, f), binary=True)

    @classmethod
    def load(cls, path: Path) -> Checkpoint:
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"no checkpoint {str(path)!r}: the run never reached its first "
                                  f"checkpoint, or this is not a run directory")
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # noqa: BLE001 - any unreadable file is reported the same way
            raise CheckpointError(f"cannot read the checkpoint {str(path)!r}: {err}") from None
        if not isinstance(data, dict) or data.get("format") not in (1, FORMAT):
            raise CheckpointError(f"{str(path)!r} is not a checkpoint of format 1 or {FORMAT}")
        data["format"] = FORMAT  # format 1 held every record: first_record = 0 reads it as 2
        return cls(**data)
