"""Batches of scenarios from a config (``scenarios.count``): draws, statistics, CLI, figures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from aci.config import ConfigError, load_config
from aci.experiment import build, scenario_initial_states
from aci.train import main
from aci.trajectory import Trajectory

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
FIVE = str(ROOT / "configs" / "five_agents.yaml")
# 0.1 s of the single-agent benchmark at dt = 1e-3, eager (RK4 is stable there, tests/test_resume.py)
SHORT = ["solver.duration=0.1", "solver.step_size=1e-3", "solver.compile=false",
         "solver.chunk=0.05"]


def test_scenario_zero_is_the_configured_run_and_the_others_are_drawn():
    cfg = load_config(FIVE, ["scenarios.count=6", "scenarios.spread=0.5", "seed=7"])
    x0, seeds = scenario_initial_states(cfg)
    configured = np.array([a.x0 for a in cfg.agents])
    assert x0.shape == (6, 5, 2) and seeds == [7, 8, 9, 10, 11, 12]
    np.testing.assert_array_equal(x0[0], configured)
    offsets = x0[1:] - configured
    assert np.all(np.abs(offsets) <= 0.5) and np.all(offsets != 0)
    assert len({tuple(o.ravel()) for o in offsets}) == 5  # every scenario its own draw
    again, _ = scenario_initial_states(cfg)
    np.testing.assert_array_equal(x0, again)  # seeded: the same batch every time
    uniform, _ = scenario_initial_states(load_config(
        FIVE, ["scenarios.count=200", "scenarios.initial_state=uniform", "scenarios.spread=3"]))
    assert np.all(np.abs(uniform[1:]) <= 3) and uniform[1:].std() > 1.5  # not around x0


def test_build_uses_the_configured_batch():
    cfg = load_config(SINGLE, ["scenarios.count=3"])
    ex = build(cfg)
    x0, seeds = scenario_initial_states(cfg)
    state = ex.loop.layout.unpack(ex.initial_state)
    np.testing.assert_array_equal(state["x"].numpy(), x0)
    # Identifier seeds differ per scenario, so do its initial weights.
    assert not np.array_equal(state["identifier_W"][0].numpy(),
                              state["identifier_W"][1].numpy())


@pytest.mark.parametrize("override, fragment", [
    ("scenarios.count=0", "scenarios.count"),
    ("scenarios.initial_state=gaussian", "valid: perturb, uniform"),
    ("scenarios.spread=-1", "scenarios.spread"),
    ("scenarios.consensus_tolerance=0", "scenarios.consensus_tolerance"),
    ("scenarios.seed=-3", "scenarios.seed"),
    ("scenarios.counts=3", "unknown key 'counts'"),
])
def test_bad_scenarios_are_config_errors(override, fragment):
    with pytest.raises(ConfigError, match=fragment.replace(".", r"\.")):
        load_config(SINGLE, [override])


@pytest.fixture(scope="module")
def batch_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "run"
    code = main(["--config", SINGLE, *sum((["--set", s] for s in SHORT), []), "--set",
                 "scenarios.count=4", "--set", "scenarios.spread=0.5", "--out", str(out), "--quiet"])
    assert code == 0
    return out


def test_batch_summary_statistics_match_the_trajectory(batch_run):
    summary = json.loads((batch_run / "summary.json").read_text())
    stats = summary["scenarios"]
    traj = Trajectory.load(batch_run / "trajectory.npz")
    assert stats["count"] == 4 and traj.x.shape[1] == 4
    w = traj.critic_weights[-1, :, 0, :3]  # (B, M)
    np.testing.assert_allclose(stats["agents"][0]["critic_weights"]["mean"], w.mean(0), rtol=1e-14)
    np.testing.assert_allclose(stats["agents"][0]["critic_weights"]["std"], w.std(0), rtol=1e-12)
    assert min(stats["agents"][0]["critic_weights"]["std"]) > 0  # scenarios differ
    norms = np.linalg.norm(traj.x[-1, :, 0], axis=-1)
    expected = float((norms < 0.01).mean())
    assert stats["consensus_fraction"] == expected and stats["diverged_fraction"] == 0.0
    assert [s["identifier_seed"] for s in stats["per_scenario"]] == [0, 1, 2, 3]
    # The summary's per-agent entries stay those of scenario 0.
    np.testing.assert_allclose(summary["agents"][0]["critic_weights"], w[0], rtol=1e-14)


def test_batch_scenario_zero_equals_the_single_run(batch_run, tmp_path):
    single = tmp_path / "single"
    assert main(["--config", SINGLE, *sum((["--set", s] for s in SHORT), []), "--out", str(single),
                 "--quiet", "--no-figures"]) == 0
    a = Trajectory.load(batch_run / "trajectory.npz")
    b = Trajectory.load(single / "trajectory.npz")
    # The batched and per-scenario paths agree to 1e-10 (tests/test_batching.py).
    np.testing.assert_allclose(a.critic_weights[:, 0], b.critic_weights[:, 0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.x[:, 0], b.x[:, 0], rtol=0, atol=1e-10)


def test_batch_figures_and_curves(batch_run):
    for name in ("scenario_outcomes.png", "scenario_weights.png", "states.png"):
        assert (batch_run / name).read_bytes()[:4] == b"\x89PNG", name
    acc = EventAccumulator(str(batch_run), size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert "scenarios/within_tolerance_fraction" in tags
    spread = [e.value for e in acc.Scalars("scenarios/critic_weight_spread/agent_1")]
    assert spread[0] == 0.0 and spread[-1] > 0  # same initial weights, then they part


def test_partly_diverged_batch_completes_and_counts_them(tmp_path, capsys):
    # Bound 3.2: the configured x(0) = [3, -1] stays inside, perturbations beyond it diverge
    # at the first check; not every scenario diverges, so the run completes (exit 0).
    out = tmp_path / "run"
    code = main(["--config", SINGLE, *sum((["--set", s] for s in SHORT), []), "--set",
                 "scenarios.count=8", "--set", "scenarios.spread=0.5", "--set",
                 "solver.divergence_bound=3.2", "--out", str(out), "--no-figures"])
    summary = json.loads((out / "summary.json").read_text())
    stats = summary["scenarios"]
    diverged = [s["diverged"] for s in stats["per_scenario"]]
    assert code == 0 and summary["status"] == "complete", summary["divergence"]
    assert not diverged[0] and 0 < sum(diverged) < 8
    assert stats["diverged_fraction"] == sum(diverged) / 8
    assert f"{sum(diverged)}/8 diverged" in capsys.readouterr().out
    traj = Trajectory.load(out / "trajectory.npz")
    kept = ~np.array(diverged)
    np.testing.assert_allclose(stats["agents"][0]["critic_weights"]["mean"],
                               traj.critic_weights[-1, kept, 0, :3].mean(0), rtol=1e-14)


def test_a_batch_diverges_when_every_scenario_does(tmp_path):
    out = tmp_path / "run"
    code = main(["--config", SINGLE, *sum((["--set", s] for s in SHORT), []), "--set",
                 "scenarios.count=3", "--set", "solver.divergence_bound=1", "--out", str(out),
                 "--quiet", "--no-figures"])
    summary = json.loads((out / "summary.json").read_text())
    assert code == 3 and summary["status"] == "diverged"
    assert summary["scenarios"]["diverged_fraction"] == 1.0
    assert all(a["critic_weights"] is None for a in summary["scenarios"]["agents"])


@pytest.mark.parametrize("tolerance", [2.5, 10.0])
def test_summary_says_consensus_and_names_the_agents_that_fail(tmp_path, capsys, tolerance):
    # 0.02 s of the five-agent network barely moves x(0) (norms 1.4, 3.2, 2.2, 2.8, 2.2): at
    # tolerance 2.5 agents 2 and 4 fail, at 10 none does. The exit status is 0 either way.
    out = tmp_path / "run"
    code = main(["--config", FIVE, "--set", "solver.duration=0.02", "--set", "solver.compile=false",
                 "--set", "scenarios.count=3", "--set", "scenarios.spread=0.5",
                 "--set", f"scenarios.consensus_tolerance={tolerance}", "--out", str(out),
                 "--no-figures", "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    traj = Trajectory.load(out / "trajectory.npz")
    norms = np.linalg.norm(traj.x[-1], axis=-1)  # (B, N)
    expected = [[i + 1 for i in range(5) if not norms[b, i] < tolerance] for b in range(3)]
    assert (expected[0] == [2, 4]) == (tolerance == 2.5) and (expected[0] == []) == (tolerance == 10.0)
    assert summary["failed_agents"] == expected[0]
    assert summary["consensus"] is (not expected[0])
    for b, s in enumerate(summary["scenarios"]["per_scenario"]):
        assert s["failed_agents"] == expected[b] and s["consensus"] is (not expected[b])


def test_actors_held_at_their_projection_bound_are_named(tmp_path, capsys):
    # 0.05 s of the five-agent network, agents 1 and 3 starting at ||Wa|| = 1.1180340 (their
    # [0.5, 1, 0, ...]): without a bound agent 3's critic pulls it outwards (to 1.1203) and agent
    # 1's inwards (to 1.1174). A bound of 1.118034 (sqrt(1.25) rounded up) on both holds agent 3
    # on it and never acts on agent 1, which must not be named; without bounds nobody is
    summaries, norms = {}, {}
    for tag, sets in (("free", []), ("bound", ["agents.1.actor.bound=1.118034", "agents.3.actor.bound=1.118034"])):
        out = tmp_path / tag
        code = main(["--config", FIVE, "--set", "solver.duration=0.05", "--set", "solver.compile=false",
                     *sum((["--set", x] for x in sets), []), "--out", str(out), "--no-figures"])
        assert code == 0
        summaries[tag] = json.loads((out / "summary.json").read_text()), capsys.readouterr().out
        norms[tag] = np.linalg.norm(Trajectory.load(out / "trajectory.npz").actor_weights[-1, 0], axis=-1)
    assert norms["free"][2] > 1.119 and norms["free"][0] < 1.118  # the premise: out for 3, in for 1
    assert abs(norms["bound"][2] - 1.118034) < 1e-6 * 1.118034 and norms["bound"][0] < 1.118
    summary, printed = summaries["bound"]
    assert summary["actors_at_bound"] == [3]
    assert "warning: the actors of agents 3 end at their projection bound" in printed
    summary, printed = summaries["free"]
    assert "actors_at_bound" not in summary and "projection bound" not in printed


def test_actors_at_bound_reads_every_scenario_and_skips_infinite_bounds():
    from types import SimpleNamespace

    from aci.trajectory import actors_at_bound

    weights = np.zeros((2, 3, 4))  # (B, N, M), the last record's actor weights
    weights[1, 0, :2] = [3.0, 4.0]  # agent 1 at ||Wa|| = 5 in scenario 1 only
    weights[0, 1, 0] = 5.0 * (1 - 1e-5)  # agent 2 just inside: not held
    weights[:, 2, 0] = 7.0  # agent 3 far beyond a bound it does not have
    traj = SimpleNamespace(last=lambda name: weights)
    assert actors_at_bound(traj, [5.0, 5.0, float("inf")]) == [1]
