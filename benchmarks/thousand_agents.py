"""Write the config of issue 29's thousand-agent run (benchmarks/large_networks.py's network and method).

Usage (from the repository root)::

    PYTHONPATH=$PWD python -m benchmarks.thousand_agents runs/thousand_agents.yaml [--agents 1000]
        [--support neighbourhood] [--record-every 0.2] [--duration 30]
    OMP_NUM_THREADS=1 /usr/bin/time -v python -m aci.train --config runs/thousand_agents.yaml \\
        --out runs/thousand_agents --no-figures

Records every 0.2 s (151 records of 30 s), no TensorBoard. The stability gate is on
(``extrapolation.stability_gate: true``, ``--no-gate`` for the run without it): the graph's
529-agent strongly connected component takes the gate's joint step with ARPACK's rightmost
eigenvalue (``gate_joint_above``, ``gate_sparse_above``; docs/method.md#stability-gate).
Without the gate the run does not reach consensus (max ``||x_i(30)||`` = 1.56;
docs/results/random-graphs.md#a-thousand-agents).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.large_networks import config_dict  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--agents", type=int, default=1000)
    p.add_argument("--support", default="neighbourhood")
    p.add_argument("--record-every", type=float, default=0.2)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--no-gate", action="store_true", help="without the stability gate")
    args = p.parse_args(argv)
    support = int(args.support) if args.support.isdigit() else args.support
    cfg = config_dict(args.agents, support=support, duration=args.duration, record_every=args.record_every,
                      chunk=max(1.0, args.record_every))
    cfg["extrapolation"]["stability_gate"] = not args.no_gate
    if not args.no_gate:
        # the settings for a new graph (docs/extending.md, section 8): the gate, not a projection
        # ball, keeps the policies stabilising; on this graph the ball of 100 never acts (final
        # ||Wa_i|| <= 10.7). --no-gate keeps the ball, as the run without the gate was measured
        cfg["agent_defaults"]["actor"]["bound"] = float("inf")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(yaml.safe_dump(cfg, sort_keys=False, default_flow_style=None))
    print(f"wrote {args.out}: {args.agents} agents, support {support}, "
          f"{cfg['extrapolation']['n_points']} points, stability gate {'off' if args.no_gate else 'on'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
