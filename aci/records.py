"""The recording policy (the ``record`` section) and the stream of a run's records to disk.

A run evaluates its recorded states block by block (:func:`aci.trajectory.block_start`) as they
arrive. :class:`RecordStream` reduces each evaluated block to what the policy keeps
(:class:`RecordPolicy`: every agent's records, or those of some agents and the quantiles over all
of them, :func:`agent_statistics`), hands the full block to TensorBoard, and writes the reduced
records to ``trajectory.parts`` at every chunk: one file per part, named by its records
(:func:`aci.trajectory.part_files`). A checkpoint's first state always starts a part, so a resumed
run keeps the parts before it and writes the rest again, bitwise the same. When the run stops the
parts are consolidated into ``trajectory.npz`` (:func:`aci.trajectory.write_consolidated`), and
removed once nothing can resume. Memory holds one chunk of reduced records and about two blocks
of states, whatever the run's length (docs/guide.md#recording).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .trajectory import (
    PARTS,
    Trajectory,
    atomic_write,
    block_records,
    block_start,
    part_files,
    part_path,
    write_consolidated,
)
from .values import ConfigError, Errors

AUTO_ALL_AGENTS = 20
"""``record.agents: auto`` keeps every agent's records in full up to this many agents (the
networks of configs/, and the any-graph studies of up to 10, keep today's files). Above it:
``record.sample`` agents in full, and the quantiles over all. TensorBoard writes per-agent tags
up to this many agents and aggregate tags above (:mod:`aci.logger`)."""

STATISTICS = ("state_norm", "error_norm", "bellman_error", "identifier_error", "parameter_error",
              "critic_weight_change", "actor_weight_change")
"""The per-agent quantities whose quantiles over the agents ``record.statistics`` keeps:
``||x_i||``, ``||e_i||``, ``|delta_i|``, ``||x_i - xhat_i||``, ``||theta_hat_i - theta*||`` (where
the truth is known) and ``||W_i(t_k) - W_i(t_k-1)||`` of the critic's and the actor's weights (0 at
record 0)."""


def sample_agents(n_agents: int, count: int) -> list[int]:
    """``count`` agents (0-based) spread evenly over ``0..N-1``, the first and the last among them."""
    if count >= n_agents:
        return list(range(n_agents))
    return sorted({int(round(v)) for v in np.linspace(0, n_agents - 1, count)})


def check_record_config(rec, n_agents: int | None) -> None:
    """The ``record`` section: agents that exist, a positive sample, quantiles in [0, 1]."""
    errors = Errors()
    with errors.check():
        spec = rec.agents
        if isinstance(spec, str):
            if spec not in ("all", "auto"):
                raise ConfigError(f"record.agents: unknown {spec!r}; valid: all, auto, or a list of "
                                  f"agent numbers")
        elif isinstance(spec, list) and spec:
            for a in spec:
                if isinstance(a, bool) or not isinstance(a, int):
                    raise ConfigError(f"record.agents: agents are numbered from 1, got {a!r}")
                if a < 1 or (n_agents is not None and a > n_agents):
                    within = f"1..{n_agents}" if n_agents is not None else "from 1"
                    raise ConfigError(f"record.agents: agent {a} does not exist; the network's agents "
                                      f"are {within}")
            if len(set(spec)) < len(spec):
                raise ConfigError(f"record.agents: an agent is listed twice in {spec}")
        else:
            raise ConfigError(f"record.agents: expected all, auto or a non-empty list of agent numbers, "
                              f"got {spec!r}")
    with errors.check():
        if isinstance(rec.sample, bool) or not isinstance(rec.sample, int) or rec.sample < 1:
            raise ConfigError(f"record.sample: must be a number of agents >= 1, got {rec.sample!r}")
    with errors.check():
        if not (rec.statistics is True or rec.statistics is False or rec.statistics == "auto"):
            raise ConfigError(f"record.statistics: must be true, false or auto (when record.agents "
                              f"does not keep every agent), got {rec.statistics!r}")
    with errors.check():
        q = rec.quantiles
        if not isinstance(q, list) or not q:
            raise ConfigError(f"record.quantiles: expected a non-empty list of numbers in [0, 1], "
                              f"got {q!r}")
        for v in q:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ConfigError(f"record.quantiles: {v!r} is outside [0, 1]; a quantile is a fraction "
                                  f"of the agents (0.5: the median)")
    errors.raise_any()


@dataclass(frozen=True)
class RecordPolicy:
    """The resolved ``record`` section of a network of ``n_agents``: the agents kept in full
    (0-based, sorted), whether the statistics are kept, and their quantiles."""

    n_agents: int
    agents: tuple
    statistics: bool
    quantiles: tuple

    @classmethod
    def from_config(cls, rec, n_agents: int) -> RecordPolicy:
        if rec.agents == "all" or (rec.agents == "auto" and n_agents <= AUTO_ALL_AGENTS):
            agents = list(range(n_agents))
        elif rec.agents == "auto":
            agents = sample_agents(n_agents, rec.sample)
        else:
            agents = sorted(a - 1 for a in rec.agents)
        every = len(agents) == n_agents
        statistics = not every if rec.statistics == "auto" else bool(rec.statistics)
        return cls(n_agents, tuple(agents), statistics, tuple(float(q) for q in rec.quantiles))

    @property
    def every_agent(self) -> bool:
        return len(self.agents) == self.n_agents


def agent_values(traj: Trajectory, previous=None) -> dict:
    """The :data:`STATISTICS` per agent, ``{name: (T, B, K)}``, of ``traj``'s agents.

    ``previous``: ``(critic, actor)`` weights (B, K, M) at the record before ``traj``'s first
    (``None``: its first record is record 0, where the change is 0).
    """
    out = {"state_norm": np.linalg.norm(traj.x, axis=-1),
           "error_norm": np.linalg.norm(traj.error, axis=-1),
           "bellman_error": np.abs(traj.bellman_error),
           "identifier_error": traj.identifier_error}
    if traj.parameter_error is not None:
        out["parameter_error"] = traj.parameter_error
    for k, name in enumerate(("critic_weights", "actor_weights")):
        w = getattr(traj, name)
        before = np.concatenate([w[:1] if previous is None else previous[k][None], w[:-1]])
        out[name.replace("weights", "weight_change")] = np.linalg.norm(w - before, axis=-1)
    return out


def agent_statistics(values: dict, quantiles) -> dict:
    """``{name: (T, B, Q)}``: the ``quantiles`` over the agents (last axis) of each of ``values``."""
    q = np.asarray(quantiles, dtype=float)
    return {k: np.ascontiguousarray(np.moveaxis(np.quantile(v, q, axis=-1), 0, -1)) for k, v in values.items()}


def reduce(full: Trajectory, policy: RecordPolicy, previous=None) -> Trajectory:
    """What ``policy`` keeps of ``full`` (every agent's records of a block): the agents' records,
    and the statistics over every agent (``previous``: see :func:`agent_values`)."""
    every = policy.every_agent
    agents = None if every else np.asarray(policy.agents, dtype=np.int64)
    arrays = full._over_time()
    if not every:
        arrays = {k: v if k == "times" else v[:, :, agents] for k, v in arrays.items()}
    out = full._with(arrays, None)
    out.agents = agents
    if policy.statistics:
        out.quantiles = np.asarray(policy.quantiles)
        out.statistics = agent_statistics(agent_values(full, previous), policy.quantiles)
    return out


class RecordStream:
    """The records of a run: evaluated as their blocks complete, reduced, written in parts.

    Parameters
    ----------
    loop : ClosedLoop
    policy : RecordPolicy
    run_dir : path
        ``trajectory.parts`` and ``trajectory.npz`` go here.
    n_scenarios, state_size : int
        ``B`` and ``D`` of the states (they size the blocks, :func:`aci.trajectory.block_records`).
    on_block : callable, optional
        ``on_block(full, states, first_record)`` with each block's records of every agent
        (a :class:`Trajectory`) and states (T, B, D) before they are reduced: TensorBoard.
    """

    def __init__(self, loop, policy: RecordPolicy, run_dir: Path, n_scenarios: int, state_size: int,
                 *, on_block=None):
        self.loop, self.policy, self.on_block = loop, policy, on_block
        self.run_dir, self.folder = Path(run_dir), Path(run_dir) / PARTS
        self.n_scenarios, self.state_size = n_scenarios, state_size
        self.size = block_records(n_scenarios, state_size)
        self.n_done = self.n_written = 0
        """Records ``0..n_done-1`` are evaluated, ``0..n_written-1`` on disk."""
        self.pending: list[Trajectory] = []   # reduced, evaluated, not written
        self.initial: Trajectory | None = None  # record 0, every agent (with some agents kept)
        self.tails: dict = {}                  # {end: record end-1 of every agent}: part ends
        self.previous = None                   # (critic, actor) weights at record n_done - 1

    # ------------------------------------------------------------------ start and resume
    def start(self) -> None:
        """A run from t = 0: whatever an earlier run streamed here is removed."""
        self.remove_parts()

    def resume(self, first_record: int, times) -> None:
        """Continue before record ``first_record`` (a checkpoint's, a block boundary): keep the
        parts before it, remove those after (a killed run wrote them after its last checkpoint),
        and take the statistics' carry from the last one. ``ValueError`` where they do not cover
        records ``0..first_record-1`` at ``times``."""
        self._legacy(first_record)
        kept = []
        for a, b, path in part_files(self.folder):
            if a >= first_record:
                path.unlink()
            else:
                kept.append((a, b, path))
        ends = [b for _, b, _ in kept]
        if first_record > 0 and (ends[-1:] != [first_record]
                                 or [a for a, _, _ in kept] != [0, *ends[:-1]]):
            covered = ", ".join(f"{a}..{b - 1}" for a, b, _ in kept) or "none"
            raise ValueError(f"{self.folder} holds records {covered}, not the 0..{first_record - 1} "
                             f"that the checkpoint continues")
        for a, b, path in kept:
            with np.load(path) as data:
                if not np.array_equal(data["times"], np.asarray(times[a:b], dtype=float)):
                    raise ValueError(f"{path} holds records at other times than the checkpoint's")
        if kept:
            last = Trajectory.load(kept[-1][2])
            if self.policy.every_agent:
                self.previous = (last.critic_weights[-1], last.actor_weights[-1])
                self.initial = Trajectory.load(kept[0][2]).rows(0, 1)
            else:
                self.previous = (last.ends.critic_weights[-1], last.ends.actor_weights[-1])
                self.initial = last.ends.rows(0, 1)
        self.n_done = self.n_written = first_record

    def _legacy(self, first_record: int) -> None:
        """A run directory of before the parts (every record in ``trajectory.npz``): its records
        before ``first_record`` become the first part."""
        npz = self.run_dir / "trajectory.npz"
        if first_record == 0 or part_files(self.folder) or not npz.is_file():
            return
        old = Trajectory.load(npz)
        if old.agents is not None or len(old) < first_record:
            return  # not a run of the old format: the coverage check reports it
        self._write_part(old.head(first_record), 0, first_record)

    # ------------------------------------------------------------------ records
    def advance(self, times: list, states: list, *, offset: int = 0, final: bool = False) -> None:
        """Evaluate the complete blocks among the records not evaluated yet (with ``final``,
        every record). ``times`` holds every record's time, ``states[j]`` record ``offset + j``."""
        end = len(times) if final else block_start(len(times), self.n_scenarios, self.state_size)
        if end <= self.n_done:
            return
        start = self.n_done
        t = torch.tensor(times[start:end], dtype=torch.float64)
        y = torch.stack(states[start - offset:end - offset])
        full = Trajectory.from_states(self.loop, t, y, first_record=start)
        if self.on_block is not None:
            self.on_block(full, y, start)
        reduced = reduce(full, self.policy, self.previous)
        self.previous = (full.critic_weights[-1], full.actor_weights[-1])
        if not self.policy.every_agent:
            if start == 0:
                self.initial = full.rows(0, 1)
            # the last record of every block here, and of the range: where a part may end
            for stop in {*range(start - start % self.size + self.size, end + 1, self.size), end}:
                self.tails[stop] = full.rows(stop - 1 - start, stop - start)
            self.tails = {k: v for k, v in self.tails.items() if k >= end - self.size}
        self.pending.append(reduced)
        self.n_done = end

    def flush(self, upto: int) -> None:
        """Write the evaluated records before ``upto`` (a block boundary) as a part."""
        upto = min(upto, self.n_done)
        if upto <= self.n_written:
            return
        held = Trajectory.concatenate(self.pending)
        self._write_part(self._with_ends(held.rows(0, upto - self.n_written), upto), self.n_written, upto)
        rest = held.rows(upto - self.n_written, len(held))
        self.pending = [rest] if len(rest) else []
        self.n_written = upto

    def _with_ends(self, traj: Trajectory, stop: int) -> Trajectory:
        """``traj`` (records up to ``stop - 1``) with every agent's records 0 and ``stop - 1``."""
        if not self.policy.every_agent:
            traj.ends = Trajectory.concatenate([self.initial, self.tails[stop]])
        return traj

    def _write_part(self, traj: Trajectory, start: int, stop: int) -> None:
        self.folder.mkdir(exist_ok=True)
        arrays = traj.arrays()
        atomic_write(part_path(self.folder, start, stop), lambda f: np.savez(f, **arrays), binary=True)

    def consolidate(self) -> Path:
        """``trajectory.npz`` of the parts and every record evaluated since (``advance`` with
        ``final`` first): piece by piece, never the whole in memory."""
        pieces = [p for _, _, p in part_files(self.folder)]
        if self.pending:
            pieces.append(self._with_ends(Trajectory.concatenate(self.pending), self.n_done))
        path = self.run_dir / "trajectory.npz"
        write_consolidated(path, pieces)
        return path

    def remove_parts(self) -> None:
        """Remove ``trajectory.parts`` (a finished run's records are in ``trajectory.npz``)."""
        if self.folder.is_dir():
            shutil.rmtree(self.folder)
