"""Command line: ``python -m aci.plot RUN_DIR [--out DIR]``.

Regenerates every figure of a run from its saved ``trajectory.npz`` (or, for a run killed before
writing it, the records it streamed to ``trajectory.parts``); the graph is rebuilt from the run's
``config.yaml``. Works on finished, diverged and interrupted runs alike.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from .config import ConfigError, load_config
from .graph import Graph


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m aci.plot", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of python -m aci.train")
    p.add_argument("--out", help="where to write the PNGs (default: RUN_DIR)")
    p.add_argument("--scenario", type=int, default=0, help="scenario of a batch (default 0)")
    return p.parse_args(argv)


def _diverged_at(run_dir: Path, B: int):
    """(B,) divergence times (NaN: never diverged), from ``checkpoint.pt`` or ``summary.json``.

    A run interrupted before either was written reads as not diverged, with a warning: the
    figures would then count frozen diverged scenarios as if they had run on.
    """
    from .checkpoint import CHECKPOINT, Checkpoint, CheckpointError

    try:
        return Checkpoint.load(run_dir / CHECKPOINT).diverged_at.numpy()
    except CheckpointError:
        pass
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        if B == 1:
            return np.array([summary["duration"] if summary["diverged"] else math.nan])
        per_scenario = summary["scenarios"]["per_scenario"]
    except (OSError, ValueError, KeyError) as err:
        print(f"aci.plot: warning: no divergence times in {run_dir} ({err}); the figures treat "
              f"every scenario as not diverged", file=sys.stderr)
        return np.full(B, np.nan)
    return np.array([math.nan if s["diverged_at"] is None else s["diverged_at"]
                     for s in per_scenario])


def main(argv=None) -> int:
    args = parse_args(argv)
    run_dir = Path(args.run_dir)
    trajectory = run_dir / "trajectory.npz"
    # a killed run (no trajectory.npz yet) has streamed its records to trajectory.parts
    if not trajectory.is_file() and not (run_dir / "trajectory.parts").is_dir():
        print(f"aci.plot: {trajectory} does not exist; is {run_dir} a run directory?",
              file=sys.stderr)
        return 2
    try:
        cfg = load_config(run_dir / "config.yaml")
    except ConfigError as err:
        print(f"aci.plot: {err}", file=sys.stderr)
        return 2
    from .figures import figure_options
    from .figures_large import save_run_figures
    from .trajectory import Trajectory

    traj = Trajectory.load(trajectory)
    B = traj.x.shape[1]
    if not 0 <= args.scenario < B:
        print(f"aci.plot: --scenario {args.scenario}: the run has scenarios 0..{B - 1}",
              file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else run_dir
    out.mkdir(parents=True, exist_ok=True)
    graph = Graph.from_config(cfg)
    for path in save_run_figures(traj, graph, out, scenario=args.scenario,
                             diverged_at=_diverged_at(run_dir, B), **figure_options(cfg, graph)):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
