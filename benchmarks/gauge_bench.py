"""The gauge on the default five-agent run: its wall time against the main job's, in one process.

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m benchmarks.gauge_bench [--out DIR] [--halving]
        [--compare-compile]

1. The main job: ``configs/five_agents.yaml`` trained into ``--out`` (default
   ``runs/gauge_bench``), timed (wall and CPU).
2. The gauge of that run with the default settings, timed; its parts (learnt rollout, best
   responses with the optimiser's evaluations, HJB cloud, figure) from the report.
3. With ``--halving``: the gauge again at half the RK4 step and half the control step; the
   largest change of ``J_i^BR`` relative to ``J_i``.
4. With ``--compare-compile``: one best-response evaluation (rollout and gradient of the batch of
   five) eager and compiled, each timed in turn after a warm-up, and the compile time.

Ratios are what to compare (the machine is shared); CPU times are printed beside wall times.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from aci.api import run
from aci.config import load_config
from aci.gauge import FrozenNetwork, GaugeSettings, Shooter, format_table, gauge, gauge_run, load_run

ROOT = Path(__file__).resolve().parents[1]


def timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def one_evaluation(shooter, x0, agent, pieces):
    w = torch.zeros(x0.shape[0], pieces, 1, dtype=x0.dtype, requires_grad=True)
    cost, _, _ = shooter.rollout(x0, w)
    cost[torch.arange(x0.shape[0]), agent].sum().backward()


def compare_compile(run_dir: Path, settings: GaugeSettings) -> dict:
    r = load_run(run_dir)
    N = r.x0.shape[1]
    agent = torch.arange(N)
    frozen = FrozenNetwork(r.loop, r.actor_weights, [0] * N, agent)
    x0 = r.x0[[0] * N]
    out = {}
    eager = Shooter(frozen, settings.grid, compile=False)
    comp = Shooter(frozen, settings.grid, compile=True)
    _, out["compile_first_call_s"], out["compile_first_call_cpu_s"] = timed(
        lambda: one_evaluation(comp, x0, agent, settings.grid.n_pieces))
    one_evaluation(eager, x0, agent, settings.grid.n_pieces)  # warm-up
    for name, sh in (("eager", eager), ("compiled", comp), ("eager_again", eager),
                     ("compiled_again", comp)):
        _, out[f"{name}_s"], out[f"{name}_cpu_s"] = timed(
            lambda sh=sh: one_evaluation(sh, x0, agent, settings.grid.n_pieces))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "runs" / "gauge_bench"))
    p.add_argument("--reuse", action="store_true", help="gauge the run in --out, do not retrain")
    p.add_argument("--halving", action="store_true")
    p.add_argument("--compare-compile", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out)
    results = {}
    if not args.reuse:
        cfg = load_config(ROOT / "configs" / "five_agents.yaml")
        _, results["main_job_wall_s"], results["main_job_cpu_s"] = timed(
            lambda: run(cfg, out, quiet=True))
    settings = GaugeSettings()
    report, results["gauge_wall_s"], results["gauge_cpu_s"] = timed(
        lambda: gauge_run(out, settings))
    print(format_table(report))
    results["gauge_parts_s"] = report["timing"]
    results["optimiser"] = report["optimiser"]
    if "main_job_wall_s" in results:
        results["ratio_wall"] = results["gauge_wall_s"] / results["main_job_wall_s"]
        results["ratio_cpu"] = results["gauge_cpu_s"] / results["main_job_cpu_s"]
    if args.halving:
        r = load_run(out)
        half, results["halved_wall_s"], results["halved_cpu_s"] = timed(lambda: gauge(
            r.loop, r.x0, r.actor_weights, r.critic_weights,
            GaugeSettings(settings.grid.halved())))
        changes = [abs(a["J_BR"] - b["J_BR"]) / a["J"] for a, b in zip(
            report["scenarios"][0]["agents"], half["scenarios"][0]["agents"], strict=True)]
        results["halving_J_BR_change_over_J"] = changes
        results["halving_J_change_over_J"] = [abs(a["J"] - b["J"]) / a["J"] for a, b in zip(
            report["scenarios"][0]["agents"], half["scenarios"][0]["agents"], strict=True)]
    if args.compare_compile:
        results["compile"] = compare_compile(out, settings)
    text = json.dumps(results, indent=2, default=str)
    print(text)
    (out / "gauge_bench.json").write_text(text)


if __name__ == "__main__":
    main()
