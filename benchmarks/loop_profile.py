"""Where the multi-step loop's time goes: its generated code, and a steady loop to profile.

Builds the default config's compiled multi-step loop (split_rk4 at its step, one scenario) in
an empty inductor cache, reports what one loop iteration (one step) does in the generated C++
(kernels called, buffers allocated, views made), then runs the loop in steady state for
``--seconds`` and prints the cost per step. Run it under a sampling profiler to see where that
cost goes, e.g.:

    OMP_NUM_THREADS=1 perf record -D 20000 -o loop.data python -m benchmarks.loop_profile --seconds 30
    perf report -i loop.data --no-children --sort dso

(``-D`` skips the build and the compile). docs/results/performance.md#where-a-steps-time-goes
quotes one such run.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path


def body_of_loop(cpp: str) -> str:
    """The generated while loop's body: from the body subgraph's marker to the wrapper's end."""
    start = cpp.index("// subgraph: while_loop_body_graph_0")
    end = cpp.index("\n    }\n", start)
    return cpp[start:end]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/five_agents.yaml")
    parser.add_argument("--seconds", type=float, default=5.0, help="of steady-state stepping")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="aci-loop-") as cache:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache  # before torch reads it
        return profile(args, Path(cache))


def profile(args, cache: Path) -> int:
    """Build, report and time the loop of ``args.config`` with inductor's cache at ``cache``."""
    import torch

    from aci.config import load_config
    from aci.experiment import build
    from aci.solver import Integrator
    from benchmarks.multistep import carry_at_start

    torch.set_num_threads(1)
    cfg = load_config(args.config)
    s = cfg.solver
    ex = build(cfg)
    integ = Integrator(ex.loop, method="split_rk4", step_size=s.step_size, compile=True)
    with torch.no_grad():
        carry = carry_at_start(integ, ex.initial_state)
        t0 = time.perf_counter()
        carry = integ._multistep(0, 20, s.step_size, carry)
        compile_s = time.perf_counter() - t0
        sources = [p for p in cache.rglob("*.main.cpp") if "while_loop_body_graph_0" in p.read_text()]
        body = body_of_loop(max(sources, key=lambda p: p.stat().st_mtime).read_text())
        kernels = len(re.findall(r"^\s*cpp_fused\w*\(", body, flags=re.M))
        print(f"compile {compile_s:.1f} s (empty cache); one loop iteration (one step) in the "
              f"generated C++: {kernels} kernel call(s), "
              f"{body.count('aoti_torch_empty_strided(')} buffer allocations, "
              f"{body.count('reinterpret_tensor_wrapper(')} views "
              f"(reinterpret_tensor_wrapper)", flush=True)
        n, steps, t0 = 2000, 0, time.perf_counter()
        while time.perf_counter() - t0 < args.seconds:
            carry = integ._multistep(20 + steps, n, s.step_size, carry)
            steps += n
        print(f"steady state: {(time.perf_counter() - t0) / steps * 1e6:.1f} us per step over "
              f"{steps} steps in calls of {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
