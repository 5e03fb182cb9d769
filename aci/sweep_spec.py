"""The sweep file: its parameters, objective and trials, loaded and checked (docs/sweeps.md).

:func:`load_sweep` reads a sweep file into a :class:`Sweep`; :mod:`aci.sweep` runs it with
Ray Tune and writes its results.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .config import ConfigError, apply_overrides, from_dict, load_raw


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


def yaml_text(value) -> str:
    """``value`` as YAML text that :func:`aci.config.apply_overrides` reads back as ``value``."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    return text[:-3].strip() if text.endswith("...") else text  # PyYAML ends a scalar with "..."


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
        return [c if _is_scalar(c) else yaml_text(c) for c in self.choices]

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
                if not _is_scalar(c) and value == yaml_text(c):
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
        text = yaml_text(self.decode(value))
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
    from .api import run

    cfg = sweep.trial_config({p.name: _encode(p, params[p.name]) for p in sweep.space})
    s = cfg.solver
    short = apply_overrides(cfg.to_dict(), [
        f"solver.duration={yaml_text(s.record_every)}", "solver.startup_duration=0",
        "solver.compile=false", "solver.checkpoint_every=0", "log.tensorboard=false"])
    with tempfile.TemporaryDirectory(prefix="aci_sweep_probe_") as tmp:
        return run(from_dict(short), Path(tmp), quiet=True, figures=False).summary


def _encode(p: Parameter, value):
    return p.encoded_choices()[p.choices.index(value)] if p.kind == "choice" else value
