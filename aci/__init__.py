"""aci: decentralized actor-critic-identifier approximate optimal control for agent networks.

The public surface (docs/extending.md):

- :func:`run` runs a config (a file, raw data or an :class:`ExperimentConfig`) as
  ``python -m aci.train`` does and returns a :class:`RunResult` (trajectory, summary, run
  directory);
- :func:`load_config` / :func:`from_dict` validate a config; :func:`build` makes the
  :class:`Experiment`, whose :meth:`Experiment.simulate` integrates with the config's solver;
- the pieces: :class:`Graph`, :class:`ClosedLoop`, :class:`ControlAffine` (write your own
  model), :func:`simulate` (the solver with explicit settings).

``python -m aci.check CONFIG`` checks a config before a run.
"""

from .api import RunResult, run
from .closed_loop import ClosedLoop
from .config import ConfigError, ExperimentConfig, from_dict, load_config
from .dynamics import ControlAffine
from .experiment import Experiment, build
from .graph import Graph
from .solver import simulate

__all__ = ["ClosedLoop", "ConfigError", "ControlAffine", "Experiment", "ExperimentConfig", "Graph",
           "RunResult", "build", "from_dict", "load_config", "run", "simulate"]
