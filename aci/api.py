"""The Python API of a whole run: :func:`run` does what ``python -m aci.train`` does.

    import aci
    result = aci.run("configs/five_agents.yaml", overrides={"solver.duration": 2.0})
    result.trajectory.x          # (T, B, N, n), as in trajectory.npz
    result.summary["agents"]     # as in summary.json
    result.run_dir               # config.yaml, trajectory.npz, summary.json, figures, TensorBoard
    result.controller.policy(x)  # the learnt policies at network states x (..., N, n)

``extend(run_dir, seconds)`` continues a finished run for ``seconds`` more, bitwise as one longer
run (``python -m aci.train --resume DIR --extend SECONDS``); ``run(..., callback=f)`` calls ``f``
at every record (:mod:`aci.callbacks`).

For a run without a run directory, build the experiment and simulate it with the config's
solver: ``aci.build(cfg).simulate()`` (:meth:`aci.experiment.Experiment.simulate`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from os import PathLike
from pathlib import Path
from typing import Any

import torch

from .config import ExperimentConfig, apply_settings, from_dict, load_raw
from .experiment import compile_choice
from .rundir import RunDirectoryError, claim_run_dir, default_run_dir
from .runner import run_experiment
from .threads import check_threads, run_threads
from .trajectory import Trajectory

__all__ = ["RunDirectoryError", "RunResult", "default_run_dir", "extend", "extended_config", "resolve_config", "run"]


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
    """``trajectory.npz``: every record, time first (T, B, N, ...); of the agents the recording
    policy keeps in full (``record.agents``: every agent up to 20), ``first``/``last`` every
    agent's (docs/guide.md#recording)."""

    @property
    def status(self) -> str:
        """``complete``, ``diverged`` or ``interrupted``."""
        return self.summary["status"]

    @cached_property
    def controller(self):
        """The learnt controller of scenario 0 (:class:`aci.controller.Controller`): every
        agent's policy and value at any network state; ``Controller.from_run(run_dir,
        scenario=b)`` for another scenario."""
        from .controller import Controller

        return Controller.from_result(self)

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


def run(config_or_path: ExperimentConfig | Mapping | str | PathLike,
        out_dir: str | PathLike | None = None, overrides: Mapping[str, Any] | None = None, *,
        quiet: bool = True, figures: bool = True, overwrite: bool = False, resume: bool = False,
        stop: Callable[[], bool] | None = None,
        callback: Callable[[Any], Any] | None = None, threads: int | None = None,
        invocation: str | None = None) -> RunResult:
    """Run an experiment and return its :class:`RunResult`; ``python -m aci.train`` calls this.

    Parameters
    ----------
    config_or_path : ExperimentConfig, mapping or path
        A config, raw config data (the YAML file's structure) or a YAML file.
    out_dir : path, optional
        The run directory (default :func:`aci.rundir.default_run_dir`,
        ``runs/<name>__<seed>__<time>``).
    overrides : mapping, optional
        Dotted keys to values, e.g. ``{"solver.duration": 2.0, "agents.2.critic.eta_c": 1.0}``.
    quiet : bool
        No progress bar and no console lines (the default here; the CLI prints them).
    figures : bool
        Write the figures (PNG and TensorBoard).
    overwrite : bool
        Replace a run already in ``out_dir`` (its files are removed first).
    resume : bool
        Continue the interrupted run in ``out_dir`` from its checkpoint (the config must be the
        one it was written with); the result equals the uninterrupted run bitwise.
    stop : callable, optional
        Checked at every record, like Ctrl-C: a true value stops the run with a checkpoint
        (``status == "interrupted"``).
    callback : callable, optional
        ``callback(record)`` at every record (:class:`aci.callbacks.Record`: time, state,
        closed loop); a true value (a string: the reason) ends the run there, ``complete``,
        with ``summary["stopped"] == "callback"`` and ``summary["stop_reason"]``.
        :func:`aci.callbacks.stop_at_consensus` stops once consensus has held for a window.
    threads : int, optional
        The torch thread count during the run (restored after it). Default: ``OMP_NUM_THREADS``
        when set, else the measured rule of :func:`aci.threads.default_threads` (one thread;
        docs/guide.md#threads).
    invocation : str, optional
        What ``summary.json``'s ``provenance`` records as the call (``python -m aci.train``
        passes its command line); default, this call written as Python.

    Raises
    ------
    aci.config.ConfigError
        An invalid config (every independent error at once).
    RunDirectoryError
        ``out_dir`` holds a run and neither ``overwrite`` nor ``resume`` is given.
    aci.checkpoint.CheckpointError
        ``resume`` finds nothing to continue.

    ValueError
        ``threads`` is not a whole number >= 1.

    A diverged run is a result (``status == "diverged"``), not an exception.
    """
    check_threads(threads)
    cfg = resolve_config(config_or_path, overrides)
    if invocation is None:
        invocation = _python_call(config_or_path, out_dir, overrides, resume=resume)
    run_dir = default_run_dir(cfg) if out_dir is None else Path(out_dir)
    if not resume:
        claim_run_dir(run_dir, overwrite=overwrite)
    n_threads, threads_reason = run_threads(threads, len(cfg.agents), compile_choice(cfg)[0])
    previous = torch.get_num_threads()
    torch.set_num_threads(n_threads)
    try:
        summary = run_experiment(cfg, run_dir, quiet=quiet, figures=figures, resume=resume, stop=stop,
                                 callback=callback, invocation=invocation, threads_reason=threads_reason)
    finally:
        torch.set_num_threads(previous)
    return RunResult(cfg, run_dir, summary, Trajectory.load(run_dir / "trajectory.npz"))


def extended_config(run_dir: str | PathLike, seconds: float) -> ExperimentConfig:
    """The config of the run in ``run_dir`` with ``solver.duration`` longer by ``seconds``.

    Raises :class:`aci.checkpoint.CheckpointError` (no run directory, no checkpoint, a diverged
    run, ``seconds`` not positive or not a whole number of ``solver.record_every``) and
    :class:`aci.config.ConfigError` (its ``config.yaml`` does not load).
    """
    import math

    from .checkpoint import CHECKPOINT, Checkpoint, CheckpointError

    run_dir = Path(run_dir)
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not (
            math.isfinite(seconds) and seconds > 0):
        raise CheckpointError(f"--extend {seconds!r}: give a positive number of seconds to add to "
                              f"the run")
    if not (run_dir / "config.yaml").is_file():
        raise CheckpointError(f"{run_dir} is not a run directory (no config.yaml); give the "
                              f"directory that python -m aci.train --out DIR wrote")
    cfg = from_dict(load_raw(run_dir / "config.yaml"))
    checkpoint = Checkpoint.load(run_dir / CHECKPOINT)
    if checkpoint.status == "diverged":
        why = "; ".join(checkpoint.divergence[b] for b in sorted(checkpoint.divergence))
        raise CheckpointError(f"the run in {run_dir} diverged ({why}); extending it would go on "
                              f"from a diverged state. Change the config and start again")
    every = cfg.solver.record_every
    if abs(seconds / every - round(seconds / every)) > 1e-9 * max(1.0, seconds / every):
        raise CheckpointError(f"--extend {seconds:g}: must be a whole number of "
                              f"solver.record_every = {every:g} s")
    return from_dict(apply_settings(cfg.to_dict(), {"solver.duration": cfg.solver.duration + seconds}))


def extend(run_dir: str | PathLike, seconds: float, *, quiet: bool = True, figures: bool = True,
           stop: Callable[[], bool] | None = None,
           callback: Callable[[Any], Any] | None = None, threads: int | None = None) -> RunResult:
    """Continue the run in ``run_dir`` for ``seconds`` more (``python -m aci.train --resume DIR
    --extend SECONDS``): its ``solver.duration`` grows by ``seconds`` (``config.yaml`` is
    rewritten) and it continues from its checkpoint, bitwise as if it had been that long from
    the start (with the same compile choice: ``solver.compile: auto`` may compile the longer
    run). ``trajectory.npz`` and ``summary.json`` then cover the whole run. An interrupted run
    continues to its new duration; a run a callback stopped continues from where it stopped.
    Errors: :func:`extended_config`."""
    cfg = extended_config(run_dir, seconds)
    return run(cfg, run_dir, quiet=quiet, figures=figures, resume=True, stop=stop,
               callback=callback, threads=threads)


def _python_call(config_or_path, out_dir, overrides, *, resume: bool) -> str:
    """``aci.run(...)`` as called, for the provenance record: a config object or raw data is
    named by its kind (its content is ``config.yaml``, and ``config_sha256`` its hash)."""
    if isinstance(config_or_path, ExperimentConfig):
        source = "<ExperimentConfig>"
    elif isinstance(config_or_path, Mapping):
        source = "<dict>"
    else:
        source = repr(str(config_or_path))
    args = [source]
    if out_dir is not None:
        args.append(f"out_dir={str(out_dir)!r}")
    if overrides:
        args.append(f"overrides={dict(overrides)!r}")
    if resume:
        args.append("resume=True")
    return f"aci.run({', '.join(args)})"
