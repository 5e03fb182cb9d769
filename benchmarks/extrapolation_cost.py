"""What learning without a probe costs: the extrapolation config's step against the seed's.

Usage (from the repository root)::

    OMP_NUM_THREADS=1 python -m benchmarks.extrapolation_cost [--repeats 5] [--scenarios 1]

Builds ``configs/five_agents.yaml`` (the seed's method: split_rk4 at 5e-4, the gain reset every
20 steps) and ``configs/five_agents_extrapolation.yaml`` (rk4_fused at 1e-3, the least-squares
evaluation at 50 points every 100 steps), both compiled and without their startup layers, and
times each over 0.1 simulated seconds through ``run_simulation``, in turn, repeat by repeat
(best of ``--repeats``). Reported: microseconds per step and per simulated second, and the
ratios extrapolation / seed. Per simulated second is what a user pays: the extrapolation config
takes half as many steps.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from aci.config import load_config  # noqa: E402
from aci.experiment import build  # noqa: E402
from aci.solver import Integrator, run_simulation  # noqa: E402

CONFIGS = {"seed": "configs/five_agents.yaml",
           "extrapolation": "configs/five_agents_extrapolation.yaml"}
HORIZON = 0.1


def case(path: str, scenarios: int):
    cfg = load_config(ROOT / path, ["solver.startup_duration=0", "solver.compile=true",
                                    f"scenarios.count={scenarios}", "log.tensorboard=false"])
    ex = build(cfg)
    s = cfg.solver
    integ = Integrator(ex.loop, method=s.method, step_size=s.step_size, compile=True)

    def go():
        return run_simulation(ex.loop, ex.initial_state, duration=HORIZON, method=s.method,
                              step_size=s.step_size, record_every=s.record_every, chunk=HORIZON,
                              integrator=integ, divergence_bound=s.divergence_bound)

    with torch.no_grad():
        start = time.perf_counter()
        go()  # compiles
        compile_s = time.perf_counter() - start
    return go, round(HORIZON / s.step_size), compile_s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scenarios", type=int, default=1)
    args = p.parse_args(argv)
    cases = {name: case(path, args.scenarios) for name, path in CONFIGS.items()}
    best = {name: float("inf") for name in cases}
    with torch.no_grad():
        for _ in range(args.repeats):
            for name, (go, _, _) in cases.items():
                start = time.perf_counter()
                go()
                best[name] = min(best[name], time.perf_counter() - start)
    lines = [f"five agents, {args.scenarios} scenario(s), compiled, best of {args.repeats}, "
             f"timed in turn over {HORIZON:g} s", "",
             "| config | steps / s | us / step | ms / simulated s | first call (compile) s |",
             "|---|---|---|---|---|"]
    for name, (_, steps, compile_s) in cases.items():
        per_step = best[name] / steps * 1e6
        lines.append(f"| {name} | {steps / HORIZON:.0f} | {per_step:.0f} | "
                     f"{best[name] / HORIZON * 1e3:.0f} | {compile_s:.0f} |")
    steps = {name: c[1] for name, c in cases.items()}
    ratio_step = (best["extrapolation"] / steps["extrapolation"]) / (best["seed"] / steps["seed"])
    lines += ["", f"extrapolation / seed: {ratio_step:.2f}x per step, "
                  f"{best['extrapolation'] / best['seed']:.2f}x per simulated second"]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
