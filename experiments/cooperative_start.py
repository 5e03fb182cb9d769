"""The cooperative start against the per-agent LQR start on random graphs (issue 27).

Usage::

    python experiments/cooperative_start.py [--graphs 50] [--seed 0] [--out runs/cooperative_start.json]

Draws ``--graphs`` graphs (:func:`aci.random_graphs.random_graph`): 4-10 agents, 1-3 pinned (at
most ``n - 2``, so a cycle fits), in-degree at most 3, depth free; the first half with a cycle
among unpinned agents (``cycles=True``), the second half acyclic (``cycles=False``). On each, the
paper's agents (docs/method.md#agent) with ``Q_ij = 0.5 I`` on every edge and full quadratic
bases (:func:`aci.random_graphs.network_dict`), started from ``initial_weights: lqr`` and from
``cooperative``. Reported: the linearised check of ``python -m aci.check`` (the largest real part
of the autograd Jacobian of the true loop at the origin under the initial policies; admissible
when below 0) for each start, and the fraction of graphs where each passes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aci.check import ADMISSIBLE_MARGIN, linearised_eigenvalues  # noqa: E402
from aci.config import from_dict  # noqa: E402
from aci.random_graphs import network_dict, random_graph  # noqa: E402

STARTS = ("lqr", "cooperative")


def draw_graphs(count: int, seed: int):
    """``count`` (parameters, adjacency, pinning), the first half with cycles, the rest acyclic."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        n = int(rng.integers(4, 11))
        params = dict(n_agents=n, pinned=int(rng.integers(1, min(3, n - 2) + 1)), max_in_degree=3,
                      cycles=k < count // 2, seed=int(rng.integers(2**32)))
        out.append((params, *random_graph(**params)))
    return out


def compare(count: int = 50, seed: int = 0) -> dict:
    rows = []
    for params, A, pin in draw_graphs(count, seed):
        row = {**params, "edges": int(A.sum())}
        for start in STARTS:
            cfg = from_dict(network_dict(A, pin, q_neighbours=0.5, initial_weights=start))
            row[start] = float(linearised_eigenvalues(cfg).real.max())
        rows.append(row)
    summary = {}
    for label, pick in (("all", lambda r: True), ("cycles", lambda r: r["cycles"]),
                        ("acyclic", lambda r: not r["cycles"])):
        chosen = [r for r in rows if pick(r)]
        summary[label] = {"graphs": len(chosen),
                          **{f"{s}_passes": sum(r[s] < ADMISSIBLE_MARGIN for r in chosen) / len(chosen)
                             for s in STARTS}}
    return {"graphs": rows, "summary": summary}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--graphs", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="write the rows and summary as JSON")
    args = p.parse_args(argv)
    result = compare(args.graphs, args.seed)
    print(f"{'n':>3} {'pinned':>6} {'edges':>5} {'cycles':>6} {'lqr':>9} {'cooperative':>11}")
    for r in result["graphs"]:
        print(f"{r['n_agents']:>3} {r['pinned']:>6} {r['edges']:>5} {str(r['cycles']):>6} "
              f"{r['lqr']:>+9.4f} {r['cooperative']:>+11.4f}")
    for label, s in result["summary"].items():
        print(f"{label}: {s['graphs']} graphs; lqr admissible {s['lqr_passes']:.0%}, cooperative "
              f"{s['cooperative_passes']:.0%}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
