"""How many torch threads a run should use: 1 and 2 threads, eager and compiled, N = 5, 7 and 50.

Each network is :func:`aci.random_graphs.random_graph` (seed 0, one pinned agent) with the
paper's agents on it (:func:`aci.random_graphs.network_dict`, the default solver: ``split_rk4``
at 5e-4 s). Every setting (N, eager or compiled, threads) runs in a fresh process, because
inductor's CPU kernels take the thread count at compile time; the settings of one N and one mode
run back to back (1 thread, 2 threads, and again for ``--repeats``), so that a change of load on
the machine hits both thread counts alike. Per setting: the first record interval warms up (and
compiles), then the median of ``--rounds`` intervals gives the time per step.

    python -m benchmarks.threads [--sizes 5 7 50] [--threads 1 2] [--rounds 10] [--repeats 2]

Prints a Markdown table of ms per step and the ratio of 2 threads to 1 (above 1: two threads are
slower); :data:`aci.threads.DEFAULT_RULE` quotes its result (docs/guide.md#threads).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def measure_one(n_agents: int, mode: str, threads: int, rounds: int) -> dict:
    """One setting, in this process: the median wall time of a step (s) after a warm-up interval."""
    import torch

    torch.set_num_threads(threads)
    from aci.config import from_dict
    from aci.experiment import build
    from aci.random_graphs import network_dict, random_graph
    from aci.solver import Integrator

    adjacency, pinning = random_graph(n_agents, seed=0)
    cfg = from_dict(network_dict(adjacency, pinning, name=f"threads_{n_agents}"))
    s = cfg.solver
    ex = build(cfg)
    integ = Integrator(ex.loop, method=s.method, step_size=s.step_size, compile=mode == "compiled")
    steps = integ.steps_between(0.0, s.record_every)
    y = ex.initial_state
    with torch.no_grad():
        start = time.perf_counter()
        y = integ(y, 0.0, s.record_every)  # compiles (compiled), warms caches (eager)
        first = time.perf_counter() - start
        per_step = []
        for k in range(1, rounds + 1):
            start = time.perf_counter()
            y = integ(y, k * s.record_every, (k + 1) * s.record_every)
            per_step.append((time.perf_counter() - start) / steps)
    return {"n_agents": n_agents, "mode": mode, "threads": threads, "method": s.method,
            "step_size": s.step_size, "per_step_s": statistics.median(per_step),
            "first_interval_s": first, "torch_threads": torch.get_num_threads()}


def measure(n_agents: int, mode: str, threads: int, rounds: int) -> dict:
    """:func:`measure_one` in a fresh Python process (``OMP_NUM_THREADS`` set to ``threads``)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    out = subprocess.run([sys.executable, "-m", "benchmarks.threads", "--one", str(n_agents), mode,
                          str(threads), "--rounds", str(rounds)],
                         capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(results: list[dict], thread_counts: list[int]) -> str:
    """Markdown: one row per (N, mode), ms per step per thread count (median over repeats)."""
    rows = {}
    for r in results:
        rows.setdefault((r["n_agents"], r["mode"]), {}).setdefault(r["threads"], []).append(r["per_step_s"])
    head = ["N", "mode", *(f"{t} thread{'s' * (t > 1)} (ms/step)" for t in thread_counts)]
    ratio = len(thread_counts) == 2
    if ratio:
        head.append(f"{thread_counts[1]} / {thread_counts[0]}")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (n, mode), by_threads in sorted(rows.items()):
        ms = [1e3 * statistics.median(by_threads[t]) for t in thread_counts]
        cells = [str(n), mode, *(f"{m:.2f}" for m in ms)]
        if ratio:
            cells.append(f"{ms[1] / ms[0]:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.threads", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[5, 7, 50])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--modes", nargs="+", default=["eager", "compiled"], choices=["eager", "compiled"])
    p.add_argument("--rounds", type=int, default=10, help="timed record intervals per setting")
    p.add_argument("--repeats", type=int, default=2, help="times each setting runs (fresh processes)")
    p.add_argument("--json", help="also write every measurement here")
    p.add_argument("--one", nargs=3, metavar=("N", "MODE", "THREADS"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        n, mode, threads = args.one
        print(json.dumps(measure_one(int(n), mode, int(threads), args.rounds)))
        return 0
    results = []
    for n in args.sizes:
        for mode in args.modes:
            for _ in range(args.repeats):
                for t in args.threads:
                    r = measure(n, mode, t, args.rounds)
                    results.append(r)
                    print(f"N = {n:3d} {mode:8s} {t} thread(s): {1e3 * r['per_step_s']:.2f} ms/step "
                          f"(first interval {r['first_interval_s']:.1f} s)", file=sys.stderr, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cpu_count": os.cpu_count(), "results": results}, f, indent=1)
    print(f"{os.cpu_count()} cores; {results[0]['method']} at {results[0]['step_size']:g} s; median of "
          f"{args.rounds} record intervals, {args.repeats} fresh process(es) per setting")
    print(table(results, args.threads))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
