"""Helpers shared by the experiment scripts: run a config, tabulate per-agent outcomes."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from aci.config import load_config
from aci.experiment import build, compile_choice
from aci.solver import run_simulation
from aci.trajectory import Trajectory

W_STAR = np.array([0.5, 1.0, 0.0])
CONSENSUS_TOL = 0.01


def run_config(cfg, *, batch_x0=None, seeds=None):
    """Simulate ``cfg`` (optionally a batch of scenarios); returns (trajectory, result, wall s)."""
    ex = build(cfg, batch_x0=batch_x0, seeds=seeds)
    s = cfg.solver
    start = time.perf_counter()
    result = run_simulation(ex.loop, ex.initial_state, duration=s.duration, method=s.method,
                            step_size=s.step_size, record_every=s.record_every, chunk=s.chunk,
                            compile=compile_choice(cfg)[0], divergence_bound=s.divergence_bound,
                            startup_duration=s.startup_duration,
                            startup_substeps=s.startup_substeps,
                            stop_when_all_diverged=True)
    wall = time.perf_counter() - start
    return Trajectory.from_states(ex.loop, result.times, result.states), result, wall


def agent_outcomes(traj, result, scenario=0):
    """Per agent: final ||x_i||, ||Wc_i||, whether it reached ||x_i|| < 0.01 without diverging."""
    diverged = bool(np.isfinite(result.diverged_at[scenario].item()))
    rows = []
    for i in range(len(traj.n_basis)):
        x_norm = float(np.linalg.norm(traj.x[-1, scenario, i]))
        w = traj.critic_weights_of(i, scenario)[-1]
        rows.append({"agent": i + 1, "final_state_norm": x_norm,
                     "critic_weight_norm": float(np.linalg.norm(w)),
                     "critic_weights": w.tolist(),
                     "converged": (not diverged) and x_norm < CONSENSUS_TOL})
    return rows, diverged


def load(path, overrides=()):
    return load_config(path, list(overrides))


def write(path: Path, text: str, data=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    if data is not None:
        path.with_suffix(".json").write_text(json.dumps(data, indent=2))


def time_to_consensus(traj: Trajectory, tolerance: float = CONSENSUS_TOL) -> np.ndarray:
    """(B,) the first record time after which max_i ||x_i|| stays below ``tolerance`` (inf: never)."""
    worst = np.linalg.norm(traj.x, axis=-1).max(axis=-1)  # (T, B)
    out = np.full(worst.shape[1], np.inf)
    for b in range(worst.shape[1]):
        above = np.flatnonzero(~(worst[:, b] < tolerance))
        if len(above) == 0:
            out[b] = traj.times[0]
        elif above[-1] + 1 < len(traj.times):
            out[b] = traj.times[above[-1] + 1]
    return out
