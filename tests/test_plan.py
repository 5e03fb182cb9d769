"""One pass: building an experiment takes what the config check resolved, not a second resolve.

The check pass (:func:`aci.validate.validate`) builds the graph, each model and basis, and the
starting weights to check them; :func:`aci.experiment.build` and ``aci.check``'s report take
the graph and the weights from its :class:`aci.validate.Plan` (:func:`aci.validate.plan_of`).
The counts below are of the expensive resolvers; a build that resolves again calls them.
"""

from __future__ import annotations

import copy
import dataclasses
import io
from collections import Counter

import pytest
import torch

import aci.admissible
import aci.basis
import aci.dynamics
from aci.check import report
from aci.config import from_dict
from aci.experiment import build
from aci.random_graphs import network_dict, random_graph
from aci.validate import plan_of

RESOLVERS = ((aci.admissible, "resolve"), (aci.admissible, "cooperative_start"),
             (aci.admissible, "agent_lqr"), (aci.dynamics, "linearisation"),
             (aci.dynamics, "check_dynamics"), (aci.basis, "basis_size"))


def _network(initial_weights="cooperative", **agent_defaults) -> dict:
    A, a0 = random_graph(6, seed=3, pinned=2, max_in_degree=2, cycles=True)
    data = network_dict(A, a0, initial_weights=initial_weights)
    for key, value in agent_defaults.items():
        data["agent_defaults"][key] = value
    data["solver"] = {"duration": 0.01, "step_size": 1e-3, "record_every": 1e-3, "startup_duration": 0.0}
    return data


@pytest.fixture
def calls(monkeypatch) -> Counter:
    """Counts the calls of every resolver in RESOLVERS, from the moment it is requested."""
    counted = Counter()

    def counting(name, original):
        def wrapper(*args, **kwargs):
            counted[name] += 1
            return original(*args, **kwargs)
        return wrapper

    def start():
        for module, name in RESOLVERS:
            monkeypatch.setattr(module, name, counting(name, getattr(module, name)))
        return counted

    return start


def test_build_and_the_check_report_do_not_resolve_again(calls):
    cfg = from_dict(_network("cooperative"))
    counted = calls()
    ex = build(cfg)
    # aci.check's linearisation builds a copy with other probe, scenarios, device and dtype fields
    quiet = dataclasses.replace(cfg, probe=dataclasses.replace(cfg.probe, amplitude=0.0),
                                scenarios=dataclasses.replace(cfg.scenarios, count=2),
                                device="cpu", dtype="float32")
    build(quiet)
    report(cfg, out=io.StringIO())
    assert counted == Counter()
    assert ex.graph is plan_of(cfg).graph


def test_build_sets_the_starting_weights_the_check_resolved():
    cfg = from_dict(_network("cooperative"))
    plan = plan_of(cfg)
    ex = build(cfg)
    part = ex.loop.layout.slices
    y0 = ex.initial_state
    for name, resolved in (("critic_weights", plan.critic_weights), ("actor_weights", plan.actor_weights)):
        weights = y0[0, part[name]].reshape(cfg.n_agents, -1)
        for i, w in enumerate(resolved):
            assert plan.basis_sizes[i] == len(w.weights) == ex.n_basis_per_agent[i]
            torch.testing.assert_close(weights[i, :len(w.weights)], torch.as_tensor(w.weights),
                                       rtol=0, atol=0)
            assert (weights[i, len(w.weights):] == 0).all()


def test_a_config_the_check_has_not_seen_goes_through_it(calls):
    cfg = from_dict(_network("cooperative"))
    expected = build(cfg).initial_state
    counted = calls()
    copied = copy.deepcopy(cfg)  # equal, but other section objects: checked again, same start
    assert torch.equal(build(copied).initial_state, expected)
    assert counted["check_dynamics"] >= 1 and counted["basis_size"] == 0  # the pass uses checked_basis
    assert counted["resolve"] == 2 * cfg.n_agents


def test_a_config_changed_in_place_is_checked_again():
    cfg = from_dict(_network("lqr", Q=[[1.0, 0.0], [0.0, 1.0]]))
    before = plan_of(cfg).critic_weights[0].weights.copy()
    cfg.agents[0].Q[0][0] = 4.0  # frozen dataclasses, but a list inside can still be changed
    after = plan_of(cfg).critic_weights[0].weights
    assert not (after == before).all()
    ex = build(cfg)
    wc = ex.initial_state[0, ex.loop.layout.slices["critic_weights"]].reshape(cfg.n_agents, -1)[0, :len(after)]
    torch.testing.assert_close(wc, torch.as_tensor(after), rtol=0, atol=0)
