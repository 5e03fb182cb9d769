"""CPU time per step of the JAX baseline's two versions (``JaxACI`` and ``EinsumJaxACI``).

Usage (from the repository root)::

    OMP_NUM_THREADS=1 python -m benchmarks.jax_versions [--config configs/five_agents.yaml] [--runs 9]

Times a ``lax.scan`` of 1,000 RK4 steps (dt = 5e-5) and of 1,000 split steps (dt = 5e-4) of
each version, in turn, ``--runs`` times, and prints the median CPU time per step
(``time.process_time``: on a shared machine the other jobs inflate it less than wall time; with
XLA on one thread it counts one thread) and the best wall time. Pin it to one core
(``taskset -c 0``) on a shared machine.
docs/jax_baseline.md#what-made-the-baseline-fast quotes it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

# one thread: Eigen's off, and PJRT_NPROC=1 sizes the CPU client's pool, on which XLA otherwise
# runs independent kernels side by side (benchmarks/run.py's ONE_THREAD_XLA)
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("PJRT_NPROC", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from aci.config import load_config  # noqa: E402
from aci.experiment import build  # noqa: E402

from . import jax_baseline  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.jax_versions", description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "five_agents.yaml"))
    p.add_argument("--runs", type=int, default=9)
    p.add_argument("--steps", type=int, default=1000)
    args = p.parse_args(argv)
    cfg = load_config(args.config, ["solver.compile=false"])
    ex = build(cfg)
    parts = {k: v[0].numpy() for k, v in ex.loop.layout.unpack(ex.initial_state).items()}
    models = {"EinsumJaxACI": jax_baseline.EinsumJaxACI.from_config(cfg),
              "JaxACI": jax_baseline.JaxACI.from_config(cfg)}
    n = args.steps
    print(f"load average {os.getloadavg()[0]:.2f}; us per step: CPU the median, wall the best of {args.runs}")
    for method, h in (("rk4", 5e-5), ("split_rk4", 5e-4)):
        fns = {k: (lambda m=m, h=h, method=method: jax.block_until_ready(
                   m.simulate(m.from_framework(parts), 0.37, h, method, 1, n)))
               for k, m in models.items()}
        for f in fns.values():
            f()  # compile
        samples, wall = {k: [] for k in fns}, {k: [] for k in fns}
        for _ in range(args.runs):
            for k, f in fns.items():
                start, start_wall = time.process_time(), time.perf_counter()
                f()
                samples[k].append(time.process_time() - start)
                wall[k].append(time.perf_counter() - start_wall)
        med = {k: float(np.median(v)) * 1e6 / n for k, v in samples.items()}
        best = {k: min(v) * 1e6 / n for k, v in wall.items()}
        print(f"{method}: CPU " + ", ".join(f"{k} {v:.1f}" for k, v in med.items())
              + f"; first / now {med['EinsumJaxACI'] / med['JaxACI']:.2f}x | best wall "
              + ", ".join(f"{k} {v:.1f}" for k, v in best.items())
              + f"; first / now {best['EinsumJaxACI'] / best['JaxACI']:.2f}x")


if __name__ == "__main__":
    main()
