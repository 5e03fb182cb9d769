"""What made a run: versions, platform, the call and a hash of the resolved config.

:func:`provenance` is written under ``provenance`` in ``summary.json`` and as the TensorBoard
text ``run/provenance``. Like ``wall_time_s`` it describes the machine and the call, not the
result: two runs of one config on two machines, or one run resumed, agree in every other field
bit for bit and may differ here (:data:`NOT_REPRODUCED` names both keys).
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
import sys
from pathlib import Path

NOT_REPRODUCED = ("wall_time_s", "provenance")
"""The keys of ``summary.json`` that describe the machine and the call rather than the run's
numbers: a comparison of two runs' summaries leaves them out."""


def aci_version() -> str:
    """The installed distribution's version (``pyproject.toml``), or ``unknown`` when aci runs
    from a source tree that was never installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("aci")
    except PackageNotFoundError:
        return "unknown"


def git_commit(where: Path | None = None) -> dict | None:
    """``{"commit": sha, "dirty": bool}`` of the git work tree whose top holds the package
    directory ``where`` (default: aci's), or ``None`` when there is none (an installed wheel, or
    a site-packages that merely lies inside some other repository) or git is missing. ``dirty``:
    tracked files differ from the commit, so the commit alone does not reproduce the code."""
    where = Path(__file__).resolve().parent if where is None else Path(where)
    try:
        def git(*args):
            return subprocess.run(["git", "-C", str(where), *args], capture_output=True, text=True,
                                  timeout=10, check=True).stdout.strip()

        if Path(git("rev-parse", "--show-toplevel")).resolve() != where.resolve().parent:
            return None
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def config_hash(cfg) -> str:
    """SHA-256 of the resolved config as ``config.yaml`` holds it (:meth:`ExperimentConfig.to_yaml`):
    equal hashes, equal configs."""
    return hashlib.sha256(cfg.to_yaml().encode()).hexdigest()


def provenance(cfg, invocation: str, *, resumed: bool = False) -> dict:
    """The provenance record of a run of ``cfg`` started by ``invocation`` (the command line, or
    the Python call); ``resumed``: this process continued the run from its checkpoint."""
    import numpy
    import torch

    git = git_commit()
    return {
        "aci_version": aci_version(),
        "git_commit": None if git is None else git["commit"],
        "git_dirty": None if git is None else git["dirty"],
        "torch_version": torch.__version__,
        "numpy_version": numpy.__version__,
        "python_version": platform.python_version(),
        "platform": platform.platform(),
        "torch_threads": torch.get_num_threads(),
        "invocation": invocation,
        "resumed": resumed,
        "config_sha256": config_hash(cfg),
    }


def command_line(argv: list[str] | None = None) -> str:
    """The shell command of ``python -m aci.train`` with ``argv`` (default ``sys.argv[1:]``)."""
    import shlex

    return shlex.join(["python", "-m", "aci.train", *(sys.argv[1:] if argv is None else argv)])


def markdown(record: dict) -> str:
    """The record as a two-column Markdown table (TensorBoard's text panel renders Markdown)."""
    rows = [f"| {key} | `{value}` |" for key, value in record.items()]
    return "\n".join(["| | |", "|---|---|", *rows])
