"""Robustness sweep of the five-agent experiment over initial conditions and identifier seeds.

Runs ``--scenarios`` independent scenarios as one batch: each agent's x(0) uniform in [-3, 3]^2
and a different identifier seed per scenario. Reports the fraction that reach consensus
(every ||x_i|| < 0.01 at the end, never diverged) and the spread of agent 2's critic weight
error max |Wc_2 - W*|.

    python experiments/robustness.py [--scenarios 20] [--duration 30] [--out runs/robustness]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import CONSENSUS_TOL, W_STAR, load, run_config, write  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/five_agents.yaml")
    p.add_argument("--scenarios", type=int, default=20)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--out", default="runs/robustness")
    args = p.parse_args(argv)
    cfg = load(args.config, [f"solver.duration={args.duration}",
                             f"solver.compile={'false' if args.no_compile else 'true'}",
                             *args.overrides])
    rng = np.random.default_rng(args.seed)
    B, N = args.scenarios, cfg.n_agents
    x0 = rng.uniform(-3, 3, size=(B, N, 2))
    seeds = (args.seed + np.arange(B)).tolist()
    traj, result, wall = run_config(cfg, batch_x0=x0, seeds=seeds)
    norms = np.linalg.norm(traj.x[-1], axis=-1)  # (B, N)
    diverged = np.isfinite(result.diverged_at.numpy())
    consensus = (~diverged) & (norms < CONSENSUS_TOL).all(axis=1)
    err2 = np.abs(traj.critic_weights[-1, :, 1, :3] - W_STAR).max(axis=1)
    per_agent = ((norms < CONSENSUS_TOL) & ~diverged[:, None]).mean(axis=0)
    lines = [
        f"scenarios: {B} (x_i(0) uniform in [-3, 3]^2, identifier seeds {seeds[0]}..{seeds[-1]}), "
        f"duration {args.duration:g} s, wall time {wall:.0f} s",
        "",
        "| quantity | value |", "| --- | --- |",
        f"| fraction reaching consensus (all ‖x_i‖ < {CONSENSUS_TOL}) | {consensus.mean():.2f} "
        f"({consensus.sum()}/{B}) |",
        f"| fraction diverged | {diverged.mean():.2f} |",
        "| per-agent fraction with ‖x_i‖ < 0.01 | " + ", ".join(
            f"{i + 1}: {f:.2f}" for i, f in enumerate(per_agent)) + " |",
        f"| agent 2 max \\|Wc - W*\\|: median / max (not diverged) | "
        f"{np.median(err2[~diverged]) if (~diverged).any() else float('nan'):.3g} / "
        f"{err2[~diverged].max() if (~diverged).any() else float('nan'):.3g} |",
    ]
    text = "\n".join(lines) + "\n"
    write(Path(args.out) / "robustness.md", text, {
        "x0": x0.tolist(), "seeds": seeds, "final_norms": norms.tolist(),
        "diverged": diverged.tolist(), "divergence": {str(k): v for k, v in result.divergence.items()},
        "agent2_error": err2.tolist(), "consensus": consensus.tolist(), "wall_time_s": wall})
    print(text)


if __name__ == "__main__":
    main()
