"""Callbacks of :func:`aci.run`: a function called at every record, which may end the run.

    import aci
    from aci.callbacks import stop_at_consensus
    result = aci.run("configs/five_agents.yaml", callback=stop_at_consensus(window=5.0))
    result.summary["stopped"], result.summary["stop_reason"]   # "callback", "consensus ... held"

``callback(record)`` gets a :class:`Record` after each record of the run (``t = k *
solver.record_every``, k = 1, 2, ...; on ``--resume`` from the record the run continues at). A
true return value ends the run at that record: a string says why, any other true value reads
"the callback asked". The run then ends ``complete`` (figures, summary, checkpoint as at the end of
its duration) with ``"stopped": "callback"`` and ``"stop_reason"`` in ``summary.json``; a later
``python -m aci.train --resume DIR --extend SECONDS`` continues it from there. The value at the
last record is ignored (the run ends there anyway). The callback only observes: it runs between
records, outside the integration, so a run it does not stop is bitwise the run without it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["Record", "stop_at_consensus"]


@dataclass(frozen=True)
class Record:
    """The run at one record.

    ``time`` t (s) and ``index`` k (``t = k * record_every``); ``state`` the flat ODE state
    (B, D) of every scenario (:mod:`aci.state`; the run's own tensor: do not change it);
    ``loop`` the :class:`aci.closed_loop.ClosedLoop` (``loop.layout.unpack(state)`` splits
    it); ``diverged`` (B,) bool, the scenarios frozen after a divergence;
    ``consensus_tolerance`` the config's ``scenarios.consensus_tolerance``.
    """

    time: float
    index: int
    state: torch.Tensor
    loop: object
    diverged: torch.Tensor
    consensus_tolerance: float

    @property
    def parts(self) -> dict:
        """The state's components (``x`` (B, N, n), ``critic_weights`` (B, N, M), ...)."""
        return self.loop.layout.unpack(self.state)

    @property
    def x(self) -> torch.Tensor:
        """Every agent's state ``x_i`` (B, N, n)."""
        return self.parts["x"]


class stop_at_consensus:  # noqa: N801 - used as a function: stop_at_consensus(window=5.0)
    """Stop once consensus has held for ``window`` seconds: every ``||x_i|| < tol`` (default
    the config's ``scenarios.consensus_tolerance``) in every scenario that has not diverged, at
    every record of the last ``window`` s.

    The window starts at the first record in consensus and restarts when a record leaves it; the
    run stops at the first record with ``t - start >= window`` (``window = 0``: at the first
    record in consensus).
    """

    def __init__(self, window: float = 5.0, tol: float | None = None):
        if not (isinstance(window, (int, float)) and math.isfinite(window) and window >= 0):
            raise ValueError(f"stop_at_consensus: window must be a finite number of seconds >= 0, "
                             f"got {window!r}")
        if tol is not None and not (isinstance(tol, (int, float)) and tol > 0):
            raise ValueError(f"stop_at_consensus: tol must be positive, got {tol!r}")
        self.window, self.tol = float(window), tol
        self.since: float | None = None

    def __call__(self, record: Record) -> str | None:
        tol = record.consensus_tolerance if self.tol is None else self.tol
        x = record.x[~record.diverged.to(record.state.device)]
        if x.shape[0] == 0 or not bool((x.norm(dim=-1) < tol).all()):
            self.since = None
            return None
        if self.since is None:
            self.since = record.time
        if record.time - self.since >= self.window - 1e-9 * max(1.0, self.window):
            return (f"consensus (every ||x_i|| < {tol:g}) held for {record.time - self.since:g} s, "
                    f"from t = {self.since:g} s to {record.time:g} s")
        return None
