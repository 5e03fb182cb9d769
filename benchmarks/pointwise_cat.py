"""The compiled multi-step loop with and without masked-read ``cat``: both in one process, in turn.

Usage (from the repository root)::

    OMP_NUM_THREADS=1 python -m benchmarks.pointwise_cat [--config configs/X.yaml ...]
        [--repeats 11] [--steps 2000] [--agents N ...] [--limit NUMBERS]

For each config (default: ``configs/five_agents.yaml``, ``configs/five_agents_extrapolation.yaml``;
``--agents N``: the large-network benchmark's ``N``-agent graph, ``benchmarks/large_networks.py``;
``--config --agents 1000 --limit 1000000000`` times the masked reads above aci's threshold)
it builds the config's compiled multi-step loop (its method at its step, one scenario, no
startup layer) twice: once as inductor compiles ``cat`` on the CPU by default, a buffer written
through views (``aci.multistep.POINTWISE_CAT_MAX`` set to 0), and once as aci compiles it, as
masked reads where the carry is small (``force_pointwise_cat``). It checks that the two loops give
the same state bit for bit, then times them in turn, repeat by repeat (the order alternating),
``--steps`` steps per call, and prints the medians and the median of the per-repeat ratios.
docs/results/performance.md#where-a-steps-time-goes quotes it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time


def build_pair(cfg, limit=None):
    """Two compiled loops of ``cfg``: inductor's default ``cat`` and aci's (``limit``: its
    threshold instead of ``POINTWISE_CAT_MAX``); their start carry."""
    import aci.multistep as multistep
    from aci.experiment import build
    from aci.solver import Integrator
    from benchmarks.multistep import carry_at_start

    ex = build(cfg)
    s = cfg.solver
    default = multistep.POINTWISE_CAT_MAX
    limit = default if limit is None else limit
    loops = {}
    for name, cap in (("views", 0), ("masked reads", limit)):
        integ = Integrator(ex.loop, method=s.method, step_size=s.step_size, compile=True)
        carry = carry_at_start(integ, ex.initial_state)
        multistep.POINTWISE_CAT_MAX = cap  # read when the loop is compiled, at its first call
        try:
            carry = integ._multistep(0, 20, s.step_size, carry)
        finally:
            multistep.POINTWISE_CAT_MAX = default
        loops[name] = (integ, carry)
    return loops, s.step_size


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", nargs="*",
                   default=["configs/five_agents.yaml", "configs/five_agents_extrapolation.yaml"])
    p.add_argument("--agents", type=int, nargs="*", default=[])
    p.add_argument("--repeats", type=int, default=11)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--limit", type=int, help="the masked-read loop's threshold in numbers of the "
                   "carry (default aci.multistep.POINTWISE_CAT_MAX): above it, to time what the "
                   "threshold avoids")
    args = p.parse_args(argv)

    import torch
    from torch.utils import _pytree as pytree

    from aci.config import from_dict, load_config
    from benchmarks.large_networks import config_dict

    torch.set_num_threads(1)
    cases = [(path, load_config(path, ["solver.startup_duration=0"]), args.steps) for path in args.config]
    cases += [(f"{n}-agent random graph", from_dict(config_dict(n, duration=0.2)), max(1, args.steps // 100))
              for n in args.agents]  # a hundredth of the steps: a step costs ~N times more
    print(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, torch {torch.__version__}, "
          f"load average at the start {os.getloadavg()[0]:.2f}\n")
    print("| case | carry (numbers) | views: us / step | masked reads: us / step | views / masked reads |")
    print("| --- | --- | --- | --- | --- |")
    with torch.no_grad():
        for label, cfg, n in cases:
            loops, h = build_pair(cfg, args.limit)
            k, times, ratios = 20, {name: [] for name in loops}, []
            for r in range(args.repeats):
                order = list(loops) if r % 2 == 0 else list(loops)[::-1]
                got = {}
                for name in order:
                    integ, carry = loops[name]
                    start = time.perf_counter()
                    carry = integ._multistep(k, n, h, carry)
                    got[name] = (time.perf_counter() - start) / n * 1e6
                    loops[name] = (integ, carry)
                    times[name].append(got[name])
                k += n
                ratios.append(got["views"] / got["masked reads"])
            a, b = ([x for x in pytree.tree_leaves(loops[name][1]) if x is not None]
                    for name in ("views", "masked reads"))
            if not all(torch.equal(x, y) for x, y in zip(a, b, strict=True)):
                raise AssertionError(f"{label}: the two loops' states differ")
            size = sum(x.numel() for x in a)
            med = {name: statistics.median(v) for name, v in times.items()}
            print(f"| {label} | {size:,} | {med['views']:.1f} | {med['masked reads']:.1f} | "
                  f"{statistics.median(ratios):.2f} (per-repeat {min(ratios):.2f}-{max(ratios):.2f}) |",
                  flush=True)
    print(f"\n(medians of {args.repeats} repeats taken in turn, {args.steps} steps per call "
          f"(random graphs: a hundredth); "
          f"the two loops ended in the same state, bit for bit; load average at the end "
          f"{os.getloadavg()[0]:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
