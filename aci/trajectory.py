"""The recorded trajectory of a run, the quantities derived from it, and the run's summary.

Derived quantities (controls, Bellman errors, identifier errors) are recomputed from the saved
states with :meth:`ClosedLoop.evaluate`, vectorised over time, so the right-hand side never logs.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass
class Trajectory:
    """Arrays of a run, time first: ``times`` (T,), everything else (T, B, N, ...).

    Weights are trimmed to each agent's basis size when read through :meth:`critic_weights_of`.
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

    @classmethod
    def from_states(cls, loop, times: torch.Tensor, states: torch.Tensor, *,
                    max_rows: int = 4096) -> Trajectory:
        """Recompute every derived quantity at the recorded ``states`` (T, B, D)."""
        T, B, D = states.shape
        flat = states.reshape(T * B, D)
        t_flat = times.to(states.dtype).repeat_interleave(B)
        pieces = []
        with torch.no_grad():
            for start in range(0, T * B, max_rows):
                sl = slice(start, start + max_rows)
                ev = loop.evaluate(t_flat[sl], flat[sl])
                p = ev.parts
                xt = (p["x"] - p["xhat"]).norm(dim=-1) if "xhat" in p else torch.zeros_like(p["cost"])
                pieces.append(dict(
                    x=p["x"], error=ev.error, policy=ev.policy, applied_input=ev.applied_input,
                    critic_weights=p["critic_weights"], actor_weights=p["actor_weights"],
                    critic_gain_trace=torch.diagonal(p["critic_gain"], dim1=-2, dim2=-1).sum(-1),
                    bellman_error=ev.bellman_error, identifier_error=xt, cost=p["cost"]))
        arrays = {k: torch.cat([pc[k] for pc in pieces]).cpu().numpy() for k in pieces[0]}
        arrays = {k: v.reshape(T, B, *v.shape[1:]) for k, v in arrays.items()}
        return cls(times=times.cpu().numpy(), n_basis=list(loop.critic.basis.n_basis_per_agent),
                   **arrays)

    def critic_weights_of(self, agent: int, scenario: int = 0) -> np.ndarray:
        """Agent ``agent``'s (0-based) critic weights over time, (T, M_i)."""
        return self.critic_weights[:, scenario, agent, : self.n_basis[agent]]

    def save(self, path: Path) -> None:
        arrays = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "n_basis"}
        arrays["n_basis"] = np.asarray(self.n_basis)
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays), binary=True)

    @classmethod
    def load(cls, path: Path) -> Trajectory:
        with np.load(path) as data:
            kwargs = {k: data[k] for k in data.files}
        kwargs["n_basis"] = [int(m) for m in kwargs["n_basis"]]
        return cls(**kwargs)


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


def summarize(traj: Trajectory, *, wall_time_s: float, n_steps: int, step_size: float,
              method: str, scenario: int = 0, **extra) -> dict:
    """The ``summary.json`` of a run (format documented in the README)."""
    agents = []
    for i, m in enumerate(traj.n_basis):
        agents.append({
            "agent": i + 1,
            "critic_weights": traj.critic_weights[-1, scenario, i, :m].tolist(),
            "actor_weights": traj.actor_weights[-1, scenario, i, :m].tolist(),
            "final_state": traj.x[-1, scenario, i].tolist(),
            "final_state_norm": float(np.linalg.norm(traj.x[-1, scenario, i])),
            "cost": float(traj.cost[-1, scenario, i]),
        })
    return {"agents": agents, "wall_time_s": wall_time_s, "n_steps": n_steps,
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
                     "max_final_state_norm": float(norms[b].max())}
                    for b in range(len(diverged_at))]
    return {"count": len(diverged_at), "consensus_tolerance": tolerance,
            "consensus_fraction": float(consensus.mean()), "diverged_fraction": float(diverged.mean()),
            "agents": per_agent, "per_scenario": per_scenario}


def write_json(path: Path, data: dict) -> None:
    atomic_write(path, lambda f: json.dump(data, f, indent=2))
