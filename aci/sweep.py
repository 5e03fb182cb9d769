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
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

try:  # Ray is the optional extra `sweep`; without it, main() says how to install it
    from ray.tune import Callback as _Callback
except ImportError:
    _Callback = object

from .config import ConfigError, apply_overrides, from_dict, load_raw
from .console import quiet_ray


class SweepError(ValueError):
    """An invalid sweep file or command line; the message names the field and what is valid."""


DISTRIBUTIONS = ("uniform", "loguniform", "int", "choice")
"""How a parameter is drawn: ``uniform: [low, high]``, ``loguniform: [low, high]`` (low > 0),
``int: [low, high]`` (inclusive), ``choice: [value, ...]`` (any YAML values)."""
ALGORITHMS = ("tpe", "grid")
"""Optuna's TPESampler, or its GridSampler (every combination of the choices, in random order)."""
SWEEP_KEYS = ("name", "base", "set", "space", "objective", "trials", "algorithm", "seed",
              "max_concurrent", "points_to_evaluate")
SPECIAL_OBJECTIVES = {
    "consensus_minus_divergence": "a batch's fraction of scenarios reaching consensus minus its "
                                  "fraction diverged, in [-1, 1]",
    "total_cost": "sum over agents of the cost integral of scenario 0 (summary agents.<i>.cost)",
}
"""Objectives that are not one summary field."""


def _yaml_text(value) -> str:
    """``value`` as YAML text that :func:`aci.config.apply_overrides` reads back as ``value``."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    return text[:-3].strip() if text.endswith("...") else text  # PyYAML ends a scalar with "..."


# ---------------------------------------------------------------------------- the sweep file
@dataclass(frozen=True)
class Parameter:
    """One dimension of the search space: a distribution and the ``--set`` keys it sets."""

    name: str
    """The name Optuna and the results table use: the key itself, or a label for ``keys``."""
    keys: tuple
    """The ``--set`` keys set to the drawn value (dotted, as ``aci.train --set``)."""
    kind: str
    """One of :data:`DISTRIBUTIONS`."""
    low: float | int | None = None
    high: float | int | None = None
    choices: tuple = ()
    """``choice`` only: the values, as given."""

    def distribution(self):
        """The Optuna distribution. Non-scalar choices travel as their YAML text."""
        import optuna

        if self.kind == "uniform":
            return optuna.distributions.FloatDistribution(self.low, self.high)
        if self.kind == "loguniform":
            return optuna.distributions.FloatDistribution(self.low, self.high, log=True)
        if self.kind == "int":
            return optuna.distributions.IntDistribution(self.low, self.high)
        return optuna.distributions.CategoricalDistribution(self.encoded_choices())

    def encoded_choices(self) -> list:
        return [c if _is_scalar(c) else _yaml_text(c) for c in self.choices]

    def grid_values(self) -> list:
        if self.kind == "int":
            return list(range(self.low, self.high + 1))
        if self.kind == "choice":
            return self.encoded_choices()
        raise SweepError(f"space.{self.name}: a grid needs choice or int parameters, got "
                         f"{self.kind}; use algorithm: tpe or give the values as choice: [...]")

    def decode(self, value):
        """The config value of a sampled (possibly encoded) value."""
        if self.kind == "choice" and not any(value == c for c in self.choices if _is_scalar(c)):
            for c in self.choices:
                if not _is_scalar(c) and value == _yaml_text(c):
                    return c
        return value

    def extremes(self) -> list:
        """The values whose configs are validated at load time: the ends, or every choice."""
        return [self.low, self.high] if self.kind != "choice" else list(self.choices)

    def contains(self, value) -> bool:
        if self.kind == "choice":
            return any(value == c for c in self.choices)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.kind == "int" and not float(value).is_integer():
            return False
        return self.low <= value <= self.high

    def overrides(self, value) -> list[str]:
        text = _yaml_text(self.decode(value))
        return [f"{key}={text}" for key in self.keys]


def _is_scalar(value) -> bool:
    return value is None or isinstance(value, (bool, int, float, str))


@dataclass(frozen=True)
class Objective:
    """What a trial scores: a summary field (dotted path) or a :data:`SPECIAL_OBJECTIVES` name.

    A path walks ``summary.json``; a number after a list selects the entry whose ``agent`` (or
    ``scenario``) equals it, else the entry at that 0-based index: ``agents.2.cost`` is agent
    2's cost, ``scenarios.consensus_fraction`` a batch's consensus fraction.
    """

    metric: str
    mode: str = "max"
    """``max`` or ``min``."""

    def value(self, summary: dict) -> float:
        """The objective of one summary; raises :class:`SweepError` if the field is missing."""
        if self.metric == "consensus_minus_divergence":
            if "scenarios" not in summary:
                raise SweepError("objective.metric: consensus_minus_divergence scores a batch of "
                                 "scenarios; set scenarios.count >= 2 (e.g. in the sweep's set)")
            s = summary["scenarios"]
            return float(s["consensus_fraction"]) - float(s["diverged_fraction"])
        if self.metric == "total_cost":
            return float(sum(a["cost"] for a in summary["agents"]))
        node: Any = summary
        for part in self.metric.split("."):
            node = _step(node, part)
            if node is _MISSING:
                raise SweepError(
                    f"objective.metric: {self.metric!r} names no field of a run's summary; valid: "
                    f"{', '.join(SPECIAL_OBJECTIVES)}, or one of {', '.join(summary_fields(summary))}")
        if isinstance(node, bool) or isinstance(node, (int, float)):
            return float(node)
        if node is None:  # e.g. a statistic over the scenarios that did not diverge, if all did
            return math.nan
        raise SweepError(f"objective.metric: {self.metric!r} is not a number in a run's summary "
                         f"(got {type(node).__name__}); valid: {', '.join(summary_fields(summary))}")

    def score(self, summary: dict) -> float:
        """:meth:`value` for the search: a missing or non-finite value (a diverged run) is the
        worst score, so that the searcher counts it against its parameters."""
        v = self.value(summary)
        if math.isfinite(v):
            return v
        return -math.inf if self.mode == "max" else math.inf


_MISSING = object()


def _step(node, part: str):
    if isinstance(node, dict):
        return node.get(part, _MISSING)
    if isinstance(node, list) and part.isdigit():
        k = int(part)
        for label in ("agent", "scenario"):
            if node and all(isinstance(e, dict) and label in e for e in node):
                return next((e for e in node if e[label] == k), _MISSING)
        return node[k] if k < len(node) else _MISSING
    return _MISSING


def summary_fields(summary: dict) -> list[str]:
    """The numeric fields of a summary as dotted paths, a list's entries shown as ``<i>``."""
    out: list[str] = []

    def walk(node, prefix):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}.{k}" if prefix else str(k))
        elif isinstance(node, list):
            if node and all(isinstance(e, dict) for e in node):
                label = "<agent>" if "agent" in node[0] else "<b>"
                for e in node:
                    walk(e, f"{prefix}.{label}")
        elif isinstance(node, (bool, int, float)) and prefix not in out:
            out.append(prefix)

    walk(summary, "")
    return out


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file. Plain data (picklable): Ray ships it to every trial."""

    name: str
    base: str
    """Absolute path of the base experiment config."""
    fixed: tuple
    """``--set`` overrides applied to every trial before its parameters."""
    space: tuple
    """The :class:`Parameter` s."""
    objective: Objective
    trials: int
    algorithm: str = "tpe"
    seed: int = 0
    max_concurrent: int | None = None
    points_to_evaluate: tuple = ()
    """Parameter settings (dicts by parameter name) run first, e.g. today's default."""
    source: dict = field(default_factory=dict, compare=False)
    """The sweep file's data, as written into the sweep directory."""

    def parameter(self, name: str) -> Parameter:
        return next(p for p in self.space if p.name == name)

    def trial_overrides(self, params: dict) -> list[str]:
        """The ``--set`` overrides of one trial: the fixed ones, then its parameters'."""
        out = list(self.fixed)
        for p in self.space:
            out += p.overrides(params[p.name])
        return out

    def trial_config(self, params: dict):
        return from_dict(apply_overrides(load_raw(self.base), self.trial_overrides(params)))

    def compiles(self) -> bool:
        """Whether some trial may use ``torch.compile``. Such trials each get a fresh worker
        process: torch.compile may recompile for every new closed loop (a new module, new gains),
        and past its per-process recompile limit (8) it would run a reused worker's later trials
        eagerly, ~15x slower."""
        if any("solver.compile" in p.keys for p in self.space):
            return True
        return from_dict(apply_overrides(load_raw(self.base), list(self.fixed))).solver.compile

    def searcher(self):
        """Ray Tune's OptunaSearch over the space, maximising or minimising ``objective``."""
        import optuna
        from ray.tune.search.optuna import OptunaSearch

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        if self.algorithm == "grid":
            sampler = optuna.samplers.GridSampler({p.name: p.grid_values() for p in self.space},
                                                  seed=self.seed)
        else:
            sampler = optuna.samplers.TPESampler(seed=self.seed)
        points = [{p.name: p.encoded_choices()[p.choices.index(pt[p.name])]
                   if p.kind == "choice" else pt[p.name] for p in self.space}
                  for pt in self.points_to_evaluate]
        return OptunaSearch(space={p.name: p.distribution() for p in self.space},
                            metric="objective", mode=self.objective.mode, sampler=sampler,
                            points_to_evaluate=points or None, seed=None)


def _fail(where: str, message: str):
    raise SweepError(f"{where}: {message}")


def _parameter(name, spec) -> Parameter:
    where = f"space.{name}"
    if not isinstance(name, str) or not name:
        _fail("space", f"parameter names are --set keys or labels, got {name!r}")
    if not isinstance(spec, dict):
        _fail(where, f"expected a mapping such as {{uniform: [0.5, 5]}}, got {spec!r}")
    keys = spec.get("keys", [name])
    if isinstance(keys, str):
        keys = [keys]
    if not isinstance(keys, list) or not keys or not all(isinstance(k, str) and k for k in keys):
        _fail(f"{where}.keys", f"expected a list of --set keys, got {keys!r}")
    kinds = [k for k in spec if k != "keys"]
    if len(kinds) != 1 or kinds[0] not in DISTRIBUTIONS:
        _fail(where, f"give exactly one distribution ({', '.join(DISTRIBUTIONS)}) and optionally "
                     f"keys; got {', '.join(map(str, kinds)) or 'none'}")
    kind, args = kinds[0], spec[kinds[0]]
    if kind == "choice":
        if not isinstance(args, list) or not args:
            _fail(f"{where}.choice", f"the list of values is empty: {args!r}; give at least one")
        return Parameter(name, tuple(keys), kind, choices=tuple(args))
    if not (isinstance(args, list) and len(args) == 2):
        _fail(f"{where}.{kind}", f"expected [low, high], got {args!r}")
    low, high = (_number(v, f"{where}.{kind}", integer=kind == "int") for v in args)
    if low > high or (kind != "int" and low == high):
        _fail(f"{where}.{kind}", f"the range [{low}, {high}] is empty; give low < high")
    if kind == "loguniform" and low <= 0:
        _fail(f"{where}.{kind}", f"needs low > 0 for a log scale, got [{low}, {high}]")
    return Parameter(name, tuple(keys), kind, low=low, high=high)


def _number(value, where, *, integer=False):
    if isinstance(value, str):  # YAML 1.1 reads 1e-3 as a string
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(where, f"expected finite numbers, got {value!r}")
    if integer:
        if not float(value).is_integer():
            _fail(where, f"expected integers, got {value!r}")
        return int(value)
    return float(value)


def load_sweep(path, *, extra_set=(), trials: int | None = None,
               check_objective: bool = True) -> Sweep:
    """Read and validate a sweep file; raises :class:`SweepError`.

    Every parameter's extremes (the ends of a range, every choice) are applied alone to the base
    config and validated, so that an unknown key or an invalid value fails here, not in a trial.
    With ``check_objective``, a one-record run of the first point gives a real summary in which
    the objective must name a number. ``extra_set`` (overrides after the file's ``set``) and
    ``trials`` (instead of the file's) are the command line's ``--set`` and ``--trials``.
    """
    path = Path(path)
    try:
        data = load_raw(path)
    except ConfigError as err:
        raise SweepError(str(err).replace("config file", "sweep file")) from None
    if not isinstance(data, dict):
        _fail(str(path), f"expected a mapping of {', '.join(SWEEP_KEYS)}")
    unknown = [k for k in data if k not in SWEEP_KEYS]
    if unknown:
        _fail(str(path), f"unknown key {unknown[0]!r}; valid keys: {', '.join(SWEEP_KEYS)}")
    for key in ("base", "space", "objective", "trials"):
        if key not in data:
            _fail(str(path), f"missing {key!r} (a sweep needs base, space, objective and trials)")
    base = data["base"]
    if not isinstance(base, str):
        _fail("base", f"expected the path of an experiment config, got {base!r}")
    base_path = (path.parent / base).resolve()
    fixed = data.get("set") or []
    if not isinstance(fixed, list) or not all(isinstance(s, str) for s in fixed):
        _fail("set", f"expected a list of KEY=VALUE overrides, got {fixed!r}")
    fixed = [*fixed, *extra_set]
    if trials is not None:
        data["trials"] = trials
    data["set"] = fixed
    try:
        raw = apply_overrides(load_raw(base_path), fixed)
        from_dict(raw)
    except ConfigError as err:
        _fail("base", f"{base_path} with set {fixed}: {err}")

    space = data["space"]
    if not isinstance(space, dict) or not space:
        _fail("space", f"expected a non-empty mapping of parameters, got {space!r}")
    params = tuple(_parameter(name, spec) for name, spec in space.items())
    keys = [k for p in params for k in p.keys]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        _fail("space", f"the key {twice[0]!r} is set by more than one parameter")
    for p in params:
        for value in p.extremes():
            try:
                from_dict(apply_overrides(raw, p.overrides(p.encoded_choices()[p.choices.index(value)]
                                                           if p.kind == "choice" else value)))
            except ConfigError as err:
                _fail(f"space.{p.name}", f"{', '.join(p.keys)} = {value!r}: {err}")

    objective = data["objective"]
    if isinstance(objective, str):
        objective = {"metric": objective}
    if not isinstance(objective, dict) or set(objective) - {"metric", "mode"} or \
            not isinstance(objective.get("metric"), str):
        _fail("objective", f"expected {{metric: PATH, mode: max|min}}, got {objective!r}")
    mode = objective.get("mode", "max")
    if mode not in ("max", "min"):
        _fail("objective.mode", f"must be max or min, got {mode!r}")
    objective = Objective(objective["metric"], mode)

    algorithm = data.get("algorithm", "tpe")
    if algorithm not in ALGORITHMS:
        _fail("algorithm", f"unknown {algorithm!r}; valid: {', '.join(ALGORITHMS)}")
    trials = data["trials"]
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        _fail("trials", f"expected a number of trials >= 1, got {trials!r}")
    if algorithm == "grid":
        size = math.prod(len(p.grid_values()) for p in params)
        if trials > size:
            _fail("trials", f"the grid has {size} points; ask for at most {size} trials")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        _fail("seed", f"expected an integer >= 0, got {seed!r}")
    concurrent = data.get("max_concurrent")
    if concurrent is not None and (isinstance(concurrent, bool) or not isinstance(concurrent, int)
                                   or concurrent < 1):
        _fail("max_concurrent", f"expected an integer >= 1 or null (as many as Ray has CPUs), got "
                                f"{concurrent!r}")
    points = data.get("points_to_evaluate") or []
    if not isinstance(points, list):
        _fail("points_to_evaluate", f"expected a list of parameter settings, got {points!r}")
    if points and algorithm == "grid":
        _fail("points_to_evaluate", "a grid runs every point already; use algorithm: tpe")
    names = [p.name for p in params]
    for i, point in enumerate(points):
        where = f"points_to_evaluate.{i}"
        if not isinstance(point, dict) or sorted(point) != sorted(names):
            _fail(where, f"give a value for each parameter ({', '.join(names)}), got {point!r}")
        for p in params:
            if not p.contains(point[p.name]):
                _fail(f"{where}.{p.name}", f"{point[p.name]!r} lies outside the space ({p.kind}: "
                                           f"{list(p.choices) if p.kind == 'choice' else [p.low, p.high]})")
    if len(points) > trials:
        _fail("points_to_evaluate", f"{len(points)} points but only {trials} trials")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\"):
        _fail("name", f"must be a file name (it names the sweep directory), got {name!r}")
    sweep = Sweep(name=name, base=str(base_path), fixed=tuple(fixed), space=params,
                  objective=objective, trials=trials, algorithm=algorithm, seed=seed,
                  max_concurrent=concurrent, points_to_evaluate=tuple(points),
                  source={**data, "base": str(base_path)})
    if check_objective:
        first = points[0] if points else {p.name: p.extremes()[0] for p in params}
        objective.value(probe_summary(sweep, first))
    return sweep


def probe_summary(sweep: Sweep, params: dict) -> dict:
    """The summary of a one-record run of ``params`` (no compile, no logs): its fields are what
    an objective may name."""
    from .train import run

    cfg = sweep.trial_config({p.name: _encode(p, params[p.name]) for p in sweep.space})
    s = cfg.solver
    short = apply_overrides(cfg.to_dict(), [
        f"solver.duration={_yaml_text(s.record_every)}", "solver.startup_duration=0",
        "solver.compile=false", "solver.checkpoint_every=0", "log.tensorboard=false"])
    with tempfile.TemporaryDirectory(prefix="aci_sweep_probe_") as tmp:
        return run(from_dict(short), Path(tmp), quiet=True, figures=False)


def _encode(p: Parameter, value):
    return p.encoded_choices()[p.choices.index(value)] if p.kind == "choice" else value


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

    from .train import run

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
        summary = run(cfg, run_dir, quiet=True, figures=False)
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
    writer.writerows([[_yaml_text(v) if isinstance(v, (list, dict)) else v for v in row]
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
