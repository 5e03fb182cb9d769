"""Command line: ``python -m aci.sweep SWEEP.yaml [--out DIR] [--address ADDR] [--cpus N]``.

A sweep searches ``--set`` keys of an experiment config with Optuna (TPE, or a grid) and runs
its trials, each an ordinary ``aci.train`` run in its own run directory, with Ray Tune. Without
``--address`` it starts Ray on this machine (``ray.init(num_cpus=...)``); with one it joins a
running Ray cluster (``ray start --head`` on one machine, ``ray start --address=HEAD:6379`` on
the others; docs/sweeps.md). Ray and Optuna are the optional extra ``pip install -e '.[sweep]'``.

The sweep file (docs/sweeps.md, configs/sweeps/)::

    name: gain_search
    base: ../five_agents.yaml          # relative to the sweep file
    set: [solver.duration=30, scenarios.count=21]   # fixed overrides of every trial
    space:                             # name -> distribution; the name is a --set key ...
      agents.2.actor.eta_a: {loguniform: [1, 20]}
      eta_c_134:                       # ... or a label with the keys it sets to one value
        keys: [agents.1.critic.eta_c, agents.3.critic.eta_c, agents.4.critic.eta_c]
        loguniform: [1, 40]
    objective: {metric: consensus_minus_divergence, mode: max}
    trials: 48
    algorithm: tpe                     # or grid (every parameter a choice or int)
    points_to_evaluate: [{agents.2.actor.eta_a: 5, eta_c_134: 2}]

The sweep directory (``--out``, default ``runs/sweeps/<name>``) holds ``sweep.yaml`` (the sweep
as run), ``trials/<trial_id>/`` (each trial's run directory with its ``config.yaml``,
``params.json`` and ``summary.json``), ``trials.log`` (:data:`TRIALS_LOG`),
``results.csv`` and ``results.md`` (every trial, sorted by the objective), ``best.yaml`` (the
best trial's resolved config, for ``python -m aci.train --config``) and ``ray/`` (Ray Tune's
experiment state). Running the same command again restores the sweep with Ray Tune
(``Tuner.restore``): finished trials keep their results, unfinished ones run.

Exit status: 0 done (a diverged run is a scored result); 1 some trial raised (listed as
``error``); 2 invalid sweep file, base config or ``--address`` (one message, no traceback);
130 interrupted (rerun the command to resume).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

try:  # Ray is the optional extra `sweep`; without it, main() says how to install it
    from ray.tune import Callback as _Callback
except ImportError:
    _Callback = object

from .config import ConfigError, from_dict
from .console import quiet_ray
from .sweep_spec import Objective, Sweep, SweepError, load_sweep, yaml_text

__all__ = ["Objective", "Sweep", "SweepError", "load_sweep", "main", "run_sweep"]


# ---------------------------------------------------------------------------- the sweep file
# ---------------------------------------------------------------------------- one trial
TRIALS_LOG = "trials.log"
"""One line per event: ``launch`` (the driver starts a trial; ties in the objective go to the
earlier launch), ``run`` (a trial simulates), ``reuse`` (a restored trial whose run had finished
reports it again), ``end`` and ``error``."""


def _log(sweep_dir: Path, line: str) -> None:
    # One short append per line: atomic on a local file system, so concurrent trials interleave
    # whole lines.
    with open(sweep_dir / TRIALS_LOG, "a") as f:
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {line}\n")


def run_trial(params: dict, *, sweep: Sweep, sweep_dir: str) -> None:
    """Ray Tune's function trainable: one aci run of ``params``, reported once with its score.

    The run directory is ``SWEEP_DIR/trials/<trial_id>``. A run that finished there already (its
    summary complete or diverged, for the same config) is reported again, not rerun: a trial
    restored after an interruption between the run's end and its report costs nothing.
    """
    import torch
    from ray import tune

    from .api import run

    torch.set_num_threads(1)  # the trials are the parallelism
    sweep_dir = Path(sweep_dir)
    trial_id = tune.get_context().get_trial_id()
    run_dir = sweep_dir / "trials" / trial_id
    cfg = sweep.trial_config(params)
    summary = _finished_summary(run_dir, cfg)
    if summary is None:
        _log(sweep_dir, f"run {trial_id} on {socket.gethostname()}")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "params.json").write_text(json.dumps(params, indent=2))
        # overwrite: a restored trial's unfinished run is replaced (params.json is kept)
        summary = run(cfg, run_dir, quiet=True, figures=False, overwrite=True, threads=1).summary
    else:
        _log(sweep_dir, f"reuse {trial_id} (its run had finished)")
    score = sweep.objective.score(summary)
    tune.report({"objective": score, "status": summary["status"], "summary": json.dumps(summary),
                 "config_yaml": cfg.to_yaml(), "params_json": json.dumps(params),
                 "hostname": socket.gethostname()})


def _finished_summary(run_dir: Path, cfg) -> dict | None:
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        same = from_dict(yaml.safe_load((run_dir / "config.yaml").read_text())) == cfg
    except (OSError, ValueError, ConfigError):
        return None
    return summary if same and summary.get("status") in ("complete", "diverged") else None


# ---------------------------------------------------------------------------- the results
@dataclass
class TrialRow:
    trial_id: str
    params: dict
    status: str
    objective: float | None = None
    summary: dict | None = None
    error: str | None = None
    """A trial that raised: the exception, first line (its traceback is in Ray's trial dir)."""


def collect(sweep: Sweep, sweep_dir: Path, results=None) -> list[TrialRow]:
    """Every trial of the sweep directory, best first (unfinished and failed ones last).

    ``results`` (Ray's ResultGrid) fills in the config and summary of trials that ran on another
    machine without a shared file system.
    """
    trials_dir = sweep_dir / "trials"
    errors = {}
    for r in results or []:
        if r.error is not None and r.path:
            errors[Path(r.path).name] = f"{type(r.error).__name__}: {r.error}".splitlines()[0]
        m = r.metrics or {}
        if "summary" in m and "trial_id" in m:
            d = trials_dir / m["trial_id"]
            d.mkdir(parents=True, exist_ok=True)
            for name, text in (("summary.json", m["summary"]), ("config.yaml", m["config_yaml"]),
                               ("params.json", m["params_json"])):
                if not (d / name).exists():
                    (d / name).write_text(text)
    rows = []
    for d in sorted(trials_dir.iterdir()) if trials_dir.is_dir() else []:
        try:
            params = json.loads((d / "params.json").read_text())
        except (OSError, ValueError):
            continue
        try:
            summary = json.loads((d / "summary.json").read_text())
        except (OSError, ValueError):
            rows.append(TrialRow(d.name, params, "error" if d.name in errors else "unfinished",
                                 error=errors.get(d.name)))
            continue
        status = summary.get("status", "unknown")
        objective = sweep.objective.score(summary) if status != "interrupted" else None
        rows.append(TrialRow(d.name, params, status if objective is not None else "unfinished",
                             objective, summary))
    sign = -1.0 if sweep.objective.mode == "max" else 1.0
    order = launch_order(sweep_dir)
    rows.sort(key=lambda r: (r.objective is None, sign * r.objective if r.objective is not None
                             else 0.0, order.get(r.trial_id, len(order)), r.trial_id))
    return rows


def _batch_counts(summary: dict | None) -> tuple[str, str]:
    if not summary or "scenarios" not in summary:
        return "", ""
    s = summary["scenarios"]
    B = s["count"]
    return (f"{round(s['consensus_fraction'] * B)}/{B}", f"{round(s['diverged_fraction'] * B)}/{B}")


def _format(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_results(sweep: Sweep, sweep_dir: Path, rows: list[TrialRow]) -> TrialRow | None:
    """``results.csv``, ``results.md`` and ``best.yaml``; returns the best trial."""
    names = [p.name for p in sweep.space]
    header = ["rank", "trial", "objective", "status", *names, "consensus", "diverged",
              "wall_time_s"]
    table = []
    for rank, r in enumerate(rows, 1):
        consensus, diverged = _batch_counts(r.summary)
        table.append([rank if r.objective is not None else "", r.trial_id,
                      "" if r.objective is None else r.objective,
                      r.status if r.error is None else f"error ({r.error})",
                      *(sweep.parameter(n).decode(r.params.get(n)) for n in names),
                      consensus, diverged,
                      "" if r.summary is None else round(r.summary.get("wall_time_s", 0.0), 1)])
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([[yaml_text(v) if isinstance(v, (list, dict)) else v for v in row]
                      for row in table])
    (sweep_dir / "results.csv").write_text(buf.getvalue())
    metric = f"{sweep.objective.metric} ({sweep.objective.mode})"
    done = [r for r in rows if r.objective is not None]
    lines = [f"# Sweep {sweep.name}", "",
             f"{len(done)} of {sweep.trials} trials finished; objective {metric}; algorithm "
             f"{sweep.algorithm}; base {sweep.base}; set {list(sweep.fixed)}.", "",
             "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(_format(v) for v in row) + " |" for row in table]
    best = done[0] if done else None
    if best is not None:
        text = (sweep_dir / "trials" / best.trial_id / "config.yaml").read_text()
        (sweep_dir / "best.yaml").write_text(
            f"# The best trial of sweep {sweep.name}: {best.trial_id}, objective "
            f"{sweep.objective.metric} = {best.objective!r}.\n"
            f"# Its resolved config; rerun with: python -m aci.train --config best.yaml\n{text}")
        overrides = " ".join(f"--set {o}" for o in sweep.trial_overrides(best.params)
                             if o not in sweep.fixed)
        lines += ["", f"Best: trial {best.trial_id} (`best.yaml`), the base config with {overrides}."]
    (sweep_dir / "results.md").write_text("\n".join(lines) + "\n")
    return best


# ---------------------------------------------------------------------------- Ray
def check_address(address: str, timeout: float = 5.0) -> None:
    """Fail fast (SweepError) when ``HOST:PORT`` accepts no connection: ``ray.init`` would retry
    for about a minute. ``auto`` (the cluster this machine belongs to) is left to Ray."""
    if address == "auto":
        return
    target = address.split("://", 1)[-1]
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise SweepError(f"--address: expected HOST:PORT (e.g. 10.0.0.1:6379, the head node's "
                         f"`ray start --head` port) or auto, got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as err:
        raise SweepError(f"--address: no Ray cluster reachable at {address} ({err}); start one "
                         f"with `ray start --head` there, or omit --address to run on this "
                         f"machine") from None


def start_ray(address: str | None, cpus: int | None) -> None:
    import ray

    quiet_ray()

    env = {"OMP_NUM_THREADS": "1"}
    try:
        if address is None:
            ray.init(num_cpus=cpus or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False, runtime_env={"env_vars": env})
        else:
            ray.init(address=address, log_to_driver=False, runtime_env={"env_vars": env})
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise SweepError(f"--address: cannot join the Ray cluster at {address}: {err}") from None


def _tuner(sweep: Sweep, sweep_dir: Path, restore: bool):
    from ray import tune

    trainable = tune.with_parameters(run_trial, sweep=sweep, sweep_dir=str(sweep_dir))
    trainable = tune.with_resources(trainable, {"cpu": 1})
    state = sweep_dir / "ray"
    if restore:
        return tune.Tuner.restore(str(state), trainable, resume_unfinished=True,
                                  resume_errored=True)
    return tune.Tuner(
        trainable,
        tune_config=tune.TuneConfig(search_alg=sweep.searcher(), num_samples=sweep.trials,
                                    max_concurrent_trials=sweep.max_concurrent,
                                    reuse_actors=not sweep.compiles(),
                                    trial_dirname_creator=lambda t: t.trial_id),
        run_config=tune.RunConfig(name="ray", storage_path=str(sweep_dir), verbose=0,
                                  callbacks=[Progress(str(sweep_dir), sweep.trials)]),
    )


class Progress(_Callback):
    """The driver's side of a sweep: one console line and one :data:`TRIALS_LOG` line per
    launched, finished or failed trial."""

    def __init__(self, sweep_dir: str, total: int):
        self.sweep_dir, self.total = Path(sweep_dir), total

    def on_trial_start(self, iteration, trials, trial, **info):
        _log(self.sweep_dir, f"launch {trial.trial_id} {json.dumps(trial.config)}")

    def on_trial_complete(self, iteration, trials, trial, **info):
        r = trial.last_result or {}
        _log(self.sweep_dir, f"end {trial.trial_id} {r.get('status')} objective={r.get('objective')!r}")
        done = 1 + sum(t.status == "TERMINATED" for t in trials if t is not trial)
        print(f"trial {trial.trial_id} ({done}/{self.total}): {r.get('status', '?')}, objective "
              f"{r.get('objective', math.nan):.6g}  {trial.config}", flush=True)

    def on_trial_error(self, iteration, trials, trial, **info):
        _log(self.sweep_dir, f"error {trial.trial_id}")
        print(f"trial {trial.trial_id}: failed ({trial.error_file})", flush=True)


def launch_order(sweep_dir: Path) -> dict:
    """``{trial_id: k}``: the order in which the driver launched the trials (:data:`TRIALS_LOG`)."""
    order: dict = {}
    try:
        lines = (Path(sweep_dir) / TRIALS_LOG).read_text().splitlines()
    except OSError:
        return order
    for line in lines:
        parts = line.split()
        if len(parts) >= 3 and parts[1] == "launch":
            order.setdefault(parts[2], len(order))
    return order


def run_sweep(sweep: Sweep, sweep_dir: Path, *, address: str | None = None,
              cpus: int | None = None) -> tuple[list[TrialRow], bool]:
    """Run (or resume) the sweep in ``sweep_dir``; returns the rows and whether it completed."""
    from ray import tune

    sweep_dir = Path(sweep_dir).resolve()
    state = sweep_dir / "ray"
    record = sweep_dir / "sweep.yaml"
    restore = state.is_dir() and tune.Tuner.can_restore(str(state))
    if restore:
        previous = yaml.safe_load(record.read_text()) if record.is_file() else None
        if previous != _plain(sweep.source):
            raise SweepError(f"{sweep_dir} holds a different sweep (its sweep.yaml); resume it with "
                             f"its own file, or choose another --out")
    sweep_dir.mkdir(parents=True, exist_ok=True)
    record.write_text(yaml.safe_dump(_plain(sweep.source), sort_keys=False))
    if address is not None:
        check_address(address)
    start_ray(address, cpus)
    try:
        results = _tuner(sweep, sweep_dir, restore).fit()
    finally:
        import ray

        ray.shutdown()
    rows = collect(sweep, sweep_dir, results)
    write_results(sweep, sweep_dir, rows)
    ended = sum(r.objective is not None or r.error is not None for r in rows)
    return rows, ended >= sweep.trials


def _plain(data):
    return json.loads(json.dumps(data, default=str))


# ---------------------------------------------------------------------------- command line
def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m aci.sweep", description=__doc__.splitlines()[0])
    p.add_argument("sweep", help="sweep file (YAML; docs/sweeps.md)")
    p.add_argument("--out", help="sweep directory (default: runs/sweeps/<name>); an existing one "
                                 "of the same sweep is resumed")
    p.add_argument("--address", help="join this Ray cluster (HEAD:PORT, or auto) instead of "
                                     "starting Ray here")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="an override of every trial, after the sweep file's set (repeatable)")
    p.add_argument("--trials", type=int, help="number of trials instead of the sweep file's")
    p.add_argument("--cpus", type=int, help="local Ray only: CPUs to use, one trial each "
                                            "(default: all)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        if args.cpus is not None and args.cpus < 1:
            raise SweepError(f"--cpus: expected at least 1, got {args.cpus}")
        if args.cpus is not None and args.address is not None:
            raise SweepError("--cpus applies to the local Ray only; a cluster has its own CPUs")
        try:
            import optuna  # noqa: F401
            import ray  # noqa: F401
        except ImportError as err:
            raise SweepError(f"Ray Tune and Optuna are not installed ({err}); install them with "
                             f"pip install -e '.[sweep]'") from None
        if args.address is not None:
            check_address(args.address)  # before the probe run: fail fast
        sweep = load_sweep(args.sweep, extra_set=args.overrides, trials=args.trials)
        out = Path(args.out) if args.out else Path("runs") / "sweeps" / sweep.name
        started = time.perf_counter()
        rows, complete = run_sweep(sweep, out, address=args.address, cpus=args.cpus)
    except SweepError as err:
        print(f"aci.sweep: {err}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - started
    done = [r for r in rows if r.objective is not None]
    print(f"sweep directory: {out} ({len(done)}/{sweep.trials} trials finished, {wall:.0f} s wall "
          f"this session)")
    for r in done[:5]:
        print(f"  {r.trial_id}: objective {r.objective:.6g}  {r.params}")
    if not complete:
        print("aci.sweep: the sweep stopped before all trials finished; rerun the same command to "
              "resume it", file=sys.stderr)
        return 130
    failed = [r for r in rows if r.error is not None]
    if failed:
        print(f"aci.sweep: {len(failed)} trial(s) failed (status error in results.md), e.g. "
              f"{failed[0].trial_id}: {failed[0].error}", file=sys.stderr)
    if done:
        print(f"best config: {out / 'best.yaml'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
