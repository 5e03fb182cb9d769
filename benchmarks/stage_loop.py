"""What a smaller loop body would buy: one right-hand-side evaluation per iteration vs the split step.

A candidate for a cheaper compile is a loop whose body is one Runge-Kutta stage (one evaluation
of the closed loop's non-stiff part) instead of the whole split step (four evaluations and two
exact critic flows). This builds both as :class:`aci.solver.MultiStep` loops of the default
config, each in its own empty inductor cache, and reports the first call (traces and compile)
and the steady cost per iteration. A split step would take four stage iterations (plus its
critic flows), so the stage body's cost per step is at least 4x its cost per iteration.

    OMP_NUM_THREADS=1 python -m benchmarks.stage_loop

docs/results/performance.md#cold-start quotes a run.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time


def measure(which: str) -> None:
    import torch

    from aci.config import load_config
    from aci.experiment import build
    from aci.solver import MultiStep
    from aci.split import SplitRK4, as_time

    torch.set_num_threads(1)
    cfg = load_config("configs/five_agents.yaml")
    ex = build(cfg)
    loop, y = ex.loop, ex.initial_state
    split = SplitRK4(loop)
    state = split._split_state(y)
    carry = (state, *split.start(as_time(0.0, like=y), state))

    def stage(t, h, carry):
        rest, rate, _ = carry
        moved = loop.advance(rest, rate, h)
        return (moved, *loop.nonstiff(t, moved))

    def whole(t, h, carry):
        return split.step(t, carry[0], h, carry[1], carry[2])

    loop_fn = MultiStep(stage if which == "stage" else whole)
    h = cfg.solver.step_size
    with torch.no_grad():
        t0 = time.perf_counter()
        loop_fn(0, 20, h, carry)
        first = time.perf_counter() - t0
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            loop_fn(0, 2000, h, carry)
            best = min(best, time.perf_counter() - t0)
    print(f"| {which} | {first:.1f} | {best / 2000 * 1e6:.1f} |", flush=True)


def main() -> int:
    if len(sys.argv) > 1:
        measure(sys.argv[1])
        return 0
    print("| loop body | first call s (traces, compile; empty cache) | us per iteration |\n"
          "| --- | --- | --- |", flush=True)
    for which in ("stage", "split step"):
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=tempfile.mkdtemp(prefix="aci-stage-"))
        subprocess.run([sys.executable, "-m", "benchmarks.stage_loop", which], env=env,
                       check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
