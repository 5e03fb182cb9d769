"""The issue's six-agent graph (configs/six_agents_extended.yaml): lasting consensus per start.

Usage::

    python experiments/six_agents.py --out runs/six_agents                  # 11 starts, one process each
    python experiments/six_agents.py --out runs/six_agents --starts 0 3 --set extrapolation.stability_gate=false

Start 0 is the configured one with agent 6 at configs/six_agents.yaml's ``x0 = [1.5, 0.5]`` (the
issue's public example); start ``b >= 1`` is row ``b`` of ``scenarios.count = 11`` with
``scenarios.seed = 1``, ``uniform``, ``spread = 3`` (every ``x_i(0)`` uniform in ``[-3, 3]^2``).
Each start runs as its own single-scenario process, one after the other: a batch keeps every
record's ``M x M`` critic gain of every scenario (``M = 78`` here), and 11 scenarios at once were
killed for memory at 23.9 GB. A single scenario draws its points with scenario index 0, so a
start's points differ from those of the same row in a batch. RK4 at 0.01 s, records every 0.1 s,
60 s. Per start (``OUT/start_BB.json``, the table in ``OUT/table.md``): diverged, the largest
``||x_i(t)||`` over ``t`` in ``[30, 60]`` s (lasting consensus: below 0.01), the final linearised
loop's largest real part under the final actor weights (aci.check's test), wall time.
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aci.api import run  # noqa: E402
from aci.check import linearised_eigenvalues  # noqa: E402
from aci.config import from_dict  # noqa: E402
from aci.raw import apply_overrides  # noqa: E402
from aci.trajectory import Trajectory  # noqa: E402

CONFIG = ROOT / "configs" / "six_agents_extended.yaml"
TOLERANCE = 0.01


def config_dict(start: int, overrides: list[str]) -> dict:
    """The single-scenario config of ``start`` (module docstring)."""
    d = yaml.safe_load(CONFIG.read_text())
    d["agents"][6]["x0"] = [1.5, 0.5]
    if start > 0:
        x0 = np.random.default_rng(1).uniform(-3, 3, size=(10, 6, 2))[start - 1]
        for i in range(6):
            d["agents"][i + 1]["x0"] = x0[i].tolist()
    d["scenarios"] = {"count": 1}
    d["solver"].update(step_size=0.01, record_every=0.1, chunk=5.0, duration=60.0)
    d["log"] = {"tensorboard": False}
    return apply_overrides(d, overrides) if overrides else d


def one_start(start: int, out: Path, overrides: list[str], window: float) -> dict:
    d = config_dict(start, overrides)
    t0 = time.perf_counter()
    summary = run(from_dict(d), out / f"start_{start:02d}", quiet=True, figures=False, overwrite=True).summary
    wall = time.perf_counter() - t0
    traj = Trajectory.load(out / f"start_{start:02d}" / "trajectory.npz")
    norms = np.linalg.norm(traj.x[:, 0], axis=-1)
    late = float(norms[traj.times >= window - 1e-9].max())
    final = copy.deepcopy(d)
    for i, m in enumerate(traj.n_basis):
        w = traj.actor_weights[-1, 0, i, :m].tolist()
        final["agents"][i + 1]["actor"] = {"initial_weights": w}
        final["agents"][i + 1]["critic"] = {"initial_weights": w}
    diverged = bool(summary["diverged"])
    real = float("nan") if diverged else float(linearised_eigenvalues(from_dict(final)).real.max())
    (out / f"start_{start:02d}" / "checkpoint.pt").unlink(missing_ok=True)
    return {"start": start, "x0": traj.x[0, 0].tolist(), "diverged": diverged,
            "lasting_consensus": (not diverged) and late < TOLERANCE, "max_norm_window": late,
            "final_max_norm": float(norms[-1].max()), "final_max_real_part": real, "wall_s": wall,
            "overrides": overrides}


def table(rows: list[dict], window: float) -> str:
    lines = [f"| start | lasting consensus | diverged | max ||x_i(t)|| over [{window:g}, T] s | final Re | wall (s) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['start']} | {'yes' if r['lasting_consensus'] else 'no'} | "
                     f"{'yes' if r['diverged'] else 'no'} | {r['max_norm_window']:.1e} | "
                     f"{r['final_max_real_part']:.3f} | {r['wall_s']:.0f} |")
    lasting = sum(r["lasting_consensus"] for r in rows)
    return "\n".join(lines) + f"\n\nlasting consensus {lasting}/{len(rows)}\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--starts", type=int, nargs="*", default=list(range(11)))
    p.add_argument("--window", type=float, default=30.0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--one", type=int, help=argparse.SUPPRESS)  # a child process: this start only
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.one is not None:
        result = one_start(args.one, args.out, args.set, args.window)
        (args.out / f"start_{args.one:02d}.json").write_text(json.dumps(result, indent=1))
        return 0
    for b in args.starts:
        if not (args.out / f"start_{b:02d}.json").exists():
            sets = [x for s in args.set for x in ("--set", s)]
            subprocess.run([sys.executable, __file__, "--out", str(args.out), "--one", str(b),
                            "--window", str(args.window), *sets], check=True)
        r = json.loads((args.out / f"start_{b:02d}.json").read_text())
        print(f"start {b}: lasting {r['lasting_consensus']} max ||x|| in window {r['max_norm_window']:.1e} "
              f"final Re {r['final_max_real_part']:.3f} wall {r['wall_s']:.0f} s", flush=True)
    rows = [json.loads(f.read_text()) for f in sorted(args.out.glob("start_*.json"))]
    text = table(rows, args.window)
    (args.out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
