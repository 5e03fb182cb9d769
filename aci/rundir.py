"""The run directory: its default name and the claim on it before a run writes there.

The one place that names a run directory (``runs/<name>__<seed>__<time>``); :func:`aci.run` and
``python -m aci.train`` both take it from here.
"""

from __future__ import annotations

import datetime as dt
from os import PathLike
from pathlib import Path


def default_run_dir(cfg, root: str | PathLike = "runs") -> Path:
    """``runs/<name>__<seed>__<time>`` of the config ``cfg`` (its ``name`` and ``seed``): the
    default of :func:`aci.run` and of ``python -m aci.train``."""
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


FINISHED_RUN_FILES = ("config.yaml", "summary.json", "trajectory.npz")
"""What a finished run leaves in its directory for the readers of its results."""


def finished_run_summary(run_dir: Path, error: type[Exception], *, not_a_directory: str,
                         diverged: str, require_complete: bool = False) -> dict:
    """The ``summary.json`` of the finished run in ``run_dir``, or ``error`` saying why not.

    The one check of a run directory by those that read a learnt controller out of it
    (:mod:`aci.controller`, :mod:`aci.gauge`): a directory, :data:`FINISHED_RUN_FILES` there,
    not diverged and, with ``require_complete``, finished (status ``complete``). Each caller words
    what a missing directory (``not_a_directory``, after ``run_dir``) and a divergence
    (``diverged``, after the reason) mean to its user.
    """
    if not run_dir.is_dir():
        raise error(f"{run_dir} {not_a_directory}")
    missing = [f for f in FINISHED_RUN_FILES if not (run_dir / f).is_file()]
    if missing:
        raise error(f"{run_dir} holds no finished run (missing {', '.join(missing)}); "
                    f"finish it first (python -m aci.train --resume {run_dir})")
    import json

    summary = json.loads((run_dir / "summary.json").read_text())
    status = summary.get("status")
    if status == "diverged":
        why = "; ".join(summary.get("divergence") or []) or "see its summary.json"
        raise error(f"the run in {run_dir} diverged ({why}); {diverged}")
    if require_complete and status != "complete":
        raise error(f"the run in {run_dir} is not finished (status {status!r}); finish it "
                    f"first (python -m aci.train --resume {run_dir})")
    return summary
