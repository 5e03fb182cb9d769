"""Learning on large random graphs: the config of the large-network runs, and the cost per agent-step.

Usage (from the repository root)::

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m benchmarks.large_networks [--agents 10 100 1000]
        [--seconds 0.2] [--repeats 3] [--support neighbourhood]

The network of ``N`` agents (:func:`network`): :func:`aci.random_graphs.random_graph` with
``seed = N``, ``max(1, round(0.05 N))`` pinned agents (5%), in-degree at most 3, depth
``min(12, N - pinned + 1)``; the paper's agents, ``Q_ii = I``, ``R_i = 1``, ``Q_ij = 0.5 I`` on
every edge, the cooperative start (:func:`aci.random_graphs.network_dict`; docs/results/random-graphs.md).
The method (:func:`config_dict`): configs/five_agents_extrapolation.yaml's settings (no probe,
policy evaluation at 50 ``around_state`` points every 0.1 s, box 1, ``eta_a = 0.2``) with the
concurrent identifier (``identifier.kind: concurrent``, ``parameter_update: least_squares``, as
the large-network study asks), RK4 at 0.01 s where it is stable (:func:`stable_step`: the deep graphs'
cooperative start is stiff, and RK4 at 0.01 s diverges on the 100-agent graph), and the critic
support ``--support`` (``neighbourhood``, ``extended`` or a number of hops);
``n_points = max(50, ceil(1.5 max_i M_i))``.

Per ``N`` the benchmark reports, from one process, every ``N`` built and compiled first and then
timed in turn, repeat by repeat (best of ``--repeats``):

- ``config``: :func:`aci.config.from_dict` (validation: the graph, every agent's basis and
  initial weights, the cooperative start's Riccati solve and spectrum);
- ``build``: :func:`aci.experiment.build` (graph operators, bases, initial state; the first
  least-squares evaluation at ``t = 0`` included);
- ``compile``: the first ``--seconds`` through :func:`aci.solver.run_simulation` minus a
  warm repeat of them (what tracing and compiling cost);
- ``step``: one RK4 step (no event), per agent, timed over the compiled loop of ten steps
  between two events that the run calls;
- ``points``: one extrapolation event (the redraw and the least-squares evaluation at the
  points, compiled), per agent;
- ``simulated second``: ``run_simulation`` over ``--seconds`` (events, divergence checks and
  records every 0.1 s included), scaled to one simulated second, per agent;
- the state size ``D / N`` (numbers per agent).

The target: per agent-step, N = 1000 at most 1.5x N = 100.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from aci.config import from_dict  # noqa: E402
from aci.graph import Graph  # noqa: E402
from aci.random_graphs import graph_depth, network_dict, random_graph  # noqa: E402

BASE = ROOT / "configs" / "five_agents_extrapolation.yaml"
STEPS = (0.01, 0.005, 0.0025, 0.002, 0.001)
"""RK4 steps that divide the redraw interval and the identifier's window (0.1 s)."""
FEEDBACK = 9.0
"""The paper agent's ``|B K|`` at the origin: ``B = g(0) = [0, 3]'``, ``P = diag(0.5, 1)`` (its
value ``x' P x``), ``K = R^-1 B' P = [0, 3]``, ``B K`` with eigenvalue 9."""


def network(n_agents: int, seed: int | None = None):
    """``(adjacency, pinning)`` of the ``N``-agent graph (module docstring); ``seed`` defaults to ``N``."""
    pinned = max(1, round(0.05 * n_agents))
    depth = min(12, n_agents - pinned + 1)
    return random_graph(n_agents, seed=n_agents if seed is None else seed, pinned=pinned, max_in_degree=3,
                        depth=depth)


def stable_step(adjacency, pinning) -> float:
    """The largest of :data:`STEPS` with ``h c max|lambda(L + G)| |B K| <= 1.5``: the cooperative
    start ``u_i = -c K e_i`` puts the linearised loop's fastest mode near ``c max|lambda| |B K|``
    (``c = 1.05 / (2 min Re lambda(L + G))``), and RK4 is stable on the negative real axis to
    ``|lambda h| = 2.78``. These deep graphs have ``min Re lambda`` ~0.02-0.06, so ``c`` is 8-22
    (1.37 on configs/six_agents_extended.yaml), and RK4 at 0.01 s diverges within 0.1 s on the
    100-agent graph (|x| = 4e6; measured)."""
    from aci.graph import Graph

    lam = np.linalg.eigvals(Graph(adjacency, pinning).pinned_laplacian)
    c = 1.05 / (2 * lam.real.min())
    fastest = c * np.abs(lam).max() * FEEDBACK
    return next((h for h in STEPS if h * fastest <= 1.5), STEPS[-1])


def features(support_size: int, n: int = 2) -> int:
    """``M_i`` of the full quadratic basis over ``support_size`` agents of ``n`` states."""
    d = support_size * n
    return d * (d + 1) // 2


def config_dict(n_agents: int, *, support="neighbourhood", duration: float = 30.0, step: float | None = None,
                record_every: float = 0.1, chunk: float = 1.0, seed: int | None = None,
                scenarios: int = 1) -> dict:
    """The config dict of the ``N``-agent run (module docstring)."""
    A, pinning = network(n_agents, seed)
    base = yaml.safe_load(BASE.read_text())
    net = network_dict(A, pinning, q_neighbours=0.5, x0_spread=3.0, seed=n_agents if seed is None else seed,
                       name=f"random_{n_agents}_agents")
    cfg = {k: copy.deepcopy(v) for k, v in base.items() if k not in ("name", "graph", "agents", "scenarios")}
    cfg.update(name=net["name"], seed=0, graph=net["graph"], agents=net["agents"])
    cfg["identifier"] = {"kind": "concurrent", "parameter_update": "least_squares"}
    d = cfg["agent_defaults"]
    d["basis"] = {"kind": "quadratic", "cross_terms": True, "support": support}
    for part in ("critic", "actor"):
        d[part]["initial_weights"] = "cooperative"
    graph = Graph(A, pinning, supports=[support] * n_agents)
    m_max = max(features(len(graph.support(i))) for i in range(n_agents))
    cfg["extrapolation"]["n_points"] = max(50, math.ceil(1.5 * m_max))
    step = stable_step(A, pinning) if step is None else step
    cfg["solver"].update(step_size=step, duration=duration, record_every=record_every, chunk=chunk)
    cfg["log"] = {"tensorboard": False}
    if scenarios > 1:
        cfg["scenarios"] = {"count": scenarios, "initial_state": "uniform", "spread": 3.0}
    return cfg


def describe(n_agents: int, support="neighbourhood") -> dict:
    """Degree, depth and support sizes of the ``N``-agent graph."""
    A, pinning = network(n_agents)
    graph = Graph(A, pinning, supports=[support] * n_agents)
    sizes = [len(graph.support(i)) for i in range(n_agents)]
    return {"N": n_agents, "pinned": int(pinning.sum()), "max_in_degree": int((A > 0).sum(1).max()),
            "depth": graph_depth(A, pinning), "max_support": max(sizes),
            "max_features": max(features(k) for k in sizes)}


def _best(fn, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def prepare(n_agents: int, *, support="neighbourhood", seconds: float = 0.2) -> dict:
    """Build and compile the ``N``-agent network (module docstring); returns what :func:`time_once`
    times, and the build and compile costs in seconds."""
    from aci.experiment import build
    from aci.solver import Integrator, run_simulation

    A, pinning = network(n_agents)
    start = time.perf_counter()
    cfg = from_dict(config_dict(n_agents, support=support, duration=seconds))
    config_s = time.perf_counter() - start
    start = time.perf_counter()
    ex = build(cfg)
    build_s = time.perf_counter() - start
    loop, y0, s = ex.loop, ex.initial_state, cfg.solver
    integ = Integrator(loop, method=s.method, step_size=s.step_size, compile=True)

    def simulate():
        return run_simulation(loop, y0, duration=seconds, method=s.method, step_size=s.step_size,
                              record_every=0.1, chunk=seconds, integrator=integ,
                              divergence_bound=s.divergence_bound)

    with torch.no_grad():
        start = time.perf_counter()
        result = simulate()
        first_s = time.perf_counter() - start
        if result.any_diverged:
            raise RuntimeError(f"N = {n_agents} diverged: {result.divergence}")
        integ._march(y0, 0, 10, None)
        loop.redraw_points(y0, None, 0.1)
    return {"N": n_agents, "D_per_agent": loop.layout.size / n_agents, "step_size": s.step_size,
            "config_s": config_s, "build_s": build_s, "first_run_s": first_s,
            # the compiled loop of ten RK4 steps between two events, as the run calls it
            "step": lambda: integ._march(y0, 0, 10, None),
            "points": lambda: loop.redraw_points(y0, None, 0.1),  # the event, compiled by the integrator
            "simulate": simulate, "seconds": seconds}


def time_once(case: dict) -> dict:
    """One timing of each quantity of a prepared case: seconds per step, per event, per simulated second."""
    out = {}
    with torch.no_grad():
        for key, scale in (("step", 10), ("points", 1), ("simulate", case["seconds"])):
            start = time.perf_counter()
            case[key]()
            out[key] = (time.perf_counter() - start) / scale
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, nargs="+", default=[10, 100, 1000])
    p.add_argument("--seconds", type=float, default=0.2, help="simulated seconds (a multiple of 0.1)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--support", default="neighbourhood")
    args = p.parse_args(argv)
    support = int(args.support) if args.support.isdigit() else args.support
    torch.set_num_threads(1)
    cases = []
    for n in args.agents:
        cases.append({**describe(n, support), **prepare(n, support=support, seconds=args.seconds)})
        print(f"N = {n}: prepared (config {cases[-1]['config_s']:.1f} s, build {cases[-1]['build_s']:.1f} s, "
              f"first run {cases[-1]['first_run_s']:.1f} s)", flush=True)
    best = [{} for _ in cases]
    for _ in range(args.repeats):  # in turn, repeat by repeat: the machine's load hits every N alike
        for case, b in zip(cases, best, strict=True):
            for key, value in time_once(case).items():
                b[key] = min(b.get(key, math.inf), value)
    rows = []
    for case, b in zip(cases, best, strict=True):
        rows.append({k: v for k, v in case.items() if not callable(v)} | {
            "step_s": b["step"], "points_s": b["points"], "simulated_second_s": b["simulate"],
            "compile_s": case["first_run_s"] - b["simulate"] * case["seconds"]})
    print(f"\nsupport {support}, RK4 at each network's stable_step, best of {args.repeats}, one thread\n")
    print("| N | pinned | depth | max d_i | max M | D / N | h (s) | config s | build s | compile s | "
          "us / agent-step | us / agent-event | ms / agent-simulated-s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        n = r["N"]
        print(f"| {n} | {r['pinned']} | {r['depth']:.0f} | {r['max_in_degree']} | {r['max_features']} | "
              f"{r['D_per_agent']:.0f} | {r['step_size']:g} | {r['config_s']:.1f} | {r['build_s']:.1f} | "
              f"{r['compile_s']:.1f} | "
              f"{r['step_s'] / n * 1e6:.2f} | {r['points_s'] / n * 1e6:.1f} | "
              f"{r['simulated_second_s'] / n * 1e3:.2f} |")
    by_n = {r["N"]: r for r in rows}
    if 100 in by_n and 1000 in by_n:
        for key in ("step_s", "points_s", "simulated_second_s"):
            ratio = (by_n[1000][key] / 1000) / (by_n[100][key] / 100)
            print(f"N = 1000 / N = 100 per agent, {key}: {ratio:.2f}x (target <= 1.5x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
