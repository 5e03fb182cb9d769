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

``--extended`` instead times what the extended critic support costs with and without the full
basis jacobian (``ClosedLoop.directional``: ``L_sigma`` from ``n`` directional derivatives and
``omega`` from one, against ``d sigma / d e_k`` in all ``K n`` directions), in turn, on
``configs/six_agents_extended.yaml`` and on a 10-agent random graph with extended support
(:func:`extended_random_config`), eagerly (the same work as compiled, without a compile per
case): one right-hand side and one least-squares evaluation at the points, best of
``--repeats``::

    OMP_NUM_THREADS=1 python -m benchmarks.extrapolation_cost --extended [--repeats 5]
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


def extended_random_config(n_agents: int = 10, seed: int = 3):
    """A random graph (one pinned agent, in-degree at most 3, a cycle) with the paper's agents,
    the cooperative start and configs/five_agents_extrapolation.yaml's method over the extended
    support, ``n_points = max(150, ceil(1.5 max_i M_i))`` (docs/results/random-graphs.md)."""
    import math

    import yaml

    from aci.config import from_dict
    from aci.graph import Graph
    from aci.random_graphs import network_dict, random_graph

    A, pinning = random_graph(n_agents, seed=seed, pinned=1, max_in_degree=3, cycles=True)
    base = yaml.safe_load((ROOT / CONFIGS["extrapolation"]).read_text())
    net = network_dict(A, pinning, seed=seed)
    cfg = {k: v for k, v in base.items() if k not in ("name", "graph", "agents")}
    cfg.update(name=f"random_{n_agents}_extended", graph=net["graph"], agents=net["agents"])
    d = cfg["agent_defaults"]
    d["basis"] = {"kind": "quadratic", "cross_terms": True, "support": "extended"}
    d["critic"]["initial_weights"] = d["actor"]["initial_weights"] = "cooperative"
    graph = Graph(A, pinning, supports="extended")
    m_max = max((2 * len(graph.support(i))) * (2 * len(graph.support(i)) + 1) // 2 for i in range(n_agents))
    cfg["extrapolation"]["n_points"] = max(150, math.ceil(1.5 * m_max))
    cfg["solver"].update(compile=False, startup_duration=0.0)
    cfg["log"] = {"tensorboard": False}
    return from_dict(cfg), m_max


def extended(repeats: int) -> int:
    """``--extended``: the directional derivatives against the full jacobian (module docstring)."""
    six = load_config(ROOT / "configs" / "six_agents_extended.yaml", ["solver.compile=false", "scenarios.count=1"])
    cases = {"six_agents_extended": six, "random_10_extended": extended_random_config()[0]}
    lines = [f"extended support, eager, one scenario, best of {repeats}, timed in turn", "",
             "| network | max K | max M | P | RHS: jacobian ms | RHS: directional ms | RHS speed-up | "
             "points: jacobian ms | points: directional ms | points speed-up |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    with torch.no_grad():
        for name, cfg in cases.items():
            ex = build(cfg)
            loop, y = ex.loop, ex.initial_state
            t = torch.zeros((), dtype=y.dtype)
            parts = loop.layout.unpack(y)
            best = {}
            for _ in range(repeats):
                for directional in (False, True):
                    loop.directional = directional
                    for what in ("rhs", "points"):
                        start = time.perf_counter()
                        if what == "rhs":
                            loop(t, y)
                        else:
                            loop.evaluate_at_points(parts)
                        key = (what, directional)
                        best[key] = min(best.get(key, float("inf")), time.perf_counter() - start)
            K = loop.graph.max_neighbourhood
            lines.append(
                f"| {name} | {K} | {loop.n_basis} | {cfg.extrapolation.n_points} | "
                f"{best['rhs', False] * 1e3:.1f} | {best['rhs', True] * 1e3:.1f} | "
                f"{best['rhs', False] / best['rhs', True]:.1f}x | {best['points', False] * 1e3:.0f} | "
                f"{best['points', True] * 1e3:.0f} | {best['points', False] / best['points', True]:.1f}x |")
    print("\n".join(lines))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scenarios", type=int, default=1)
    p.add_argument("--extended", action="store_true",
                   help="time the extended support with and without the full basis jacobian")
    args = p.parse_args(argv)
    if args.extended:
        return extended(args.repeats)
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
