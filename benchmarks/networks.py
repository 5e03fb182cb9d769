"""Random networks of the paper's agent for the scaling benchmark (and the tests that share it).

``random_graph`` draws a digraph in which every agent is reachable from the leader (a random
spanning tree rooted at one pinned agent), with in-degree at most ``max_in_degree``: each agent
but the root hears its parent in the tree, and with probability ``extra_edge`` one more agent
(:func:`aci.random_graphs.random_graph`, which also bounds the depth and places cycles).
``network_config`` puts identical paper agents (docs/method.md#agent) on it, with quadratic bases over
each neighbourhood (cross terms included) and the five-agent configuration's gains.
"""

from __future__ import annotations

import numpy as np

from aci import random_graphs
from aci.config import from_dict


def random_graph(rng: np.random.Generator, n_agents: int, *, max_in_degree: int = 2,
                 extra_edge: float = 0.5):
    """``(adjacency, pinning)``: unit weights, one pinned root, a spanning tree, in-degree capped
    (:func:`aci.random_graphs.random_graph` with one pinned agent, depth and cycles free)."""
    return random_graphs.random_graph(n_agents, seed=rng, max_in_degree=max_in_degree,
                                      extra_edge=extra_edge)


def network_config(n_agents: int, *, seed: int = 0, identifier: str = "dnn", overrides=None):
    """An :class:`~aci.config.ExperimentConfig` of ``n_agents`` paper agents on a random graph.

    Gains as ``configs/five_agents.yaml`` (agent defaults; gamma(0) = 100 I, no reset), probe
    amplitude 0.3 shifted by 1 s per agent, ``x0`` uniform in [-2, 2]^2, all weights 0.1.
    """
    rng = np.random.default_rng(seed)
    A, pinning = random_graph(rng, n_agents)
    agents = {i + 1: {"x0": rng.uniform(-2.0, 2.0, 2).round(6).tolist(),
                      "Q_neighbours": {int(j) + 1: 0.1 for j in np.flatnonzero(A[i])}}
              for i in range(n_agents)}
    data = {
        "name": f"random_{n_agents}", "seed": seed,
        "graph": {"adjacency": A.tolist(), "pinning": pinning.tolist()},
        "identifier": {"kind": identifier},
        "probe": {"amplitude": 0.3, "off_after": 10.0, "shift": 1.0},
        "solver": {"method": "split_rk4", "step_size": 1e-3, "startup_duration": 0.0, "duration": 1.0},
        "log": {"every": 1},
        "agent_defaults": {
            "basis": {"kind": "quadratic", "cross_terms": True},
            "critic": {"eta_c": 20.0, "nu": 0.005, "initial_gain": 100.0,
                       "initial_weights": 0.1},
            "actor": {"eta_a": 0.1, "bound": 100.0, "initial_weights": 0.1},
        },
        "agents": agents,
    }
    for key, value in (overrides or {}).items():
        node = data
        *path, last = key.split(".")
        for part in path:
            node = node.setdefault(part, {})
        node[last] = value
    return from_dict(data)
