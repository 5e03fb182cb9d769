"""The paper's own gains on the five-agent example, under an accurate integration.

docs/method.md#numerics records that agent 2's published gains (eta_c = 20, eta_a = 10) diverge for the
single-agent problem once the step is small enough, and that the paper's all-ones initial
weights are not an admissible policy for the pair 1 <-> 3. This script runs, with the
integrator of ``configs/five_agents.yaml`` (split_rk4 at 5e-4 with its startup layer, which
agrees with RK4 at its accurate step 2.5e-5; at 1e-3 ``paper_admissible`` diverges where RK4 does
not, docs/results/paper-gains.md):

- ``paper``: every published gain, all-ones initial weights, gamma(0) = 5000 I with a reset floor
  of 50 and the probe at amplitude 1 until 16 s (docs/method.md#numerics's first five-agent setting);
- ``paper_admissible``: every published gain, with the remaining settings of
  ``configs/five_agents.yaml`` (admissible initial weights for agents 1, 3, 4, gamma(0), reset,
  probe);
- ``default``: ``configs/five_agents.yaml`` itself (since it has the published gains, the same
  run as ``paper_admissible``);
- ``default_all_ones``: the default with the paper's all-ones initial weights.

and reports which agents converge (||x_i|| < 0.01 at the end, never diverged).

    python experiments/paper_gains.py [--duration 30] [--out runs/paper_gains] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import W_STAR, agent_outcomes, load, run_config, write  # noqa: E402

CONFIG = "configs/five_agents.yaml"
ALL_ONES = [f"agents.{i}.{p}.initial_weights=1.0" for i in range(1, 6) for p in ("critic", "actor")]
# The published table: eta_c = 20 (agent 5: 10), eta_a = 0.1 (agent 2: 10); nu as in the config.
PAPER_GAINS = [f"agents.{i}.critic.eta_c={c}" for i, c in ((1, 20), (2, 20), (3, 20), (4, 20), (5, 10))] \
    + [f"agents.{i}.actor.eta_a={a}" for i, a in ((1, 0.1), (2, 10), (3, 0.1), (4, 0.1), (5, 0.1))]
VARIANTS = {
    "paper": PAPER_GAINS + ALL_ONES + [
        f"agents.{i}.critic.{k}={v}" for i in range(1, 6)
        for k, v in (("initial_gain", 5000), ("reset_floor", 50))] + [
        "probe.amplitude=1.0", "probe.off_after=16.0"],
    "paper_admissible": PAPER_GAINS,
    "default": [],
    "default_all_ones": ALL_ONES,
}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    p.add_argument("--out", default="runs/paper_gains")
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="an override applied after each variant's, e.g. solver.step_size=1e-3")
    args = p.parse_args(argv)
    lines = ["| variant | agent | converged | final ‖x_i‖ | ‖Wc_i‖ | note |",
             "| --- | --- | --- | --- | --- | --- |"]
    data = {}
    for name in args.variants:
        overrides = [*VARIANTS[name], f"solver.duration={args.duration}",
                     f"solver.compile={'false' if args.no_compile else 'true'}", *args.overrides]
        cfg = load(CONFIG, overrides)
        traj, result, wall = run_config(cfg)
        rows, diverged = agent_outcomes(traj, result)
        note = result.divergence.get(0, "") if diverged else ""
        data[name] = {"overrides": overrides, "agents": rows, "diverged": diverged,
                      "divergence": note, "end_time": float(traj.times[-1]), "wall_time_s": wall}
        for r in rows:
            extra = ""
            if r["agent"] == 2:
                err = max(abs(a - b) for a, b in zip(r["critic_weights"], W_STAR, strict=True))
                extra = f"agent 2 max |Wc - W*| = {err:.3g}"
            lines.append(f"| {name} | {r['agent']} | {'yes' if r['converged'] else 'no'} | "
                         f"{r['final_state_norm']:.3g} | {r['critic_weight_norm']:.3g} | {extra} |")
        if diverged:
            lines.append(f"| {name} | | | | | diverged: {note} |")
        print("\n".join(lines[-6:]), flush=True)
    text = "\n".join(lines) + "\n"
    write(Path(args.out) / "paper_gains.md", text, data)
    print(text)


if __name__ == "__main__":
    main()
