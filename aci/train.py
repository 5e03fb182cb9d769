"""Command line: ``python -m aci.train --config FILE [--set a.b=value ...] [--out DIR]``.

Runs one experiment and writes a run directory with ``config.yaml`` (the resolved config),
``trajectory.npz`` and ``summary.json`` (formats in the README), and figures where the
experiment has them.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time
from pathlib import Path

import torch

from .config import ConfigError, load_config
from .experiment import build
from .solver import run_simulation
from .trajectory import Trajectory, atomic_write, summarize, write_json


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m aci.train", description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, help="YAML experiment config")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set solver.step_size=1e-3 "
                        "or --set agents.2.critic.eta_c=2 (repeatable)")
    p.add_argument("--out", help="run directory (default: runs/<name>__<seed>__<time>)")
    p.add_argument("--device", help="torch device, e.g. cpu or cuda (overrides the config)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return p.parse_args(argv)


class Progress:
    """A tqdm bar over simulated time; silent with --quiet or when stderr is not a terminal."""

    def __init__(self, duration: float, quiet: bool):
        self.enabled = not quiet and sys.stderr.isatty()
        self.start = time.perf_counter()
        self.bar = None
        if self.enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=duration, unit="sim s", bar_format=(
                "{l_bar}{bar}| {n:.2f}/{total:.2f} sim s [{elapsed}<{remaining}, {rate_fmt}]"))

    def update(self, t: float):
        if self.bar is not None:
            self.bar.n = t
            self.bar.refresh()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run(cfg, out_dir: Path, *, quiet: bool = False, figures: bool = True) -> dict:
    """Run ``cfg`` and write its run directory; returns the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / "config.yaml", lambda f: f.write(cfg.to_yaml()))
    torch.manual_seed(cfg.seed)
    experiment = build(cfg)
    s = cfg.solver
    progress = Progress(s.duration, quiet)
    start = time.perf_counter()
    try:
        result = run_simulation(
            experiment.loop, experiment.initial_state, duration=s.duration, method=s.method,
            step_size=s.step_size, record_every=s.record_every, chunk=s.chunk,
            compile=s.compile, divergence_bound=s.divergence_bound,
            on_chunk=lambda k, t, y, ts, ys: progress.update(t))
    finally:
        progress.close()
    wall = time.perf_counter() - start
    traj = Trajectory.from_states(experiment.loop, result.times, result.states)
    traj.save(out_dir / "trajectory.npz")
    n_steps = round(float(result.times[-1]) / s.step_size)
    summary = summarize(traj, wall_time_s=wall, n_steps=n_steps, step_size=s.step_size,
                        method=s.method, name=cfg.name, diverged=result.any_diverged,
                        divergence=[result.divergence[b] for b in sorted(result.divergence)])
    write_json(out_dir / "summary.json", summary)
    if figures:
        from .figures import save_figures
        save_figures(traj, experiment.graph, out_dir)
    return summary


def main(argv=None) -> int:
    args = parse_args(argv)
    overrides = list(args.overrides)
    if args.device:
        overrides.append(f"device={args.device}")
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as err:
        print(f"aci.train: invalid config: {err}", file=sys.stderr)
        return 2
    if args.out:
        out = Path(args.out)
    else:
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{cfg.name}__{cfg.seed}__{stamp}"
    summary = run(cfg, out, quiet=args.quiet, figures=not args.no_figures)
    if summary["diverged"]:
        print(f"aci.train: the run diverged: {'; '.join(summary['divergence'])}. The trajectory up "
              f"to that point and the summary (marked diverged) are in {out}", file=sys.stderr)
        return 3
    if not args.quiet:
        print(f"run directory: {out}")
        for a in summary["agents"]:
            w = ", ".join(f"{v:.4f}" for v in a["critic_weights"])
            print(f"agent {a['agent']}: ||x|| = {a['final_state_norm']:.3e}  Wc = [{w}]  "
                  f"cost = {a['cost']:.4f}")
        print(f"wall time {summary['wall_time_s']:.1f} s, {summary['n_steps']} steps of "
              f"{summary['step_size']:g} s ({summary['method']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
