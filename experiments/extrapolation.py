"""The seed's method against Bellman-error extrapolation, on the same starts.

Usage::

    python experiments/extrapolation.py --out runs/extrapolation            # ~30-60 min on 2 cores
    python experiments/extrapolation.py --out runs/extrapolation --scenarios 3 --duration 2   # quick

Each variant runs as one batch: the configured start plus ``--scenarios`` random starts uniform
in [-3, 3]^2 per agent (the same draws for every variant: ``scenarios.seed``). Variants:

- ``seed``: configs/five_agents.yaml (the paper's method with the probe, the default config);
- ``extrapolation, exact``: configs/five_agents_extrapolation.yaml (no probe, the true drift);
- ``extrapolation, concurrent``: the same with ``identifier.kind=concurrent`` (a learnt model);
- ``extrapolation, dnn``: the same with the seed's DNN identifier, whose network part is the model
  off the trajectory (its RISE feedback is stiff: the seed's split_rk4 at 5e-4 with the startup
  layer).

The table (markdown, also written to ``OUT/table.md`` with the raw numbers in
``OUT/results.json``) gives per variant: consensus fraction (every ||x_i(T)|| < 0.01, never
diverged), divergence fraction, the median time to consensus (the first record after which the
largest ||x_i|| stays below 0.01), the mean cost per agent over the scenarios that did not
diverge (the integral of r_i), agent 2's max |Wc - W*| over those, and the wall time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _common import time_to_consensus  # noqa: E402

from aci.api import run  # noqa: E402
from aci.config import load_config  # noqa: E402
from aci.trajectory import Trajectory  # noqa: E402

W_STAR = np.array([0.5, 1.0, 0.0])
TOLERANCE = 0.01

VARIANTS = {
    "seed": ("configs/five_agents.yaml", []),
    "extrapolation, exact": ("configs/five_agents_extrapolation.yaml", []),
    "extrapolation, concurrent": ("configs/five_agents_extrapolation.yaml",
                                  ["identifier.kind=concurrent"]),
    "extrapolation, dnn": ("configs/five_agents_extrapolation.yaml",
                           ["identifier.kind=dnn", "solver.method=split_rk4",
                            "solver.step_size=5e-4", "solver.startup_duration=0.02"]),
}


def evaluate(name: str, config: str, overrides: list[str], args) -> dict:
    sets = [f"scenarios.count={args.scenarios + 1}", "scenarios.initial_state=uniform",
            "scenarios.spread=3", "scenarios.seed=1", f"solver.duration={args.duration}",
            "log.tensorboard=false", *overrides, *args.set]
    cfg = load_config(ROOT / config, sets)
    out = args.out / name.replace(", ", "_").replace(" ", "_")
    start = time.perf_counter()
    summary = run(cfg, out, quiet=True, figures=False).summary
    wall = time.perf_counter() - start
    traj = Trajectory.load(out / "trajectory.npz")
    stats = summary["scenarios"]
    per = stats["per_scenario"]
    ok = np.array([not s["diverged"] for s in per])
    consensus = np.array([bool(s["consensus"]) for s in per])
    ttc = time_to_consensus(traj)
    final = traj.critic_weights[-1]  # (B, N, M)
    agent2 = np.abs(final[ok, 1, :3] - W_STAR).max() if ok.any() else float("nan")
    costs = traj.cost[-1][ok].mean(axis=0).tolist() if ok.any() else None
    return {"variant": name, "config": config, "overrides": sets, "count": len(per),
            "consensus": int(consensus.sum()), "diverged": int((~ok).sum()),
            "median_time_to_consensus": float(np.median(ttc[consensus])) if consensus.any()
            else None, "mean_cost": costs, "agent2_max_error": float(agent2), "wall_s": wall,
            "configured_start": {"consensus": bool(consensus[0]), "diverged": bool(not ok[0])},
            "divergence": summary["divergence"]}


def table(rows: list[dict]) -> str:
    lines = ["| variant | consensus | diverged | median time to consensus (s) | mean cost per agent "
             "(1..5) | agent 2 max abs(Wc - W*) | wall (s) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        ttc = "-" if r["median_time_to_consensus"] is None else f"{r['median_time_to_consensus']:.1f}"
        cost = "-" if r["mean_cost"] is None else ", ".join(f"{c:.2f}" for c in r["mean_cost"])
        lines.append(f"| {r['variant']} | {r['consensus']}/{r['count']} | {r['diverged']}/{r['count']} "
                     f"| {ttc} | {cost} | {r['agent2_max_error']:.2e} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/extrapolation"))
    p.add_argument("--scenarios", type=int, default=20, help="random starts besides the configured one")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--set", action="append", default=[], help="an override for every variant")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.variants:
        config, overrides = VARIANTS[name]
        rows.append(evaluate(name, config, overrides, args))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
        (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    text = table(rows)
    (args.out / "table.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
