"""The recorded trajectory of a run, the quantities derived from it, and the run's summary.

Derived quantities (controls, Bellman errors, identifier errors) are recomputed from the saved
states with :meth:`ClosedLoop.evaluate`, vectorised over time, so the right-hand side never logs.

The states are evaluated in blocks of :func:`block_records` records that start at multiples of
it, counted from record 0: record ``k``'s row is always evaluated together with the same other
rows, however the run was cut into parts. So a run interrupted and resumed writes the same
``trajectory.npz`` bitwise as one that was not, while the checkpoint holds only the states of the
block it stopped in (:mod:`aci.checkpoint`); ``trajectory.npz`` holds the records before it.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

BLOCK_RECORDS = 50
"""Records per evaluation block (fewer for large batches, see :func:`block_records`). A resumed
run re-evaluates the block it stopped in, so the checkpoint holds at most this many states."""
MAX_ROWS = 4096
"""Rows (records x scenarios) per call of :meth:`ClosedLoop.evaluate`: bounds its memory."""


def block_records(n_scenarios: int) -> int:
    """Records per evaluation block for a batch of ``n_scenarios``: ``BLOCK_RECORDS``, or fewer
    so that a block's rows stay within ``MAX_ROWS``."""
    return max(1, min(BLOCK_RECORDS, MAX_ROWS // max(n_scenarios, 1)))


def block_start(record: int, n_scenarios: int) -> int:
    """The first record of the evaluation block that holds ``record``."""
    size = block_records(n_scenarios)
    return record // size * size


@dataclass
class Trajectory:
    """Arrays of a run, time first: ``times`` (T,), everything else (T, B, N, ...).

    Weights are trimmed to each agent's basis size when read through :meth:`critic_weights_of`.
    ``theta_hat`` and ``parameter_error`` exist (else ``None``) only with the concurrent
    identifier (docs/method.md#extrapolation), ``parameter_error`` only where the dynamics know ``theta*``.
    """

    times: np.ndarray
    x: np.ndarray                 # (T, B, N, n)
    error: np.ndarray             # e (T, B, N, n)
    policy: np.ndarray            # u without probe (T, B, N, m)
    applied_input: np.ndarray     # u + probe (T, B, N, m)
    critic_weights: np.ndarray    # (T, B, N, M), zero-padded
    actor_weights: np.ndarray     # (T, B, N, M)
    critic_gain_trace: np.ndarray  # trace(gamma_i) (T, B, N)
    bellman_error: np.ndarray     # delta (T, B, N)
    identifier_error: np.ndarray  # ||x - xhat|| (T, B, N), zero for the exact identifier
    cost: np.ndarray              # integral of r_i (T, B, N)
    n_basis: list                 # M_i per agent
    theta_hat: np.ndarray | None = None        # concurrent identifier's estimate (T, B, N, p)
    parameter_error: np.ndarray | None = None  # ||theta_hat - theta*|| (T, B, N), truth known

    @classmethod
    def from_states(cls, loop, times: torch.Tensor, states: torch.Tensor, *,
                    first_record: int = 0) -> Trajectory:
        """Recompute every derived quantity at the recorded ``states`` (T, B, D).

        ``states[j]`` is record ``first_record + j``; the rows are evaluated in the blocks of
        :func:`block_start`, so that the result for a record does not depend on where the given
        range starts or ends, only on the blocks it covers.
        """
        T, B, D = states.shape
        size = block_records(B)
        # Block boundaries relative to the given range: multiples of size counted from record 0.
        cuts = sorted({0, T, *range(block_start(first_record, B) + size - first_record, T, size)})
        pieces = []
        with torch.no_grad():
            for a, b in zip(cuts[:-1], cuts[1:], strict=True):
                flat = states[a:b].reshape((b - a) * B, D)
                t_flat = times[a:b].to(states.dtype).repeat_interleave(B)
                for start in range(0, flat.shape[0], MAX_ROWS):  # only when B > MAX_ROWS
                    sl = slice(start, start + MAX_ROWS)
                    pieces.append(_derived(loop, t_flat[sl], flat[sl]))
        arrays = {k: torch.cat([pc[k] for pc in pieces]).cpu().numpy() for k in pieces[0]}
        arrays = {k: v.reshape(T, B, *v.shape[1:]) for k, v in arrays.items()}
        return cls(times=times.cpu().numpy(), n_basis=list(loop.critic.basis.n_basis_per_agent),
                   **arrays)

    @classmethod
    def concatenate(cls, parts: list[Trajectory]) -> Trajectory:
        """Consecutive parts of one run, in time order."""
        first = parts[0]
        arrays = {f.name: np.concatenate([getattr(p, f.name) for p in parts])
                  for f in fields(cls) if f.name != "n_basis" and getattr(first, f.name) is not None}
        return cls(n_basis=list(first.n_basis), **arrays)

    def head(self, n_records: int) -> Trajectory:
        """The first ``n_records`` records."""
        arrays = {f.name: getattr(self, f.name)[:n_records] for f in fields(self)
                  if f.name != "n_basis" and getattr(self, f.name) is not None}
        return type(self)(n_basis=list(self.n_basis), **arrays)

    def __len__(self) -> int:
        return len(self.times)

    def critic_weights_of(self, agent: int, scenario: int = 0) -> np.ndarray:
        """Agent ``agent``'s (0-based) critic weights over time, (T, M_i)."""
        return self.critic_weights[:, scenario, agent, : self.n_basis[agent]]

    def save(self, path: Path) -> None:
        arrays = {k: getattr(self, k) for k in self.__dataclass_fields__
                  if k != "n_basis" and getattr(self, k) is not None}
        arrays["n_basis"] = np.asarray(self.n_basis)
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays), binary=True)

    @classmethod
    def load(cls, path: Path) -> Trajectory:
        with np.load(path) as data:
            kwargs = {k: data[k] for k in data.files}
        kwargs["n_basis"] = [int(m) for m in kwargs["n_basis"]]
        return cls(**kwargs)


def _derived(loop, t: torch.Tensor, y: torch.Tensor) -> dict:
    """The recorded quantities at rows ``y`` (R, D), times ``t`` (R,)."""
    ev = loop.evaluate(t, y)
    p = ev.parts
    xt = (p["x"] - p["xhat"]).norm(dim=-1) if "xhat" in p else torch.zeros_like(p["cost"])
    out = dict(x=p["x"], error=ev.error, policy=ev.policy, applied_input=ev.applied_input,
               critic_weights=p["critic_weights"], actor_weights=p["actor_weights"],
               critic_gain_trace=loop.critic_gain_trace(p),
               bellman_error=ev.bellman_error, identifier_error=xt, cost=p["cost"])
    if "theta_hat" in p:  # the concurrent identifier (docs/method.md#extrapolation)
        out["theta_hat"] = p["theta_hat"]
        truth = true_parameters(loop)
        if truth is not None:
            out["parameter_error"] = (p["theta_hat"] - truth.to(p["theta_hat"])).norm(dim=-1)
    return out


def true_parameters(loop) -> torch.Tensor | None:
    """``theta*`` (p,) or (N, p) of the loop's dynamics, or ``None`` where they do not know it."""
    try:
        return loop.dynamics.true_parameters()
    except NotImplementedError:
        return None


class Recording:
    """The derived records of a run so far, evaluated block by block as the records arrive.

    Parameters
    ----------
    loop : ClosedLoop
    n_scenarios : int
        ``B``.
    done : Trajectory, optional
        The records already evaluated (a resumed run: ``trajectory.npz`` up to the checkpoint's
        first state); its length must be a block boundary.
    """

    def __init__(self, loop, n_scenarios: int, *, done: Trajectory | None = None):
        self.loop, self.n_scenarios = loop, n_scenarios
        self.parts: list[Trajectory] = [] if done is None or len(done) == 0 else [done]
        self.n_done = 0 if done is None else len(done)
        if self.n_done != block_start(self.n_done, n_scenarios):
            raise ValueError(f"{self.n_done} evaluated records is not a block boundary")

    def advance(self, times: list, states: list, *, offset: int = 0, final: bool = False) -> None:
        """Evaluate the complete blocks among the records not evaluated yet (with ``final``,
        every record). ``times`` holds every record's time, ``states[j]`` record ``offset + j``."""
        end = len(times) if final else block_start(len(times), self.n_scenarios)
        if end <= self.n_done:
            return
        t = torch.tensor(times[self.n_done:end], dtype=torch.float64)
        y = torch.stack(states[self.n_done - offset:end - offset])
        self.parts.append(Trajectory.from_states(self.loop, t, y, first_record=self.n_done))
        self.n_done = end

    def trajectory(self) -> Trajectory:
        """The records evaluated so far."""
        return Trajectory.concatenate(self.parts)


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def atomic_write(path: Path, write, *, binary: bool = False) -> None:
    """Write through a temporary file in the same folder and rename: never a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates the file for its owner only; give it the mode open() would have.
        os.chmod(tmp, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def failed_agents(final_x: np.ndarray, tolerance: float) -> list[int]:
    """The agents (1-based) whose ``||x_i(T)||`` is not below ``tolerance`` (NaN counts as failed);
    ``final_x`` (N, n)."""
    norms = np.linalg.norm(final_x, axis=-1)
    return [i + 1 for i in range(len(norms)) if not norms[i] < tolerance]


def summarize(traj: Trajectory, *, wall_time_s: float, n_steps: int, step_size: float,
              method: str, scenario: int = 0, consensus_tolerance: float | None = None,
              scenario_diverged: bool = False, **extra) -> dict:
    """The ``summary.json`` of a run (format in docs/guide.md#run-directory).

    With ``consensus_tolerance``, it holds ``consensus`` (``scenario`` never diverged, flagged by
    ``scenario_diverged``, and every ``||x_i(T)|| < consensus_tolerance``) and ``failed_agents``
    (:func:`failed_agents`).
    """
    agents = []
    for i, m in enumerate(traj.n_basis):
        agent = {
            "agent": i + 1,
            "critic_weights": traj.critic_weights[-1, scenario, i, :m].tolist(),
            "actor_weights": traj.actor_weights[-1, scenario, i, :m].tolist(),
            "final_state": traj.x[-1, scenario, i].tolist(),
            "final_state_norm": float(np.linalg.norm(traj.x[-1, scenario, i])),
            "cost": float(traj.cost[-1, scenario, i]),
        }
        if traj.theta_hat is not None:
            agent["theta_hat"] = traj.theta_hat[-1, scenario, i].tolist()
        if traj.parameter_error is not None:
            agent["parameter_error"] = float(traj.parameter_error[-1, scenario, i])
        agents.append(agent)
    verdict = {}
    if consensus_tolerance is not None:
        failed = failed_agents(traj.x[-1, scenario], consensus_tolerance)
        verdict = {"consensus": not scenario_diverged and not failed, "failed_agents": failed}
    return {"agents": agents, **verdict, "wall_time_s": wall_time_s, "n_steps": n_steps,
            "step_size": step_size, "method": method, "duration": float(traj.times[-1]),
            **extra}


def _stats(values: np.ndarray) -> dict | None:
    """Mean, standard deviation (population), min and max over axis 0; None for no values."""
    if len(values) == 0:
        return None
    as_list = (lambda a: a.tolist()) if values.ndim > 1 else float  # noqa: E731
    return {"mean": as_list(values.mean(0)), "std": as_list(values.std(0)),
            "min": as_list(values.min(0)), "max": as_list(values.max(0))}


def consensus_mask(traj: Trajectory, diverged_at: np.ndarray, tolerance: float) -> np.ndarray:
    """(B,) bool: never diverged and every ``||x_i(T)|| < tolerance``."""
    norms = np.linalg.norm(traj.x[-1], axis=-1)  # (B, N)
    return ~np.isfinite(diverged_at) & (norms < tolerance).all(axis=1)


def scenario_statistics(traj: Trajectory, diverged_at, *, tolerance: float, seeds) -> dict:
    """Statistics across a batch's scenarios, the ``scenarios`` entry of ``summary.json``.

    Fractions count all ``B`` scenarios; the weight, state and cost statistics are over the
    scenarios that did not diverge (a diverged scenario's frozen last state says nothing about
    where learning goes), ``None`` where every scenario diverged.
    """
    diverged_at = np.asarray(diverged_at, dtype=float)
    diverged = np.isfinite(diverged_at)
    consensus = consensus_mask(traj, diverged_at, tolerance)
    kept = ~diverged
    norms = np.linalg.norm(traj.x[-1], axis=-1)  # (B, N)
    per_agent = []
    for i, m in enumerate(traj.n_basis):
        per_agent.append({
            "agent": i + 1,
            "consensus_fraction": float(((norms[:, i] < tolerance) & kept).mean()),
            "final_state_norm": _stats(norms[kept, i]),
            "critic_weights": _stats(traj.critic_weights[-1, kept, i, :m]),
            "actor_weights": _stats(traj.actor_weights[-1, kept, i, :m]),
            "cost": _stats(traj.cost[-1, kept, i]),
        })
    per_scenario = [{"scenario": b, "identifier_seed": int(seeds[b]),
                     "x0": traj.x[0, b].tolist(), "diverged": bool(diverged[b]),
                     "diverged_at": float(diverged_at[b]) if diverged[b] else None,
                     "consensus": bool(consensus[b]),
                     "failed_agents": failed_agents(traj.x[-1, b], tolerance),
                     "max_final_state_norm": float(norms[b].max())}
                    for b in range(len(diverged_at))]
    return {"count": len(diverged_at), "consensus_tolerance": tolerance,
            "consensus_fraction": float(consensus.mean()), "diverged_fraction": float(diverged.mean()),
            "agents": per_agent, "per_scenario": per_scenario}


def write_json(path: Path, data: dict) -> None:
    atomic_write(path, lambda f: json.dump(data, f, indent=2))
