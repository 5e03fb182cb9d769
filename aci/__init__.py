"""aci: decentralized actor-critic-identifier approximate optimal control for agent networks.

The public surface (docs/api.md lists it; tests/test_docs.py checks the list against __all__):

- :func:`run` runs a config (a file, raw data or an :class:`ExperimentConfig`) as
  ``python -m aci.train`` does and returns a :class:`RunResult` (trajectory, summary, run
  directory), and :class:`Controller` the learnt policies and values of a run, as an object;
- :func:`load_config` / :func:`from_dict` validate a config; :func:`build` makes the
  :class:`Experiment`, whose :meth:`Experiment.simulate` integrates with the config's solver;
- the pieces: :class:`Graph`, :class:`ClosedLoop`, :class:`ControlAffine` (write your own
  model), :func:`simulate` (the solver with explicit settings).

``python -m aci.check CONFIG`` checks a config before a run.
"""

# The names load on first use (PEP 562): ``python -m aci.train`` imports this package before
# its own code runs, and a Ctrl-C during seconds of eager imports here (torch) would escape it
# as a traceback, before the run directory exists.
_EXPORTS = {"RunResult": "api", "run": "api", "ClosedLoop": "closed_loop", "Controller": "controller",
            "ConfigError": "config", "ExperimentConfig": "config", "from_dict": "config",
            "load_config": "config", "ControlAffine": "dynamics", "Experiment": "experiment",
            "build": "experiment", "Graph": "graph", "simulate": "solver"}

__all__ = ["ClosedLoop", "ConfigError", "ControlAffine", "Controller", "Experiment", "ExperimentConfig", "Graph",
           "RunResult", "build", "from_dict", "load_config", "run", "simulate"]


_SUBMODULES = ("api", "callbacks", "controller", "gauge")
"""Modules reachable as ``aci.NAME`` without importing them first: ``aci.callbacks.stop_at_consensus``."""


def __getattr__(name: str):
    from importlib import import_module

    if name in _SUBMODULES:
        return import_module(f".{name}", __name__)
    if name not in _EXPORTS:
        raise AttributeError(f"module 'aci' has no attribute {name!r}")

    value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *__all__})
