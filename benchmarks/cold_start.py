"""What the main job costs on a fresh machine and on a warm one: compile included.

Runs ``python -m aci.train --config CONFIG`` as a user does, in a new process each time, with
``TMPDIR`` set to a directory of its own, so that inductor's default cache
(``$TMPDIR/torchinductor_$USER``) starts empty:

1. **fresh machine**: nothing compiled yet, not even inductor's precompiled headers (two, ~4.5 s
   each; inductor keeps them in the default cache whatever ``TORCHINDUCTOR_CACHE_DIR`` says);
2. **fresh compile cache**: ``TORCHINDUCTOR_CACHE_DIR`` an empty directory, the precompiled
   headers of run 1 kept (what an empty ``TORCHINDUCTOR_CACHE_DIR`` measures on a machine that
   has compiled anything before);
3. **warm**, ``--warm`` times: the default cache as run 1 left it, as every later run finds it.

Each run writes its own run directory; the script checks that their final x, critic and actor
weights agree bit for bit (the cache must not change the numbers).

    OMP_NUM_THREADS=1 python -m benchmarks.cold_start [--config configs/five_agents.yaml] [--warm 2]

Prints, per run: the process's wall time (start to exit: imports, compile, the run, figures,
TensorBoard) and CPU time (its compilers' included: steadier than the wall time on a shared
machine), the run's own wall time (``summary.json``, integration and checkpoints) and the
rest. Nothing compiled is kept in the repository: the cache directories are temporary ones.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def run_main_job(config: str, out: Path, tmp: Path, cache: Path | None = None) -> dict:
    """One main job in a new process whose temporary directory is ``tmp`` and whose inductor
    cache is ``cache`` (``None``: the default one, under ``tmp``)."""
    env = dict(os.environ, TMPDIR=str(tmp), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    env.pop("TORCHINDUCTOR_CACHE_DIR", None)
    if cache is not None:
        env["TORCHINDUCTOR_CACHE_DIR"] = str(cache)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "aci.train", "--config", config, "--out",
                           str(out)], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # its compilers' too (waited-for children of children count)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise SystemExit(f"the main job failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz") as traj:
        final = np.concatenate([traj[k][-1].ravel() for k in ("x", "critic_weights",
                                                              "actor_weights")])
    return {"process_s": wall, "cpu_s": cpu, "run_s": summary["wall_time_s"], "final": final}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/five_agents.yaml")
    parser.add_argument("--warm", type=int, default=2, help="warm runs after the two fresh ones")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="aci-cold-") as tmp:
        machine_tmp = Path(tmp) / "tmp"
        machine_tmp.mkdir()
        runs = [("fresh machine", None), ("fresh compile cache", Path(tmp) / "empty-cache"),
                *((f"warm cache ({i})", None) for i in range(1, args.warm + 1))]
        rows = []
        for i, (label, cache) in enumerate(runs):
            r = run_main_job(args.config, Path(tmp) / f"run{i}", machine_tmp, cache)
            rows.append((label, r))
            print(f"{label}: process {r['process_s']:.1f} s (CPU {r['cpu_s']:.1f} s), run "
                  f"{r['run_s']:.1f} s, outside the run {r['process_s'] - r['run_s']:.1f} s",
                  flush=True)
        first = rows[0][1]["final"]
        same = all(np.array_equal(r["final"], first) for _, r in rows[1:])
        print(f"final states of all runs equal bit for bit: {'yes' if same else 'NO'}")
    print("\n| run | process s | process CPU s | run s (summary.json) | outside the run s |\n"
          "| --- | --- | --- | --- | --- |")
    for label, r in rows:
        print(f"| {label} | {r['process_s']:.1f} | {r['cpu_s']:.1f} | {r['run_s']:.1f} | "
              f"{r['process_s'] - r['run_s']:.1f} |")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
