"""The config of a large learning network: a random pinned digraph of the paper's agents.

Usage::

    python -m benchmarks.large_network --agents 100 --duration 3 --out runs/net100.yaml
    /usr/bin/time -v python -m aci.train --config runs/net100.yaml --out runs/net100 --no-figures --quiet

The graph is :func:`aci.random_graphs.random_graph` (``--seed``, in-degree at most 3, 5% of the
agents pinned, at least one); the agents and their start are :func:`aci.random_graphs.network_dict`'s
(``Q_ij = 0.5 I`` on every edge, the cooperative start); the solver, the extrapolation and the gains
are configs/five_agents_extrapolation.yaml's, its duration replaced by ``--duration``. This is the
network that docs/guide.md#recording measures the run directory and peak memory on.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from aci.random_graphs import network_dict, random_graph  # noqa: E402

BASE = ROOT / "configs" / "five_agents_extrapolation.yaml"


def large_network(n_agents: int, *, duration: float = 3.0, seed: int = 0) -> dict:
    """The config dict (module docstring) of ``n_agents`` agents."""
    pinned = max(1, round(0.05 * n_agents))
    adjacency, pinning = random_graph(n_agents, seed=seed, pinned=pinned, max_in_degree=3)
    net = network_dict(adjacency, pinning, seed=seed, name=f"random_network_{n_agents}")
    base = yaml.safe_load(BASE.read_text())
    cfg = {k: copy.deepcopy(v) for k, v in base.items() if k not in ("name", "graph", "agents")}
    cfg.update(name=net["name"], seed=seed, graph=net["graph"], agents=net["agents"])
    defaults = cfg["agent_defaults"]
    defaults["basis"] = {"kind": "quadratic", "cross_terms": True}
    for part in ("critic", "actor"):
        defaults[part]["initial_weights"] = "cooperative"
    cfg["solver"]["duration"] = duration
    return cfg


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.large_network", description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=100)
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="the YAML file to write")
    args = p.parse_args(argv)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(yaml.safe_dump(large_network(args.agents, duration=args.duration,
                                                           seed=args.seed), sort_keys=False))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
