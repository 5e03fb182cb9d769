"""Command line: ``python -m aci.plot RUN_DIR [--out DIR]``.

Regenerates every figure of a run from its saved ``trajectory.npz``; the graph is rebuilt from
the run's ``config.yaml``. Works on finished, diverged and interrupted runs alike.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import ConfigError, load_config
from .graph import Graph


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m aci.plot", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of python -m aci.train")
    p.add_argument("--out", help="where to write the PNGs (default: RUN_DIR)")
    p.add_argument("--scenario", type=int, default=0, help="scenario of a batch (default 0)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    run_dir = Path(args.run_dir)
    trajectory = run_dir / "trajectory.npz"
    if not trajectory.is_file():
        print(f"aci.plot: {trajectory} does not exist; is {run_dir} a run directory?",
              file=sys.stderr)
        return 2
    try:
        cfg = load_config(run_dir / "config.yaml")
    except ConfigError as err:
        print(f"aci.plot: {err}", file=sys.stderr)
        return 2
    from .figures import save_figures
    from .trajectory import Trajectory

    traj = Trajectory.load(trajectory)
    out = Path(args.out) if args.out else run_dir
    out.mkdir(parents=True, exist_ok=True)
    for path in save_figures(traj, Graph(cfg.graph.adjacency, cfg.graph.pinning), out,
                             scenario=args.scenario):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
