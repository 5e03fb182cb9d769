"""The split integrator against RK4 at its accurate step, in one run (issue: stiffness).

Runs one config with ``split_rk4`` at the given steps and with RK4 at its accurate step
(``rk4_fused``: torchdiffeq's ``rk4`` arithmetic in one compiled step, 2.6x faster per step than
``rk4``, which ``--rk4-method rk4`` selects), then reports per agent the final critic weights'
largest difference from the RK4 run, the final ||x_i||, and the wall-time ratio (both compiled,
same machine, same process).

    python experiments/split_vs_rk4.py --config configs/five_agents.yaml --duration 30 \
        --split-steps 1e-3 5e-4 --rk4-step 2.5e-5
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import W_STAR, load, run_config, write  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/five_agents.yaml")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--split-steps", type=float, nargs="+", default=[1e-3])
    p.add_argument("--rk4-step", type=float, default=2.5e-5)
    p.add_argument("--rk4-method", default="rk4_fused", choices=["rk4_fused", "rk4"])
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--out", default="runs/split_vs_rk4")
    p.add_argument("--replot", metavar="DIR", help="only redraw the figure from the trajectories in DIR")
    args = p.parse_args(argv)
    if args.replot:
        return replot(Path(args.replot))
    common = [f"solver.duration={args.duration}",
              f"solver.compile={'false' if args.no_compile else 'true'}", *args.overrides]
    runs = {}
    for method, step in [(args.rk4_method, args.rk4_step)] + [("split_rk4", h) for h in args.split_steps]:
        # The reference runs at its accurate step throughout: a startup layer at step / 16 would
        # only add time to it (at 2.5e-5, 12,800 eager steps, ~90 s).
        layer = ["solver.startup_duration=0.0"] if method != "split_rk4" else []
        cfg = load(args.config, common + [f"solver.method={method}", f"solver.step_size={step}",
                                          *layer])
        traj, result, wall = run_config(cfg)
        runs[(method, step)] = (traj, result, wall)
        Path(args.out).mkdir(parents=True, exist_ok=True)
        traj.save(Path(args.out) / f"{method}_{step:g}.npz")  # for a look at where they part
        print(f"{method} dt={step:g}: wall {wall:.1f} s, diverged={result.any_diverged}", flush=True)
    ref_traj, ref_result, ref_wall = runs[(args.rk4_method, args.rk4_step)]
    n_agents = len(ref_traj.n_basis)
    lines = [f"config {args.config}, {args.duration:g} s simulated, overrides {args.overrides}", "",
             "| method | dt | wall s | speed-up vs RK4 | max_i max\\|Wc_i - Wc_i(RK4)\\| | "
             "final ‖x_i‖ | agent 2 max\\|Wc - W*\\| |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    data = {}
    for (method, step), (traj, result, wall) in runs.items():
        diffs = [float(np.abs(traj.critic_weights_of(i)[-1] - ref_traj.critic_weights_of(i)[-1]).max())
                 for i in range(n_agents)] if len(traj.times) == len(ref_traj.times) else [np.nan]
        norms = [float(np.linalg.norm(traj.x[-1, 0, i])) for i in range(n_agents)]
        w2 = (float(np.abs(traj.critic_weights_of(1)[-1] - W_STAR).max()) if n_agents > 1
              else float(np.abs(traj.critic_weights_of(0)[-1] - W_STAR).max()))
        lines.append(f"| {method} | {step:g} | {wall:.1f} | {ref_wall / wall:.1f}x | {max(diffs):.3g} | "
                     f"{', '.join(f'{v:.2g}' for v in norms)} | {w2:.3g} |")
        data[f"{method}@{step:g}"] = {"wall_s": wall, "weight_diff_per_agent": diffs,
                                      "final_norms": norms, "agent2_error": w2,
                                      "diverged": result.any_diverged, "end_time": float(traj.times[-1])}
    text = "\n".join(lines) + "\n"
    write(Path(args.out) / "split_vs_rk4.md", text, data)
    plot_differences({k: v[0] for k, v in runs.items()}, (args.rk4_method, args.rk4_step),
                     Path(args.out) / "weight_difference.png")
    print(text)


def gain_resets(traj, agent):
    """Record times at which agent ``agent``'s gain was reset to gamma(0).

    Without forgetting the least-squares flow only shrinks gamma, so its trace rises only at
    a reset."""
    trace = traj.critic_gain_trace[:, 0, agent]
    return traj.times[1:][np.diff(trace) > 1e-9 * trace[0]]


def plot_differences(trajs: dict, ref_key, path: Path):
    """Per agent, max_k |Wc_ik - Wc_ik(reference)| over time for each run; the records where
    one run resets the agent's gain and the other does not are marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = trajs[ref_key]
    N = len(ref.n_basis)
    fig, axes = plt.subplots(N, 1, figsize=(8, 1.9 * N + 0.6), sharex=True, squeeze=False)
    for i in range(N):
        ax = axes[i, 0]
        ref_resets = set(np.round(gain_resets(ref, i), 6))
        for key, traj in trajs.items():
            if key == ref_key or len(traj.times) != len(ref.times):
                continue
            diff = np.maximum(np.abs(traj.critic_weights_of(i) - ref.critic_weights_of(i)).max(axis=1),
                              1e-16)
            (line,) = ax.semilogy(traj.times, diff, label=f"{key[0]} dt={key[1]:g}")
            # Gain resets at records where only one of the two runs resets: the discrete events
            # on which the runs part.
            own = set(np.round(gain_resets(traj, i), 6))
            apart = np.array(sorted(own ^ ref_resets))
            if apart.size:
                k = np.searchsorted(traj.times, apart - 1e-9)
                ax.plot(apart, diff[k], "v", color=line.get_color(), ms=6)
        ax.axhline(0.01, color="tab:red", lw=0.8, ls="--")
        ax.set_ylabel(f"agent {i + 1}")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(f"max_k |Wc_ik - Wc_ik({ref_key[0]} dt={ref_key[1]:g})|; triangles: a gain "
                         "reset in one run but not the other; dashed: 0.01", fontsize=9)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("time t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def replot(out: Path):
    """The figure again from the trajectories a run saved in ``out``."""
    from aci.trajectory import Trajectory

    trajs = {}
    for f in sorted(out.glob("*.npz")):
        method, step = f.stem.rsplit("_", 1)
        trajs[(method, float(step))] = Trajectory.load(f)
    ref_key = min((k for k in trajs if k[0] != "split_rk4"), key=lambda k: k[1])
    plot_differences(trajs, ref_key, out / "weight_difference.png")


if __name__ == "__main__":
    main()
