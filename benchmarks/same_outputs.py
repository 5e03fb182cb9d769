"""Whether two run directories hold the same outputs: every array of ``trajectory.npz`` bitwise, and
every key of ``summary.json`` but the wall time.

Usage (a change that must keep the main job's outputs, against a worktree of the commit before it)::

    git worktree add /tmp/before COMMIT
    (cd /tmp/before && python -m aci.train --config configs/five_agents.yaml --out /tmp/run_before --no-figures --quiet)
    python -m aci.train --config configs/five_agents.yaml --out /tmp/run_after --no-figures --quiet
    python -m benchmarks.same_outputs /tmp/run_before /tmp/run_after
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

VARYING = ("wall_time_s",)
"""``summary.json`` keys that differ between two runs of the same config (timing)."""


def differences(a: Path, b: Path) -> list[str]:
    """What differs between the run directories ``a`` and ``b`` (empty: the same outputs)."""
    out = []
    with np.load(Path(a) / "trajectory.npz") as x, np.load(Path(b) / "trajectory.npz") as y:
        if sorted(x.files) != sorted(y.files):
            out.append(f"trajectory.npz keys: {sorted(x.files)} != {sorted(y.files)}")
        for k in sorted(set(x.files) & set(y.files)):
            u, v = x[k], y[k]
            if u.dtype != v.dtype or u.shape != v.shape or u.tobytes() != v.tobytes():
                out.append(f"trajectory.npz {k}: differs")
    sa = json.loads((Path(a) / "summary.json").read_text())
    sb = json.loads((Path(b) / "summary.json").read_text())
    out += [f"summary.json {k}: {sa.get(k)!r} != {sb.get(k)!r}" for k in sorted(set(sa) | set(sb))
            if k not in VARYING and sa.get(k) != sb.get(k)]
    return out


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    found = differences(*map(Path, args))
    for line in found:
        print(line)
    if not found:
        print(f"same outputs: every array of trajectory.npz bitwise, summary.json but {', '.join(VARYING)}")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
