"""Two checkouts of aci, timed in turn: the split step and the record loop, eager and compiled.

Usage (from the repository root)::

    git worktree add /tmp/aci_before <commit>          # the "before"
    python -m benchmarks.step_ab --before /tmp/aci_before [--repeats 7] [--out FILE]

One worker process per (checkout, mode) builds ``configs/five_agents.yaml`` (one scenario, its
split_rk4 step 5e-4, no startup layer) and compiles where the mode says so. The driver then asks
every worker in turn, repeat by repeat, to time (a) ``Integrator(...)`` over one record interval
of 20 steps, the integration alone, and (b) ``run_simulation`` over 0.1 s (200 steps, the
divergence check at every record and the gain reset: at the records before, on the step grid
now). Each number is the best over the repeats; the ratios compare timings taken within one
round of each other, so that other jobs on the machine slow both sides alike. Both checkouts run
with the same interpreter, torch and thread count (``OMP_NUM_THREADS``, default 1 here).

Only the public ``Integrator`` and ``run_simulation`` are called, which both checkouts have, so
any older commit can serve as the baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WORKER = r"""
import json, sys, time
import torch
from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator, run_simulation

compile_ = sys.argv[1] == "compiled"
torch.set_default_dtype(torch.float64)
cfg = load_config(sys.argv[2], ["solver.startup_duration=0", f"solver.compile={str(compile_).lower()}"])
ex = build(cfg)
s = cfg.solver
h = s.step_size
integ = Integrator(ex.loop, method=s.method, step_size=h, compile=compile_)
y0 = ex.initial_state

def one_record():
    return integ(y0, 0.0, 20 * h)

def record_loop():
    return run_simulation(ex.loop, y0, duration=0.1, method=s.method, step_size=h,
                          record_every=s.record_every, chunk=0.1, integrator=integ,
                          divergence_bound=s.divergence_bound)

with torch.no_grad():
    t = time.perf_counter(); one_record(); record_loop(); warm = time.perf_counter() - t
    print(json.dumps({"ready": warm}), flush=True)
    for line in sys.stdin:
        what = line.strip()
        fn, steps = (one_record, 20) if what == "step" else (record_loop, 200)
        t = time.perf_counter(); fn(); dt = time.perf_counter() - t
        print(json.dumps({"us_per_step": dt / steps * 1e6}), flush=True)
"""


def start_worker(checkout: Path, mode: str, config: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    env.setdefault("OMP_NUM_THREADS", "1")
    proc = subprocess.Popen([sys.executable, "-c", WORKER, mode, str(config)], cwd=checkout,
                            env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    ready = json.loads(proc.stdout.readline())
    if "ready" not in ready:
        raise RuntimeError(f"worker {checkout} {mode} failed to start")
    return proc


def ask(proc: subprocess.Popen, what: str) -> float:
    proc.stdin.write(what + "\n")
    proc.stdin.flush()
    return json.loads(proc.stdout.readline())["us_per_step"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, type=Path, help="checkout of the baseline commit")
    p.add_argument("--after", type=Path, default=ROOT, help="checkout to compare (default: this)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--modes", nargs="+", default=["eager", "compiled"])
    p.add_argument("--out", type=Path, help="also write the markdown table here")
    args = p.parse_args(argv)
    config = ROOT / "configs" / "five_agents.yaml"
    checkouts = {"before": args.before.resolve(), "after": args.after.resolve()}
    workers = {(name, mode): start_worker(path, mode, config)
               for mode in args.modes for name, path in checkouts.items()}
    best: dict = {}
    try:
        for _ in range(args.repeats):
            for what in ("step", "loop"):
                for key, proc in workers.items():
                    us = ask(proc, what)
                    best[(*key, what)] = min(us, best.get((*key, what), float("inf")))
    finally:
        for proc in workers.values():
            proc.stdin.close()
            proc.wait()
    lines = ["| mode | what | before us/step | after us/step | after / before |",
             "| --- | --- | --- | --- | --- |"]
    labels = {"step": "integration of a record interval (20 steps)",
              "loop": "run_simulation, 0.1 s (records, divergence check, resets)"}
    for mode in args.modes:
        for what in ("step", "loop"):
            b, a = best[("before", mode, what)], best[("after", mode, what)]
            lines.append(f"| {mode} | {labels[what]} | {b:.0f} | {a:.0f} | {a / b:.2f} |")
    table = "\n".join(lines)
    head = (f"before: {checkouts['before']}, after: {checkouts['after']}; five agents, one "
            f"scenario, split_rk4 at the config's step; best of {args.repeats} repeats, "
            f"timed in turn; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '1')}")
    print(head + "\n\n" + table)
    if args.out:
        args.out.write_text(head + "\n\n" + table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
