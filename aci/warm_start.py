"""Warm starts: ``initial_weights: {from_run: DIR}`` starts an agent at a finished run's final weights.

    agent_defaults:
      critic: {initial_weights: {from_run: runs/five_agents__0__...}}
      actor:  {initial_weights: {from_run: runs/five_agents__0__..., scenario: 2}}

Agent ``i``'s ``critic.initial_weights`` (``actor.initial_weights``) is then the run's ``Wc_i``
(``Wa_i``) at its last record, scenario 0 unless ``scenario`` names another, read from its
``trajectory.npz``: the numbers the run ended with, bitwise. The run must have finished or been
interrupted (not diverged, nor that scenario), and agent ``i``'s basis must match the run's (the
same kind and number of functions ``M_i``, which the basis and the agent's support fix). ``DIR``
is relative to the working directory; the run must stay there while a run warm-started from it
is loaded, resumed or gauged (its config is validated again each time).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .values import ConfigError

KEYS = ("from_run", "scenario")

_CACHE: dict = {}  # (path, mtimes) -> (summary, n_basis, final critic weights (B, N, M), actor's)


def is_warm_start(value) -> bool:
    """Whether an ``initial_weights`` value asks for a run's weights."""
    return isinstance(value, dict) and "from_run" in value


def _final_weights(run_dir: Path, where: str):
    """The run's summary, ``n_basis`` and final critic and actor weights (B, N, M), read once
    per version of its ``trajectory.npz``."""
    missing = [f for f in ("summary.json", "trajectory.npz") if not (run_dir / f).is_file()]
    if missing:
        raise ConfigError(f"{where}: {run_dir} holds no finished run (missing {', '.join(missing)}); "
                          f"finish it first (python -m aci.train --resume {run_dir})")
    path = run_dir / "trajectory.npz"
    key = (str(path.resolve()), path.stat().st_mtime_ns, (run_dir / "summary.json").stat().st_mtime_ns)
    if key not in _CACHE:
        try:
            with np.load(path) as data:
                entry = (json.loads((run_dir / "summary.json").read_text()),
                         [int(m) for m in data["n_basis"]], np.array(data["critic_weights"][-1]),
                         np.array(data["actor_weights"][-1]))
        except (OSError, ValueError, KeyError) as err:
            raise ConfigError(f"{where}: cannot read the run in {run_dir}: {err}") from None
        _CACHE.clear()  # one run at a time is the common case; keeps memory bounded
        _CACHE[key] = entry
    return _CACHE[key]


def run_weights(value: dict, *, where: str, agent: int, part: str, size: int,
                basis_kind=None) -> np.ndarray:
    """Agent ``agent``'s (0-based) final ``part`` (``critic`` or ``actor``) weights (``size``,)
    of the run ``value["from_run"]``, scenario ``value.get("scenario", 0)``.

    Raises :class:`aci.values.ConfigError` naming ``where``: unknown keys, no such run or
    scenario, a diverged run or scenario, or a basis that does not match.
    """
    unknown = [k for k in value if k not in KEYS]
    if unknown:
        raise ConfigError(f"{where}: a warm start is {{from_run: DIR, scenario: 0}}; unknown keys "
                          f"{unknown}")
    source, scenario = value["from_run"], value.get("scenario", 0)
    if not isinstance(source, (str, Path)) or not str(source):
        raise ConfigError(f"{where}.from_run: expected the path of a run directory, got {source!r}")
    if isinstance(scenario, bool) or not isinstance(scenario, int) or scenario < 0:
        raise ConfigError(f"{where}.scenario: expected a scenario number 0, 1, ..., got {scenario!r}")
    run_dir = Path(source)
    if not run_dir.is_dir():
        raise ConfigError(f"{where}.from_run: no run directory {str(run_dir)!r} (relative paths "
                          f"are from the working directory, {Path.cwd()})")
    summary, n_basis, critic, actor = _final_weights(run_dir, where)
    if summary.get("status") == "diverged":
        why = "; ".join(summary.get("divergence") or []) or "see its summary.json"
        raise ConfigError(f"{where}: the run in {run_dir} diverged ({why}); its weights are no "
                          f"start")
    B, N = critic.shape[:2]
    if scenario >= B:
        raise ConfigError(f"{where}.scenario: {scenario}, but the run in {run_dir} has scenarios "
                          f"0..{B - 1}")
    per = (summary.get("scenarios") or {}).get("per_scenario")
    if per is not None and per[scenario].get("diverged"):
        raise ConfigError(f"{where}: scenario {scenario} of the run in {run_dir} diverged; its "
                          f"weights are no start: name another scenario")
    if agent >= N:
        raise ConfigError(f"{where}: the run in {run_dir} has {N} agents, so no agent {agent + 1}")
    kind = _run_basis_kind(run_dir, agent)
    if isinstance(basis_kind, str) and isinstance(kind, str) and kind != basis_kind:
        raise ConfigError(f"{where}: agent {agent + 1}'s basis is {basis_kind!r} here but {kind!r} "
                          f"in the run in {run_dir}: the bases must match")
    if n_basis[agent] != size:
        raise ConfigError(f"{where}: agent {agent + 1}'s basis has {size} functions here but "
                          f"{n_basis[agent]} in the run in {run_dir}: the bases (kind and the "
                          f"agent's neighbourhood) must match")
    weights = critic if part == "critic" else actor
    return np.array(weights[scenario, agent, :size], dtype=float)


def _run_basis_kind(run_dir: Path, agent: int):
    """The basis kind of agent ``agent`` (0-based) in the run's ``config.yaml``, or None."""
    import yaml

    try:
        agents = yaml.safe_load((run_dir / "config.yaml").read_text())["agents"]
        entry = agents[agent + 1] if isinstance(agents, dict) else agents[agent]
        return entry["basis"]["kind"]
    except Exception:  # noqa: BLE001 - no readable kind: the size check still applies
        return None
