"""Many steps per compiled call against one compiled call per step, timed in turn in one process.

Usage (from the repository root)::

    OMP_NUM_THREADS=1 python -m benchmarks.multistep [--repeats 5] [--cases split:1 fused:1 split:256]

A case is ``method:B``: ``split`` (split_rk4 at the config's step 5e-4) or ``fused`` (rk4_fused at
5e-5, the step RK4 needs: at 5e-4 it overflows within ten steps) on ``configs/five_agents.yaml``
(no startup layer) with ``B`` scenarios. For each case two compiled integrators of the same
closed loop are built: the per-step path (``Integrator(..., multistep=False)``: one compiled
call per step, the step loop in Python) and the multi-step path (the steps between two events
as one compiled ``while_loop``, :class:`aci.multistep.MultiStep`). Each is compiled by its first
call; that call's wall time is printed as its compile time.

Then, repeat by repeat, every integrator in turn integrates 100 steps from t = 0 in five calls of
20 steps (``Integrator.advance``, the evaluation carried; 20 steps is the default config's record
interval, where ``run_simulation`` ends a call), with the config's events (the gain reset every
0.01 s: after each call for split_rk4, none within the 100 steps for rk4_fused). The
multi-step path's own compiled loop is also timed alone, one call of 20 and one of 200 steps
(no events, guards skipped as in a warm integrator): their difference gives its cost per step
and its fixed cost per call. Each number is
the best over the repeats; the ratio compares timings taken within one round of each other, so
that other jobs on the machine slow both sides alike. The two paths' final states are compared
too (equal bit for bit, or not).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

from aci.compiling import steady_state
from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator

ROOT = Path(__file__).resolve().parents[1]
METHODS = {"split": "split_rk4", "fused": "rk4_fused"}
STEP = {"split": 5e-4, "fused": 5e-5}
CALLS, STEPS_PER_CALL = 5, 20


def integrate(integ, y0, h):
    """``CALLS`` calls of ``STEPS_PER_CALL`` steps from t = 0, the evaluation carried."""
    y, cache = y0, None
    for j in range(CALLS):
        y, cache = integ.advance(y, j * STEPS_PER_CALL * h, (j + 1) * STEPS_PER_CALL * h, cache)
    return y


def carry_at_start(integ, y0):
    """What the multi-step path's loop carries, at t = 0."""
    if integ.method != "split_rk4":
        return y0
    state = integ._stepper._split_state(y0)
    return state, *integ._stepper.start(torch.zeros((), dtype=y0.dtype), state)


def loop_alone(integ, carry, n_steps):
    """The multi-step path's compiled loop alone: ``n_steps`` steps from t = 0 in one call,
    its guards skipped as the integrator skips them once warm."""
    with steady_state():
        return integ._multistep(0, n_steps, integ.step_size, carry)


def parse_case(text: str) -> tuple[str, int]:
    method, _, batch = text.partition(":")
    if method not in METHODS or not batch.isdigit() or int(batch) < 1:
        raise argparse.ArgumentTypeError(
            f"case {text!r}: expected METHOD:B with METHOD one of {', '.join(METHODS)} and B a "
            f"positive integer, e.g. split:1")
    return method, int(batch)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--cases", nargs="+", type=parse_case,
                   default=[("split", 1), ("fused", 1), ("split", 256)])
    args = p.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    runs, compile_s = {}, {}
    with torch.no_grad():
        for method, batch in args.cases:
            cfg = load_config(str(ROOT / "configs" / "five_agents.yaml"),
                              ["solver.startup_duration=0", f"scenarios.count={batch}"])
            ex = build(cfg)
            h = STEP[method]
            for multistep in (False, True):
                key = (method, batch, multistep)
                integ = Integrator(ex.loop, method=METHODS[method], step_size=h, compile=True,
                                   multistep=multistep)
                t = time.perf_counter()
                integrate(integ, ex.initial_state, h)
                if multistep:
                    loop_alone(integ, carry_at_start(integ, ex.initial_state), 1)
                compile_s[key] = time.perf_counter() - t
                runs[key] = (integ, ex.initial_state, h)
                print(f"compiled {method}:{batch} {'multi-step' if multistep else 'per-step'}"
                      f" in {compile_s[key]:.1f} s", flush=True)
        best, finals = {}, {}

        def timed(key, fn, *args):
            t = time.perf_counter()
            out = fn(*args)
            best[key] = min(time.perf_counter() - t, best.get(key, float("inf")))
            return out

        for _ in range(args.repeats):
            for key, (integ, y0, h) in runs.items():
                finals[key] = timed(key, integrate, integ, y0, h)
                if key[2]:
                    carry = carry_at_start(integ, y0)
                    for n in (STEPS_PER_CALL, 10 * STEPS_PER_CALL):
                        timed((*key, n), loop_alone, integ, carry, n)
    n_steps = CALLS * STEPS_PER_CALL
    lines = ["| case | per-step path us/step | multi-step path us/step | per-step / multi-step "
             "| multi-step loop alone: us/step, fixed us/call | compile s (per-step, "
             "multi-step) | final states equal |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for method, batch in args.cases:
        old, new = (method, batch, False), (method, batch, True)
        a, b = best[(*new, STEPS_PER_CALL)], best[(*new, 10 * STEPS_PER_CALL)]
        marginal = (b - a) / (9 * STEPS_PER_CALL)
        fixed = a - STEPS_PER_CALL * marginal
        equal = torch.equal(finals[old], finals[new])
        lines.append(f"| {METHODS[method]} at {STEP[method]:g}, B = {batch} | "
                     f"{best[old] / n_steps * 1e6:.1f} | {best[new] / n_steps * 1e6:.1f} | "
                     f"{best[old] / best[new]:.2f} | {marginal * 1e6:.1f}, {fixed * 1e6:.0f} | "
                     f"{compile_s[old]:.0f}, {compile_s[new]:.0f} | {'yes' if equal else 'NO'} |")
    print(f"\nfive agents (configs/five_agents.yaml), {n_steps} steps per timing in "
          f"{CALLS} calls; best of {args.repeats} repeats, timed in turn; "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, torch "
          f"{torch.__version__}\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
