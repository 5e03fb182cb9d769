"""The authors' single-agent setting (docs/method.md#extrapolation): ||Wc(t) - W*|| under each point set and gain law.

Runs configs/single_agent_authors.yaml (their gains, x(0) = [-1, -1], the exact model, the flow
update) with the 5 x 5 grid on [-2, 2]^2 and with 25 fixed random points in the same box, under
the authors' 2016 gain law and under ``scaled_forgetting`` (the specification's first line, with eta
factors), and prints ||Wc(t) - W*|| and trace(gamma) every ``--every`` seconds:

    python experiments/authors_single_agent.py --duration 3 --step 5e-3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import W_STAR, run_config  # noqa: E402

from aci.config import load_config  # noqa: E402

CONFIG = str(Path(__file__).resolve().parents[1] / "configs" / "single_agent_authors.yaml")
CASES = (("grid", "authors_2016"), ("fixed", "authors_2016"), ("fixed", "scaled_forgetting"),
         ("grid", "scaled_forgetting"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--step", type=float, default=5e-3)
    p.add_argument("--every", type=float, default=0.5)
    args = p.parse_args(argv)
    for points, law in CASES:
        cfg = load_config(CONFIG, [f"extrapolation.points={points}", f"agents.1.critic.gain_law={law}",
                                   f"solver.duration={args.duration}", f"solver.step_size={args.step}",
                                   f"solver.record_every={args.every}", f"solver.chunk={args.every}"])
        traj, _, wall = run_config(cfg)
        print(f"{points}, {law} ({wall:.0f} s wall):")
        for k, t in enumerate(traj.times):
            error = np.linalg.norm(traj.critic_weights[k, 0, 0, :3] - W_STAR)
            trace = traj.critic_gain_trace[k, 0, 0]
            print(f"  t = {t:4.1f} s   ||Wc - W*|| = {error:.2e}   trace(gamma) = {trace:.4g}")


if __name__ == "__main__":
    main()
