"""Discrete events on the step grid (issue: results that depend only on the model).

The critic's gain reset is state-triggered, so where it happens is part of the algorithm. It runs
every ``critic.reset_every`` seconds on the integration step grid; records, checkpoints and
intervals only observe. These tests compare runs exactly (``torch.equal``): with the same step
grid the same floating-point operations must happen in the same order.
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import ROOT

from aci.api import run
from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator, run_simulation, steps_taken

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
FIVE = str(ROOT / "configs" / "five_agents.yaml")


def _final(ex, *, record_every, method, step_size, duration, **kwargs):
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=duration, method=method,
                                step_size=step_size, record_every=record_every, **kwargs)
    return result.states[-1]


@pytest.mark.parametrize("method", ["rk4", "split_rk4", "rk4_fused"])
def test_single_agent_results_do_not_depend_on_record_every(method):
    """0.1 s of the single agent (gain reset at floor 50, checked every 0.01 s): recording every
    0.02, 0.01 or 0.005 s gives the same final state to the last bit. That the reset acts in
    this window is checked too: checking it every 0.005 s instead changes the result."""
    ex = build(load_config(SINGLE, ["solver.compile=false"]))
    finals = {r: _final(ex, record_every=r, method=method, step_size=1e-3, duration=0.1)
              for r in (0.02, 0.01, 0.005)}
    assert torch.equal(finals[0.01], finals[0.005]) and torch.equal(finals[0.01], finals[0.02])
    other = build(load_config(SINGLE, ["solver.compile=false",
                                       "agents.1.critic.reset_every=0.005"]))
    other_final = _final(other, record_every=0.01, method=method, step_size=1e-3, duration=0.1)
    gain = ex.loop.layout.slices["critic_gain"]
    assert not torch.equal(other_final[:, gain], finals[0.01][:, gain])


def test_five_agents_with_startup_layer_do_not_depend_on_record_every():
    """The default config's scheme (split_rk4, a startup layer at step / 4 here) over 0.05 s,
    recorded every 0.01 and 0.005 s, and every 0.025 s (so that a record interval straddles the
    end of the layer at 0.02 s): the same final state, bit for bit."""
    ex = build(load_config(FIVE, ["solver.compile=false"]))
    finals = [_final(ex, record_every=r, method="split_rk4", step_size=1e-3, duration=0.05,
                     startup_duration=0.02, startup_substeps=4) for r in (0.01, 0.005, 0.025)]
    assert torch.equal(finals[0], finals[1]) and torch.equal(finals[0], finals[2])


def test_one_interval_equals_many():
    """The integrator alone: [0, 0.05] in one call equals five calls of 0.01 s and fifty of
    1 ms (events fall on the global step index, not on call boundaries)."""
    ex = build(load_config(SINGLE, ["solver.compile=false"]))
    integ = Integrator(ex.loop, method="split_rk4", step_size=1e-3)
    with torch.no_grad():
        whole = integ(ex.initial_state, 0.0, 0.05)
        for pieces in (5, 50):
            y, cache = ex.initial_state, None
            for k in range(pieces):
                y, cache = integ.advance(y, 0.05 * k / pieces, 0.05 * (k + 1) / pieces, cache)
            assert torch.equal(y, whole), pieces


def test_gain_reset_happens_on_its_own_interval():
    """With reset_every = 3 ms (a floor that the gain crosses within the first steps), the gain
    is back at gamma(0) exactly after steps 3, 6, ... where it had dropped below the floor, and
    never in between: integrated step by step, a reset shows as gamma == gamma(0)."""
    ex = build(load_config(SINGLE, ["solver.compile=false", "agents.1.critic.reset_every=0.003",
                                    "agents.1.critic.reset_floor=4000"]))
    loop = ex.loop
    integ = Integrator(loop, method="rk4", step_size=1e-3)
    fresh = loop.critic.initial_gain_matrix(1)
    y, resets = ex.initial_state, []
    with torch.no_grad():
        for k in range(12):
            y = integ(y, k * 1e-3, (k + 1) * 1e-3)
            if torch.equal(loop.layout.unpack(y)["critic_gain"], fresh):
                resets.append(k + 1)
    assert resets and all(k % 3 == 0 for k in resets), resets


def test_a_scenario_that_diverged_earlier_stays_frozen():
    """A resumed batch passes ``diverged_at`` from its checkpoint: scenario 1 diverged before
    (at 0.05 s), scenarios 0 and 2 did not. Scenario 1 must repeat its state at every record,
    although nothing diverges in these intervals; the others move."""
    cfg = load_config(SINGLE, ["solver.compile=false", "scenarios.count=3"])
    ex = build(cfg)
    diverged_at = torch.tensor([math.nan, 0.05, math.nan], dtype=torch.float64)
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=0.05, method="rk4",
                                step_size=1e-3, record_every=0.01, diverged_at=diverged_at,
                                divergence={1: "agent 1: diverged before the resume"})
    states = result.states  # (T, B, D)
    assert torch.equal(states[:, 1], states[:1, 1].expand_as(states[:, 1]))
    assert not torch.equal(states[-1, 0], states[0, 0])
    assert not torch.equal(states[-1, 2], states[0, 2])


def test_steps_taken_counts_the_startup_layer():
    # 20 ms at 1e-3 / 16 (320 steps), then 20 ms at 1e-3 (20 steps)
    assert steps_taken(0.04, 1e-3, 0.02, 16) == 340
    assert steps_taken(0.04, 1e-3, 0.0, 16) == 40
    assert steps_taken(0.04, 1e-3, 0.02, 1) == 40
    assert steps_taken(0.01, 1e-3, 0.02, 4) == 40  # a run inside the layer


def test_summary_n_steps_includes_the_startup_layer(tmp_path):
    cfg = load_config(SINGLE, ["solver.duration=0.04", "solver.step_size=1e-3",
                               "solver.compile=false", "solver.chunk=0.02",
                               "solver.startup_duration=0.02", "solver.startup_substeps=4",
                               "log.tensorboard=false"])
    summary = run(cfg, tmp_path / "run", quiet=True, figures=False).summary
    assert summary["n_steps"] == 80 + 20


def test_padded_neighbour_slots_stay_finite(five_agent_graph):
    """Agent 2 hears nobody: its padded in-neighbour slot must read zero, not 0 * x_j, which is
    NaN once x_j is infinite."""
    x = torch.zeros(1, 5, 2)
    x[0, 0] = math.inf  # agent 1 diverged
    e = five_agent_graph.upsilon(x)
    assert torch.isfinite(e[0, 1]).all() and torch.isfinite(e[0, 4]).all()  # agents 2 and 5
    assert not torch.isfinite(e[0, 2]).all()  # agent 3 hears agent 1


def test_divergence_names_the_agent_that_diverged_first():
    """Agent 3 starts at 1e150: it overflows within the first step, and the agent that hears
    it (agent 1) goes non-finite in the same step. The message names agent 3, not agent 1."""
    ex = build(load_config(FIVE, ["solver.compile=false", "solver.startup_duration=0",
                                  "agents.3.x0=[1e150, 0]"]))
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=0.01, method="split_rk4",
                                step_size=5e-4, record_every=0.01, divergence_bound=math.inf)
    assert result.divergence[0].startswith("agent 3:"), result.divergence[0]
    assert "(seen at the record t = 0.010 s)" in result.divergence[0]
