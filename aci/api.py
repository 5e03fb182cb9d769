"""The Python API of a whole run: :func:`run` does what ``python -m aci.train`` does.

    import aci
    result = aci.run("configs/five_agents.yaml", overrides={"solver.duration": 2.0})
    result.trajectory.x          # (T, B, N, n), as in trajectory.npz
    result.summary["agents"]     # as in summary.json
    result.run_dir               # config.yaml, trajectory.npz, summary.json, figures, TensorBoard

For a run without a run directory, build the experiment and simulate it with the config's
solver: ``aci.build(cfg).simulate()`` (:meth:`aci.experiment.Experiment.simulate`).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

from .config import ExperimentConfig, apply_settings, from_dict, load_raw
from .trajectory import Trajectory


@dataclass(frozen=True)
class RunResult:
    """What a run leaves: its config, run directory, summary and trajectory."""

    config: ExperimentConfig
    """The resolved config (also ``run_dir / "config.yaml"``)."""
    run_dir: Path
    """The run directory."""
    summary: dict
    """``summary.json``: per agent the final weights, state and cost; status, wall time."""
    trajectory: Trajectory
    """``trajectory.npz``: every record, time first (T, B, N, ...)."""

    @property
    def status(self) -> str:
        """``complete``, ``diverged`` or ``interrupted``."""
        return self.summary["status"]

    def consensus(self, tolerance: float | None = None) -> list[bool]:
        """Per agent, whether ``||x_i(T)|| < tolerance`` (default ``scenarios.consensus_tolerance``)
        in scenario 0."""
        tol = self.config.scenarios.consensus_tolerance if tolerance is None else tolerance
        return [a["final_state_norm"] < tol for a in self.summary["agents"]]


def resolve_config(config_or_path: ExperimentConfig | Mapping | str | PathLike,
                   overrides: Mapping[str, Any] | None = None) -> ExperimentConfig:
    """A validated config from a config, raw data (as a YAML file holds) or a YAML path, with
    ``overrides`` (dotted keys to Python values, like ``--set``) applied first."""
    overrides = dict(overrides or {})
    if isinstance(config_or_path, ExperimentConfig):
        if not overrides:
            return config_or_path
        data = config_or_path.to_dict()
    elif isinstance(config_or_path, Mapping):
        data = dict(config_or_path)
    else:
        data = load_raw(config_or_path)
    return from_dict(apply_settings(data, overrides))


def default_run_dir(cfg: ExperimentConfig, root: str | PathLike = "runs") -> Path:
    """``runs/<name>__<seed>__<time>``, the CLI's default."""
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{cfg.name}__{cfg.seed}__{stamp}"


class RunDirectoryError(FileExistsError):
    """A run directory that already holds a run, given without ``overwrite``."""


RUN_FILES = ("config.yaml", "trajectory.npz", "summary.json", "checkpoint.pt")
"""The files that make a directory a run directory (with the TensorBoard event files)."""


def earlier_run_files(run_dir: str | PathLike) -> list[Path]:
    """The files an earlier run left in ``run_dir``: :data:`RUN_FILES`, TensorBoard event
    files and (only where one of those is there) the figures, ``*.png``. Empty for a missing or
    empty directory, or one of other files."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = [run_dir / name for name in RUN_FILES if (run_dir / name).is_file()]
    found += sorted(run_dir.glob("events.out.tfevents.*"))
    return found + sorted(run_dir.glob("*.png")) if found else []


def claim_run_dir(run_dir: str | PathLike, *, overwrite: bool = False,
                  keep_config: bool = False) -> None:
    """Make ``run_dir`` ready for a run from t = 0.

    A directory that holds an earlier run (:func:`earlier_run_files`) raises
    :class:`RunDirectoryError` unless ``overwrite``; with it, that run's files are removed
    first, so that its TensorBoard event file does not show beside the new one as one run.
    ``keep_config`` keeps its ``config.yaml`` (a run restarted from t = 0 with its own config).
    """
    found = earlier_run_files(run_dir)
    if found and not overwrite:
        names = ", ".join(p.name for p in found[:4]) + (", ..." if len(found) > 4 else "")
        raise RunDirectoryError(
            f"{str(run_dir)!r} already holds a run ({names}); writing into it would mix the two. "
            f"Give another directory, or replace that run with --overwrite (aci.run: "
            f"overwrite=True), or continue it with python -m aci.train --resume {run_dir}")
    for path in found:
        if not (keep_config and path.name == "config.yaml"):
            path.unlink()


def run(config_or_path: ExperimentConfig | Mapping | str | PathLike,
        out_dir: str | PathLike | None = None, overrides: Mapping[str, Any] | None = None, *,
        quiet: bool = True, figures: bool = True, overwrite: bool = False) -> RunResult:
    """Run an experiment as ``python -m aci.train`` does and return its :class:`RunResult`.

    Parameters
    ----------
    config_or_path : ExperimentConfig, mapping or path
        A config, raw config data (the YAML file's structure) or a YAML file.
    out_dir : path, optional
        The run directory (default ``runs/<name>__<seed>__<time>``).
    overrides : mapping, optional
        Dotted keys to values, e.g. ``{"solver.duration": 2.0, "agents.2.critic.eta_c": 1.0}``.
    quiet : bool
        No progress bar and no console lines (the default here; the CLI prints them).
    figures : bool
        Write the figures (PNG and TensorBoard).
    overwrite : bool
        Replace a run already in ``out_dir`` (its files are removed first).

    Raises :class:`aci.config.ConfigError` (every independent error at once) for an invalid
    config, and :class:`RunDirectoryError` when ``out_dir`` holds a run and ``overwrite`` is
    not given. A diverged run is a result (``status == "diverged"``), not an exception.
    """
    from .train import run as train_run

    cfg = resolve_config(config_or_path, overrides)
    run_dir = default_run_dir(cfg) if out_dir is None else Path(out_dir)
    claim_run_dir(run_dir, overwrite=overwrite)
    summary = train_run(cfg, run_dir, quiet=quiet, figures=figures)
    return RunResult(cfg, run_dir, summary, Trajectory.load(run_dir / "trajectory.npz"))
