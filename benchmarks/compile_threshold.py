"""Where ``torch.compile`` pays for itself: the threshold of ``solver.compile: auto``.

One process, the default five-agent config (its method and step): the eager and the compiled
integrators of the same loop are timed in turn, interval by interval (``record_every`` each),
so that a load change on the machine hits both alike. The compile cost is the first compiled
interval's time minus that interval's steady-state cost; the saving per step is eager minus
compiled. The threshold is ``compile cost / saving per step`` steps: above it, compiling is
faster overall.

    python -m benchmarks.compile_threshold [--config configs/five_agents.yaml] [--rounds 20]

Prints the measurement and the threshold; aci.experiment.COMPILE_THRESHOLD_STEPS quotes it.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator


def measure(config: str, rounds: int) -> dict:
    torch.set_num_threads(1)
    cfg = load_config(config, ["solver.compile=false"])
    s = cfg.solver
    ex = build(cfg)
    eager = Integrator(ex.loop, method=s.method, step_size=s.step_size, compile=False)
    compiled = Integrator(ex.loop, method=s.method, step_size=s.step_size, compile=True)
    steps = eager.steps_between(0.0, s.record_every)
    y = ex.initial_state
    with torch.no_grad():
        t0 = time.perf_counter()
        y_c = compiled(y, 0.0, s.record_every)  # compiles, then integrates one interval
        first = time.perf_counter() - t0
        eager(y, 0.0, s.record_every)  # eager warm-up (caches)
        times = {"eager": [], "compiled": []}
        y_e = y
        for k in range(1, rounds + 1):
            ta, tb = k * s.record_every, (k + 1) * s.record_every
            for name, integ in (("eager", eager), ("compiled", compiled)):
                start = time.perf_counter()
                if name == "eager":
                    y_e = integ(y_e, ta, tb)
                else:
                    y_c = integ(y_c, ta, tb)
                times[name].append((time.perf_counter() - start) / steps)
    per_step = {k: statistics.median(v) for k, v in times.items()}
    compile_cost = first - steps * per_step["compiled"]
    saving = per_step["eager"] - per_step["compiled"]
    return {"method": s.method, "step_size": s.step_size, "steps_per_interval": steps,
            "eager_per_step_s": per_step["eager"], "compiled_per_step_s": per_step["compiled"],
            "speedup": per_step["eager"] / per_step["compiled"], "compile_cost_s": compile_cost,
            "threshold_steps": compile_cost / saving if saving > 0 else float("inf")}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/five_agents.yaml")
    p.add_argument("--rounds", type=int, default=20, help="intervals timed per integrator")
    args = p.parse_args(argv)
    r = measure(args.config, args.rounds)
    print(f"{args.config}: {r['method']} at dt = {r['step_size']:g}, {r['steps_per_interval']} steps "
          f"per interval, medians of {args.rounds} intervals timed in turn")
    print(f"eager    {r['eager_per_step_s'] * 1e3:.3f} ms/step")
    print(f"compiled {r['compiled_per_step_s'] * 1e3:.3f} ms/step ({r['speedup']:.1f}x)")
    print(f"compile cost {r['compile_cost_s']:.1f} s")
    print(f"threshold: {r['threshold_steps']:.0f} steps (compile cost / saving per step)")


if __name__ == "__main__":
    main()
