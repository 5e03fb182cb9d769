"""Learnt critics against the Nash oracle on linear networks (issue 32; docs/nash.md#learning).

Usage::

    python experiments/nash_learning.py [--duration 30] [--starts 3] [--box 0.1] [--quick]
        [--out runs/nash_learning]

Linear networks of the paper's agent linearised at the origin (``A = [[-1, 1], [-0.5, 4]]``,
``B = [0, 3]'``: open-loop unstable, eigenvalues 3.89 and -0.89), each with a cycle between
unpinned agents or three levels (:func:`aci.random_graphs.random_graph`, ``Q_ij = 0.5 I`` on every
edge, ``Q_ii = I``, ``R_i = 1``). Each is learnt with the extrapolation settings of
configs/five_agents_extrapolation.yaml (exact drift, no probe, ``around_state`` points redrawn
every 0.1 s, the critic set by least squares at the points (``update: evaluation``), the actor
following at ``eta_a = 0.2``, RK4 at 1 ms) in a small box (``--box``, default 0.1), with more
points than the largest basis has features, from the cooperative start (aci/admissible.py), for
``--starts`` initial states uniform in ``[-2, 2]^2`` per agent (one batch), twice: every basis
over the agent's neighbourhood (the paper's) and over its extended neighbourhood
(``basis.support: extended``).

For every agent and start: the largest ``|Wc_i(T) - W_i^N|``, ``W_i^N`` the Nash value of the
network (:func:`aci.nash.solve_nash`) projected onto the same basis (:func:`aci.nash.project_value`,
coefficient matching), and that projection's residual (0: the basis holds the value). Where the
residual is 0 the learnt critic should reach ``W_i^N``; where it is not, the critic fits the best
value its basis has for the policies it evaluates, which is not the projection of the Nash value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import run_config, write  # noqa: E402

from aci.admissible import agent_nash, nash_start  # noqa: E402
from aci.basis import build_basis  # noqa: E402
from aci.config import from_dict  # noqa: E402
from aci.graph import Graph  # noqa: E402
from aci.random_graphs import graph_depth, has_cycle, network_dict, random_graph  # noqa: E402

A = [[-1.0, 1.0], [-0.5, 4.0]]
B = [[0.0], [3.0]]
# (name, random_graph parameters): three with a cycle between unpinned agents, two acyclic with
# three levels, and one with both; seeds fixed so that the graphs are the table's.
NETWORKS = [
    ("cycle-4a", dict(n_agents=4, seed=1, pinned=1, max_in_degree=2, cycles=True)),
    ("cycle-4b", dict(n_agents=4, seed=5, pinned=1, max_in_degree=2, cycles=True)),
    ("cycle-5", dict(n_agents=5, seed=3, pinned=1, max_in_degree=2, cycles=True)),
    ("chain-4", dict(n_agents=4, seed=2, pinned=1, max_in_degree=2, depth=3, cycles=False)),
    ("deep-5", dict(n_agents=5, seed=7, pinned=2, max_in_degree=2, depth=3, cycles=False)),
    ("cycle-deep-5", dict(n_agents=5, seed=11, pinned=1, max_in_degree=2, depth=3, cycles=True)),
]
SUPPORTS = ("neighbourhood", "extended")


def network_config(params: dict, support: str, args) -> dict:
    adjacency, pinning = random_graph(**params)
    raw = network_dict(adjacency, pinning, dynamics={"kind": "linear", "A": A, "B": B},
                       initial_weights="cooperative", name="nash_learning")
    raw["agent_defaults"]["basis"]["support"] = support
    raw["agent_defaults"]["actor"]["eta_a"] = 0.2
    raw["agent_defaults"]["actor"]["bound"] = 100.0
    raw["identifier"] = {"kind": "exact"}
    raw["probe"] = {"amplitude": 0.0}
    raw["solver"] = {"method": "rk4_fused", "step_size": 1e-3, "startup_duration": 0.0,
                     "duration": args.duration, "record_every": 0.1, "chunk": 1.0,
                     "compile": not args.quick}
    raw["log"] = {"every": 1}
    raw["extrapolation"] = {"enabled": True, "points": "around_state", "n_points": 50,
                            "box": args.box, "redraw_every": 0.1, "update": "evaluation"}
    cfg = from_dict(raw)
    graph = Graph.from_config(cfg)
    D = max(2 * len(graph.support(i)) for i in range(graph.n_agents))  # the largest E_i
    raw["extrapolation"]["n_points"] = max(50, D * (D + 1))  # twice the full quadratic basis' D (D + 1) / 2
    return raw


def describe(params: dict) -> str:
    adjacency, pinning = random_graph(**params)
    unpinned = np.flatnonzero(np.asarray(pinning) == 0)
    edges = ", ".join(f"{j + 1}->{i + 1}" for i, j in zip(*np.nonzero(adjacency), strict=True))
    return (f"pinned {[int(k) + 1 for k in np.flatnonzero(pinning)]}; edges {edges}; depth "
            f"{graph_depth(adjacency, pinning):g}; cycle between unpinned agents: "
            f"{has_cycle(adjacency, unpinned) if len(unpinned) else False}")


def study(name: str, params: dict, support: str, args) -> dict:
    raw = network_config(params, support, args)
    cfg = from_dict(raw)
    graph = Graph.from_config(cfg)
    nash = nash_start(cfg, graph)
    rng = np.random.default_rng(params["seed"])
    x0 = rng.uniform(-2, 2, (args.starts, graph.n_agents, 2))
    traj, result, wall = run_config(cfg, batch_x0=x0, seeds=list(range(args.starts)))
    agents = []
    for i, agent in enumerate(cfg.agents):
        hood = graph.support(i)
        basis = build_basis(agent.basis, len(hood), 2)
        projection = agent_nash(cfg, graph, i, basis).projection
        errors = []
        for s in range(args.starts):
            w = traj.critic_weights_of(i, s)[-1]
            errors.append(float(np.abs(w - projection.weights).max()))
        agents.append({"agent": i + 1, "support": [k + 1 for k in hood], "features": len(projection.weights),
                       "value_support": [k + 1 for k in nash.support(i)],
                       "residual": projection.residual, "max_abs_error": errors,
                       "final_state_norm": [float(np.linalg.norm(traj.x[-1, s, i])) for s in range(args.starts)]})
    diverged = [bool(np.isfinite(result.diverged_at[s].item())) for s in range(args.starts)]
    return {"network": name, "support": support, "graph": describe(params),
            "n_points": raw["extrapolation"]["n_points"], "nash_max_real_part": nash.max_real_part,
            "nash_residual": nash.residual,
            "diverged": diverged, "wall_s": wall, "agents": agents}


def table(rows: list) -> str:
    lines = ["| network | support | P | agent | E_i | value support | M_i | projection residual | "
             "max abs(Wc(T) - W^N), per start | max ‖x_i(T)‖ |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for a in r["agents"]:
            errs = ", ".join("diverged" if d else f"{e:.2g}" for e, d in zip(a["max_abs_error"], r["diverged"],
                                                                            strict=True))
            lines.append(f"| {r['network']} | {r['support']} | {r['n_points']} | {a['agent']} | "
                         f"{a['support']} | {a['value_support']} | {a['features']} | {a['residual']:.3g} | "
                         f"{errs} | {max(a['final_state_norm']):.2g} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--starts", type=int, default=3)
    p.add_argument("--box", type=float, default=0.1)
    p.add_argument("--networks", default=",".join(n for n, _ in NETWORKS))
    p.add_argument("--supports", default=",".join(SUPPORTS))
    p.add_argument("--quick", action="store_true", help="eager, for a smoke test")
    p.add_argument("--out", default="runs/nash_learning")
    args = p.parse_args(argv)
    chosen = args.networks.split(",")
    rows = []
    for name, params in NETWORKS:
        if name not in chosen:
            continue
        for support in args.supports.split(","):
            row = study(name, params, support, args)
            rows.append(row)
            worst = max(max(a["max_abs_error"]) for a in row["agents"])
            print(f"{name} {support}: P = {row['n_points']}, diverged {row['diverged']}, worst max abs "
                  f"error {worst:.3g}, wall {row['wall_s']:.0f} s; {row['graph']}", flush=True)
            write(Path(args.out) / "results.md", table(rows) + "\n", rows)  # after every run
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
