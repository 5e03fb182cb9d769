"""aci: decentralized actor-critic-identifier approximate optimal control for agent networks.

The public surface: configs (:func:`load_config`), the graph, the closed loop and the solver.
"""

from .closed_loop import ClosedLoop
from .config import ConfigError, ExperimentConfig, load_config
from .experiment import Experiment, build
from .graph import Graph
from .solver import simulate

__all__ = ["ClosedLoop", "ConfigError", "Experiment", "ExperimentConfig", "Graph", "build",
           "load_config", "simulate"]
