"""Check a five-agent run directory against the experiment's criteria.

- consensus: every ||x_i|| < 0.01 at the end;
- agent 2's critic within 0.02 (max abs) of W* = [0.5, 1, 0] (docs/method.md#known-answers);
- converged weights: every critic's weights change by less than 1% of their norm over the last
  10% of the run.

    python experiments/check_run.py RUN_DIR [RUN_DIR ...]

With two run directories (e.g. a step and its half) it also prints the largest difference of the
final critic weights, states and costs between them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from aci.trajectory import Trajectory

W_STAR = np.array([0.5, 1.0, 0.0])


def check(run: Path) -> dict:
    t = Trajectory.load(run / "trajectory.npz")
    T = len(t.times)
    k0 = int(round(0.9 * (T - 1)))
    norms = np.linalg.norm(t.x[-1, 0], axis=-1)
    drift = []
    for i in range(len(t.n_basis)):
        w = t.critic_weights_of(i)
        change = np.abs(w[k0:] - w[-1]).max()
        drift.append(change / max(np.linalg.norm(w[-1]), 1e-300))
    agent2 = float(np.abs(t.critic_weights_of(1)[-1] - W_STAR).max())
    return {"traj": t, "norms": norms, "drift": np.array(drift), "agent2": agent2,
            "consensus": bool((norms < 0.01).all()), "converged": bool((np.array(drift) < 0.01).all())}


def main(argv=None):
    runs = [Path(a) for a in (argv if argv is not None else sys.argv[1:])]
    results = []
    for run in runs:
        r = check(run)
        results.append(r)
        print(f"{run}: final ||x_i|| = {np.array2string(r['norms'], precision=2)}; consensus "
              f"{'yes' if r['consensus'] else 'NO'}; agent 2 max|Wc - W*| = {r['agent2']:.2g} "
              f"({'ok' if r['agent2'] < 0.02 else 'NO'}); weight change over the last 10% / norm = "
              f"{np.array2string(r['drift'], precision=2)} ({'ok' if r['converged'] else 'NO'})")
    if len(results) == 2:
        a, b = results[0]["traj"], results[1]["traj"]
        dw = max(np.abs(a.critic_weights_of(i)[-1] - b.critic_weights_of(i)[-1]).max()
                 for i in range(len(a.n_basis)))
        dx = np.abs(a.x[-1] - b.x[-1]).max()
        dc = np.abs(a.cost[-1] - b.cost[-1]).max()
        print(f"between the two: max final critic weight difference {dw:.3g}, max final state "
              f"difference {dx:.3g}, max cost difference {dc:.3g}")


if __name__ == "__main__":
    main()
