"""Linear agents on networks with known answers: learnt critics against their Riccati solutions.

Usage::

    python experiments/linear_networks.py --out runs/linear_networks      # ~2-4 min on 2 cores

Every agent is either pinned with no in-neighbours or hears only such agents
(docs/method.md#known-answers); then each agent's value is ``E_i' P_i E_i`` with ``P_i`` the
stabilising solution of a Riccati equation on its stacked errors (:func:`aci.oracle
.known_answer_weights`, scipy). Networks: a star (agent 1 pinned; 2, 3, 4 hear it) and a
two-level tree (agents 1, 2 pinned; 3 hears 1; 4 hears 1 and 2; 5 hears 2). Agents
``x' = A x + B u`` with ``A = [[0, 1], [-1, 0.5]]`` (unstable: eigenvalues 0.25 +- 0.97i),
``B = [0, 1]'``, ``Q_ii = I``, ``Q_ij = 0.5 I``, ``R = 1``, full quadratic bases, the LQR start.

Methods, on the same start: the seed's (probe on for 10 s, eta_c = 2, gamma(0) = 20 I with a
reset floor of 5, eta_a = 0.5; the former five-agent defaults' critic) and extrapolation with the
true drift (no probe, the evaluation update, eta_a = 0.5). Reported per network and method: the
largest |Wc_i - W_i*| over agents and weights, and per agent.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aci.api import run  # noqa: E402
from aci.config import from_dict  # noqa: E402
from aci.experiment import build  # noqa: E402
from aci.oracle import LinearNetwork, known_answer_weights  # noqa: E402

A = [[0.0, 1.0], [-1.0, 0.5]]
B = [[0.0], [1.0]]
NETWORKS = {
    "star": ([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], [1, 0, 0, 0]),
    "two-level tree": ([[0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [1, 1, 0, 0, 0],
                        [0, 1, 0, 0, 0]], [1, 1, 0, 0, 0]),
}
X0 = [[1.0, -1.0], [-1.5, 0.5], [2.0, 1.0], [-0.5, -2.0], [1.5, 1.5]]


def network_config(adjacency, pinning, method: str, duration: float) -> dict:
    N = len(pinning)
    agents = {i + 1: {"x0": X0[i], "Q_neighbours": {j + 1: 0.5 for j in range(N) if adjacency[i][j]}}
              for i in range(N)}
    raw = {"name": "linear", "graph": {"adjacency": adjacency, "pinning": pinning},
           "dynamics": {"kind": "linear", "A": A, "B": B},
           "solver": {"method": "split_rk4", "step_size": 1e-3, "startup_duration": 0.0,
                      "duration": duration, "record_every": 0.01, "compile": "auto"},
           "log": {"tensorboard": False},
           "agent_defaults": {"basis": {"kind": "quadratic", "cross_terms": True},
                              "critic": {"initial_weights": "lqr", "eta_c": 2.0,
                                         "initial_gain": 20.0, "reset_floor": 5.0},
                              "actor": {"initial_weights": "lqr", "eta_a": 0.5}},
           "agents": agents}
    if method == "seed":
        raw["identifier"] = {"kind": "dnn"}
        raw["probe"] = {"amplitude": 1.0, "off_after": 10.0, "shift": 1.0}
    else:
        raw["identifier"] = {"kind": "exact"}
        raw["probe"] = {"amplitude": 0.0}
        raw["extrapolation"] = {"enabled": True, "n_points": 50, "box": 1.0}
        raw["agent_defaults"]["critic"]["reset_floor"] = 0.0
    return raw


def evaluate(name, adjacency, pinning, method, args) -> dict:
    cfg = from_dict(network_config(adjacency, pinning, method, args.duration))
    out = args.out / f"{name.replace(' ', '_')}_{method}"
    summary = run(cfg, out, quiet=True, figures=False).summary
    ex = build(cfg)
    net = LinearNetwork.from_loop(ex.loop)
    errors = []
    for a in summary["agents"]:
        i = a["agent"] - 1
        truth = known_answer_weights(net, i, cross_terms=True)
        errors.append(float(np.abs(np.array(a["critic_weights"]) - truth).max()))
    return {"network": name, "method": method, "status": summary["status"],
            "max_error": max(errors), "per_agent": errors}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/linear_networks"))
    p.add_argument("--duration", type=float, default=30.0)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [evaluate(name, *net, method, args) for name, net in NETWORKS.items()
            for method in ("extrapolation", "seed")]
    lines = ["| network | method | status | max abs(Wc - W*) | per agent |", "|---|---|---|---|---|"]
    for r in rows:
        per = ", ".join(f"{e:.1e}" for e in r["per_agent"])
        lines.append(f"| {r['network']} | {r['method']} | {r['status']} | {r['max_error']:.2e} | {per} |")
    text = "\n".join(lines)
    (args.out / "table.md").write_text(text + "\n")
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
