"""Benchmark on random pinned digraphs (aci.random_graphs): consensus, lasting stability, costs.

Usage::

    python experiments/random_graphs.py --out runs/random_graphs                   # 50 graphs x 5 starts
    python experiments/random_graphs.py --out runs/random_graphs --graphs 2 --duration 5   # quick
    python experiments/random_graphs.py --out runs/random_graphs_seed --method seed --graphs 10
    python experiments/random_graphs.py --out runs/g44 --only 44 --step 0.01 --set extrapolation.box=2

Graphs: graph ``k`` (k = 0, 1, ...) is :func:`aci.random_graphs.random_graph` with ``seed = k``,
``4 + k % 7`` agents, ``1 + k % 3`` pinned (at most N - 2), in-degree at most 3, and a requested
directed cycle among the unpinned agents for two graphs in three (``k % 3 != 2``; the others
leave cycles to the random extra edges). Agents: the paper's (docs/method.md#agent), ``Q_ii = I``,
``R_i = 1``, ``Q_ij = 0.5 I`` on every edge, the cooperative start (``initial_weights:
cooperative``, aci/admissible.py) for critic and actor.

Methods (``--method``):

- ``extrapolation`` (the recommended any-graph settings): configs/five_agents_extrapolation.yaml's
  solver, extrapolation and gains (policy evaluation at ``around_state`` points every 0.1 s, box 1,
  ``eta_a = 0.2``, exact drift, no probe), with every critic over its agent's extended
  neighbourhood (``basis.support: extended``), ``n_points = max(150, ceil(1.5 max_i M_i))``
  (the least squares needs more points than features) and the stability-gated actor
  (``extrapolation.stability_gate: true``, aci/stability_gate.py; ``--set
  extrapolation.stability_gate=false`` for the ungated method). ``--step`` sets RK4's step (default
  1e-3, that config's).
- ``seed``: configs/five_agents.yaml's settings (the seed's method: DNN identifier, probe, the
  flowing critic and actor, split_rk4 at 5e-4), same graphs, starts, Q and start.

Each graph runs as one batch of ``--starts`` scenarios, every start uniform in ``[-3, 3]^2`` per
agent (scenario 0's ``x0`` drawn by :func:`aci.random_graphs.network_dict` from the graph's seed,
the others by ``scenarios.initial_state: uniform``). Per (graph, start) it records: the largest
``||x_i(t)||`` over agents and the records with ``t`` in ``[--window, T]`` (lasting consensus: below
0.01), whether it diverged, the time to consensus (the first record after which max_i ||x_i|| stays
below 0.01), the total cost ``sum_i J_i`` (the integral of ``r_i``), and the linearised closed
loop's largest real part at the origin under the final actor weights (aci.check's
``linearised_jacobian`` with the final weights as initial weights). Results go to
``OUT/graph_KK.json`` (one per graph: a graph whose file exists is skipped, so an interrupted
benchmark resumes), ``OUT/results.json`` and ``OUT/table.md``; run directories to
``OUT/runs/graph_KK`` (``--keep-trajectories N`` keeps the trajectories of the first N graphs for
the gauge, and deletes the others').
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _common import time_to_consensus  # noqa: E402

from aci.api import run  # noqa: E402
from aci.check import largest_stable_step, linearised_eigenvalues  # noqa: E402
from aci.config import from_dict  # noqa: E402
from aci.graph import Graph  # noqa: E402
from aci.random_graphs import has_cycle, network_dict, random_graph  # noqa: E402
from aci.raw import apply_overrides  # noqa: E402
from aci.solver import method_class  # noqa: E402
from aci.trajectory import Trajectory  # noqa: E402

TOLERANCE = 0.01
METHODS = {"extrapolation": "configs/five_agents_extrapolation.yaml", "seed": "configs/five_agents.yaml"}


def graph_of(k: int) -> dict:
    """Graph ``k``'s generator parameters, adjacency and pinning (module docstring)."""
    n = 4 + k % 7
    pinned = min(1 + k % 3, n - 2)
    cycles = True if k % 3 != 2 else None
    A, pin = random_graph(n, seed=k, pinned=pinned, max_in_degree=3, cycles=cycles)
    unpinned = np.flatnonzero(pin == 0)
    return {"graph": k, "n_agents": n, "pinned": pinned, "cycles_requested": cycles,
            "unpinned_cycle": bool(has_cycle(A, unpinned)), "max_in_degree": int((A > 0).sum(1).max()),
            "adjacency": A, "pinning": pin}


def features(support_size: int, n: int = 2) -> int:
    """M_i of the full quadratic basis over ``support_size`` agents of ``n`` states."""
    d = support_size * n
    return d * (d + 1) // 2


def config_dict(g: dict, method: str, *, starts: int, duration: float, step: float | None,
                record_every: float, overrides: list[str] = ()) -> dict:
    """The config dict of graph ``g`` for ``method`` (module docstring), then ``overrides``
    (``a.b=value``, as ``--set`` of ``python -m aci.train``)."""
    base = yaml.safe_load((ROOT / METHODS[method]).read_text())
    net = network_dict(g["adjacency"], g["pinning"], q_neighbours=0.5, x0_spread=3.0, seed=g["graph"],
                       name=f"random_graph_{g['graph']:02d}_{method}")
    cfg = {k: copy.deepcopy(v) for k, v in base.items() if k not in ("name", "graph", "agents", "scenarios")}
    cfg.update(name=net["name"], seed=0, graph=net["graph"], agents=net["agents"])
    d = cfg["agent_defaults"]
    d["basis"] = {"kind": "quadratic", "cross_terms": True}
    for part in ("critic", "actor"):
        d[part]["initial_weights"] = "cooperative"
    if method == "extrapolation":
        d["basis"]["support"] = "extended"
        graph = Graph(g["adjacency"], g["pinning"], supports=["extended"] * g["n_agents"])
        m_max = max(features(len(graph.support(i))) for i in range(g["n_agents"]))
        cfg["extrapolation"]["n_points"] = max(150, math.ceil(1.5 * m_max))
        cfg["extrapolation"]["stability_gate"] = True  # aci/stability_gate.py: graphs 23 and 44 failed without it
        # no projection ball for the actor: the evaluated critics of graphs 6 and 20 reach
        # ||Wc|| ~ 1e3, and an actor held at configs/five_agents_extrapolation.yaml's bound of 100
        # follows the projection, not the critic (an unstable loop stuck at ||x|| ~ 1.5); the
        # gate, not the ball, keeps the policies stabilising
        d["actor"]["bound"] = math.inf
        g["max_features"] = m_max
        if step is not None:
            cfg["solver"]["step_size"] = step
    else:
        # the seed's probe amplitude is per agent on the five-agent network: its common value here
        cfg["probe"]["amplitude"] = 0.3
        if step is not None:
            cfg["solver"]["step_size"] = step
    cfg["solver"].update(duration=duration, record_every=record_every, chunk=5.0)
    cfg["log"] = {"tensorboard": False}
    cfg["scenarios"] = {"count": starts, "initial_state": "uniform", "spread": 3.0, "seed": 1000 + g["graph"]}
    return apply_overrides(cfg, list(overrides)) if overrides else cfg


def final_max_real_part(cfg_dict: dict, traj: Trajectory, scenario: int) -> float:
    """The largest real part of the linearised closed loop at the origin under the final actor
    weights of ``scenario`` (aci.check's test, with those weights as the initial ones)."""
    d = copy.deepcopy(cfg_dict)
    d["scenarios"] = {"count": 1}
    for i, m in enumerate(traj.n_basis):
        w = traj.actor_weights[-1, scenario, i, :m].tolist()
        agent = d["agents"][i + 1]
        # the projection keeps ||Wa|| at the bound to within a step's rate, which the load would
        # refuse as a start; the bound does not enter the linearisation
        agent["actor"] = {"initial_weights": w, "bound": 2.0 * float(np.linalg.norm(w)) + 1.0}
        agent["critic"] = {"initial_weights": w}
    return float(linearised_eigenvalues(from_dict(d)).real.max())


AUTO_STEP_CAP = 0.01
"""``--step auto``'s largest step (s): the step the benchmark's first 28 graphs ran at."""


def auto_step(cfg, start_eigenvalues, *, cap: float) -> float:
    """The largest ``cap / 2^k`` at most half the largest step that keeps every mode of the
    start's linearised loop stable (:func:`aci.check.largest_stable_step`; the half is a margin
    for the faster modes of the learnt policies). With the cap at 0.01 s every such step divides
    the benchmark's record interval (0.1 s) and its evaluations' (0.1 s); the config's load
    refuses one that would not."""
    h_max = largest_stable_step(method_class(cfg.solver.method).state_stages, start_eigenvalues)
    if not h_max > 0:
        raise ValueError(f"the start has a mode that no step keeps stable (largest stable step {h_max})")
    step = cap
    while step > 0.5 * h_max:
        step /= 2
    return step


def run_graph(k: int, args) -> dict:
    g = graph_of(k)
    cfg_dict = config_dict(g, args.method, starts=args.starts, duration=args.duration,
                           step=None if args.step == "auto" else args.step,
                           record_every=args.record_every, overrides=args.set)
    cfg = from_dict(cfg_dict)
    start_eig = linearised_eigenvalues(cfg)
    start_real = float(start_eig.real.max())
    if args.step == "auto":  # the step is all that changes
        cfg_dict["solver"]["step_size"] = auto_step(cfg, start_eig, cap=AUTO_STEP_CAP)
        cfg = from_dict(cfg_dict)
    out = args.out / "runs" / f"graph_{k:02d}"
    t0 = time.perf_counter()
    summary = run(cfg, out, quiet=True, figures=False, overwrite=True).summary  # a rerun redoes the graph
    wall = time.perf_counter() - t0
    if summary["status"] == "interrupted":  # SIGTERM or SIGINT: stop here, the graph's file unwritten
        raise SystemExit(f"graph {k}: interrupted at t = {summary['duration']:.2f} s; run again to redo it")
    traj = Trajectory.load(out / "trajectory.npz")
    per = summary["scenarios"]["per_scenario"] if "scenarios" in summary else None
    norms = np.linalg.norm(traj.x, axis=-1)  # (T, B, N)
    window = traj.times >= args.window - 1e-9
    ttc = time_to_consensus(traj)
    starts = []
    for b in range(args.starts):
        diverged = bool(per[b]["diverged"]) if per else bool(summary["diverged"])
        late = float(np.nanmax(norms[window, b])) if window.any() else math.nan
        starts.append({
            "start": b, "x0": traj.x[0, b].tolist(), "diverged": diverged,
            "max_norm_window": late if not diverged else math.inf,
            "lasting_consensus": (not diverged) and late < TOLERANCE,
            "final_max_norm": float(norms[-1, b].max()),
            "failed_agents": [i + 1 for i in range(g["n_agents"]) if not norms[-1, b, i] < TOLERANCE],
            "time_to_consensus": float(ttc[b]),
            "total_cost": float(traj.cost[-1, b].sum()),
            "final_max_real_part": final_max_real_part(cfg_dict, traj, b) if not diverged else math.nan,
        })
    if k >= args.keep_trajectories:
        (out / "trajectory.npz").unlink(missing_ok=True)
    result = {k2: v for k2, v in g.items() if k2 not in ("adjacency", "pinning")}
    result.update(adjacency=g["adjacency"].tolist(), pinning=g["pinning"].tolist(),
                  n_points=cfg_dict.get("extrapolation", {}).get("n_points"),
                  step_size=cfg.solver.step_size, start_max_real_part=start_real,
                  wall_time_s=wall, run_dir=str(out), starts=starts)
    return result


def table(results: list[dict], method: str, window: float) -> str:
    pairs = [s for r in results for s in r["starts"]]
    n = len(pairs)
    lasting = sum(s["lasting_consensus"] for s in pairs)
    diverged = sum(s["diverged"] for s in pairs)
    stable = sum(s["final_max_real_part"] <= -0.05 for s in pairs)
    ttc = [s["time_to_consensus"] for s in pairs if math.isfinite(s["time_to_consensus"])]
    lines = [f"method `{method}`: {len(results)} graphs, {n} (graph, start) pairs; "
             f"{sum(r['unpinned_cycle'] for r in results)} graphs with a cycle among unpinned agents",
             "",
             f"- lasting consensus (max_i ||x_i(t)|| < {TOLERANCE} for every record in [{window:g}, T]): "
             f"{lasting}/{n} ({lasting / n:.1%})",
             f"- diverged: {diverged}/{n}",
             f"- final linearised max real part <= -0.05: {stable}/{n}; largest "
             f"{np.nanmax([s['final_max_real_part'] for s in pairs] + [-math.inf]):.3f} (diverged starts have none)",
             f"- start (cooperative) linearised max real part: largest "
             f"{max(r['start_max_real_part'] for r in results):.3f} (aci.check accepts it below 0)",
             f"- time to consensus (s): median {np.median(ttc) if ttc else math.nan:.2f}, "
             f"max {max(ttc, default=math.nan):.2f} over the {len(ttc)} that reached it",
             f"- wall time: {sum(r['wall_time_s'] for r in results):.0f} s in all",
             "",
             "| graph | N | pinned | cycle | max M | P | step (s) | start Re | lasting | diverged | median t_c (s) | "
             "max ||x|| in window | final Re (max) | mean cost | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        s = r["starts"]
        t = [x["time_to_consensus"] for x in s if math.isfinite(x["time_to_consensus"])]
        costs = [x["total_cost"] for x in s if not x["diverged"]]
        lines.append(
            f"| {r['graph']} | {r['n_agents']} | {r['pinned']} | {'yes' if r['unpinned_cycle'] else 'no'} | "
            f"{r.get('max_features', '')} | {r['n_points'] or ''} | {r.get('step_size', math.nan):g} | "
            f"{r['start_max_real_part']:.3f} | "
            f"{sum(x['lasting_consensus'] for x in s)}/{len(s)} | {sum(x['diverged'] for x in s)}/{len(s)} | "
            f"{np.median(t) if t else math.inf:.2f} | {max(x['max_norm_window'] for x in s):.1e} | "
            f"{np.nanmax([x['final_max_real_part'] for x in s]) if costs else math.nan:.3f} | "
            f"{np.mean(costs) if costs else math.nan:.2f} | {r['wall_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


def _step(text: str):
    return text if text == "auto" else float(text)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--graphs", type=int, default=50, help="graphs 0..G-1")
    p.add_argument("--first", type=int, default=0, help="start at this graph")
    p.add_argument("--only", type=int, nargs="*", help="run just these graphs")
    p.add_argument("--starts", type=int, default=5)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--window", type=float, default=30.0, help="lasting consensus over [window, T]")
    p.add_argument("--method", choices=sorted(METHODS), default="extrapolation")
    p.add_argument("--step", type=_step, default=None,
                   help="RK4 step (default: the method's config); 'auto': per graph, the largest "
                        f"{AUTO_STEP_CAP:g} / 2^k within half the start's stable step (auto_step)")
    p.add_argument("--record-every", type=float, default=0.1)
    p.add_argument("--report", action="store_true", help="only tabulate the graphs' files in OUT")
    p.add_argument("--keep-trajectories", type=int, default=10)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key of every graph (as aci.train's --set), e.g. actor.eta_a")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    todo = [] if args.report else args.only if args.only else list(range(args.first, args.graphs))
    for k in todo:
        path = args.out / f"graph_{k:02d}.json"
        if path.exists():
            continue
        result = run_graph(k, args)
        path.write_text(json.dumps(result, indent=1))
        s = result["starts"]
        print(f"graph {k}: N={result['n_agents']} cycle={result['unpinned_cycle']} "
              f"lasting {sum(x['lasting_consensus'] for x in s)}/{len(s)} diverged {sum(x['diverged'] for x in s)} "
              f"final Re {[round(x['final_max_real_part'], 3) for x in s]} wall {result['wall_time_s']:.0f} s",
              flush=True)
    results = [json.loads(p.read_text()) for p in sorted(args.out.glob("graph_*.json"))]
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    text = table(results, args.method, args.window)
    (args.out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
