"""The recording policy (``record:``) and the records' stream to disk (aci/records.py).

Every comparison is exact: the statistics are the same NumPy operations on the same numbers
however the records were cut into blocks and parts, and a resumed run's records are bitwise the
uninterrupted run's (tests/test_resume.py).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from aci.api import run
from aci.checkpoint import CHECKPOINT, Checkpoint
from aci.config import ConfigError, from_dict, load_config
from aci.experiment import build
from aci.records import RecordPolicy, reduce, sample_agents
from aci.runner import StateWindow
from aci.solver import run_simulation
from aci.trajectory import PARTS, Trajectory
from benchmarks.large_network import large_network

FIVE = str(ROOT / "configs" / "five_agents.yaml")
# 0.12 s of the five-agent network at dt = 1e-3 with the split step (stable there without the
# startup layer; RK4 is not), eager: records 0..12, chunks of 2.
SHORT = ["solver.duration=0.12", "solver.step_size=1e-3", "solver.method=split_rk4", "solver.startup_duration=0",
         "solver.chunk=0.02", "solver.checkpoint_every=1", "solver.compile=false", "log.tensorboard=false"]
SOME = ["record.agents=[2, 5]", "record.quantiles=[0, 0.1, 0.5, 0.9, 1]"]


def arrays_of(run_dir):
    with np.load(run_dir / "trajectory.npz") as data:
        return {k: data[k] for k in data.files}


def assert_same_arrays(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def stop_after(n_records):
    calls = itertools.count(1)
    return lambda: next(calls) >= n_records


def test_the_defaults_keep_every_record_of_a_small_network_as_before(tmp_path):
    cfg = load_config(FIVE, SHORT)
    policy = RecordPolicy.from_config(cfg.record, 5)
    assert policy.agents == (0, 1, 2, 3, 4) and not policy.statistics
    run(cfg, tmp_path, quiet=True, figures=False)
    keys = set(arrays_of(tmp_path))
    assert keys == {"times", "x", "error", "policy", "applied_input", "critic_weights", "actor_weights",
                    "critic_gain_trace", "bellman_error", "identifier_error", "cost", "n_basis"}
    assert not (tmp_path / PARTS).exists()  # complete: consolidated into trajectory.npz
    # a large network keeps a sample in full, and the statistics
    big = RecordPolicy.from_config(cfg.record, 1000)
    assert big.agents == tuple(sample_agents(1000, 8)) and big.statistics
    assert big.agents[0] == 0 and big.agents[-1] == 999 and len(big.agents) == 8


def test_aggregates_equal_quantiles_of_the_full_records(tmp_path, monkeypatch):
    # blocks of 4 records, so that the weight change crosses block and part boundaries
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", 4)
    q = [0.0, 0.1, 0.5, 0.9, 1.0]
    run(load_config(FIVE, [*SHORT, "record.agents=all", "record.statistics=true", f"record.quantiles={q}"]),
        tmp_path, quiet=True, figures=False)
    traj = Trajectory.load(tmp_path / "trajectory.npz")
    assert traj.agents is None and traj.x.shape[:3] == (13, 1, 5)
    np.testing.assert_array_equal(traj.quantiles, q)
    critic_change = np.linalg.norm(np.diff(traj.critic_weights, axis=0, prepend=traj.critic_weights[:1]), axis=-1)
    actor_change = np.linalg.norm(np.diff(traj.actor_weights, axis=0, prepend=traj.actor_weights[:1]), axis=-1)
    per_agent = {"state_norm": np.linalg.norm(traj.x, axis=-1), "error_norm": np.linalg.norm(traj.error, axis=-1),
                 "bellman_error": np.abs(traj.bellman_error), "identifier_error": traj.identifier_error,
                 "critic_weight_change": critic_change, "actor_weight_change": actor_change}
    assert sorted(traj.statistics) == sorted(per_agent)
    assert critic_change[1:].min() > 0 and np.all(critic_change[0] == 0)  # the critic flows
    for name, values in per_agent.items():
        expected = np.moveaxis(np.quantile(values, q, axis=-1), 0, -1)  # (T, B, Q)
        np.testing.assert_array_equal(traj.statistics[name], expected, err_msg=name)
    # the extremes are the smallest and largest agent's
    np.testing.assert_array_equal(traj.statistics["state_norm"][..., -1], per_agent["state_norm"].max(-1))


def test_a_chunked_run_records_equal_an_unchunked_run(tmp_path, monkeypatch):
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", 4)
    chunked, unchunked = tmp_path / "chunked", tmp_path / "unchunked"
    parts = []
    real = Trajectory.arrays

    def counting(self):  # a part, or the pieces consolidated
        parts.append(len(self))
        return real(self)

    monkeypatch.setattr(Trajectory, "arrays", counting)
    cfg = load_config(FIVE, [*SHORT, *SOME])
    run(cfg, chunked, quiet=True, figures=False)
    assert len(parts) > 3  # the records went to disk in several parts
    run(load_config(FIVE, [*SHORT, *SOME, "solver.chunk=0.12", "solver.checkpoint_every=0"]), unchunked,
        quiet=True, figures=False)
    a = arrays_of(chunked)
    assert_same_arrays(a, arrays_of(unchunked))
    assert a["x"].shape == (13, 1, 2, 2) and list(a["agents"]) == [1, 4]
    assert a["ends_x"].shape == (2, 1, 5, 2)
    # ... and both equal the records evaluated in memory at once, reduced by the same policy
    ex = build(cfg)
    result = run_simulation(ex.loop, ex.initial_state, duration=0.12, method="split_rk4", step_size=1e-3,
                            record_every=0.01, chunk=0.02)
    full = Trajectory.from_states(ex.loop, result.times, result.states)
    once = reduce(full, RecordPolicy.from_config(cfg.record, 5)).arrays()
    for k, v in once.items():
        np.testing.assert_array_equal(a[k], v, err_msg=k)
    np.testing.assert_array_equal(a["ends_x"], full.x[[0, -1]])
    np.testing.assert_array_equal(a["ends_critic_weights"], full.critic_weights[[0, -1]])
    summary = Trajectory.load(chunked / "trajectory.npz")
    np.testing.assert_array_equal(summary.last("actor_weights"), full.actor_weights[-1])
    np.testing.assert_array_equal(summary.first("x"), full.x[0])


def test_the_run_holds_a_few_blocks_of_states_not_the_run(tmp_path, monkeypatch):
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", 2)
    longest = []
    append = StateWindow.append

    def watched(self, y):
        append(self, y)
        longest.append(len(self))

    monkeypatch.setattr(StateWindow, "append", watched)
    run(load_config(FIVE, [*SHORT, *SOME, "solver.chunk=0.12", "solver.checkpoint_every=0"]), tmp_path,
        quiet=True, figures=False)
    assert len(longest) == 12 and max(longest) <= 4  # two blocks and the newest record, of 13


@pytest.mark.parametrize("kill", [False, True])
def test_resume_with_some_agents_and_statistics_is_bitwise(tmp_path, monkeypatch, kill):
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", 4)
    cfg = load_config(FIVE, [*SHORT, *SOME, "log.tensorboard=true"])
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    if kill:  # a SIGKILL right after the periodic checkpoint at record 6: only the parts are on disk
        class Killed(Exception):
            pass

        saved = Checkpoint.save

        def save_then_kill(self, path):
            saved(self, path)
            if self.record_index == 6:
                raise Killed

        monkeypatch.setattr(Checkpoint, "save", save_then_kill)
        with pytest.raises(Killed):
            run(cfg, part, quiet=True, figures=False)
        monkeypatch.setattr(Checkpoint, "save", saved)
        assert not (part / "trajectory.npz").exists()
        assert len(Trajectory.load(part / "trajectory.npz")) == 4  # read from the parts
    else:
        run(cfg, part, quiet=True, figures=False, stop=stop_after(5))
        assert Checkpoint.load(part / CHECKPOINT).first_record == 4
    run(cfg, part, quiet=True, figures=False, resume=True)
    assert_same_arrays(arrays_of(whole), arrays_of(part))
    acc = EventAccumulator(str(part), size_guidance={"scalars": 0})
    acc.Reload()
    # every third record (log.every), each once: the resumed run purged what it logs again
    assert [e.step for e in acc.Scalars("consensus/state_norm/agent_2")] == list(range(0, 130, 30))


@pytest.mark.parametrize("setting, fragment", [
    ("record.agents=[1, 7]", "record.agents: agent 7 does not exist; the network's agents are 1..5"),
    ("record.agents=[0]", "record.agents: agent 0 does not exist"),
    ("record.agents=[2, 2]", "record.agents: an agent is listed twice"),
    ("record.agents=some", "record.agents: unknown 'some'"),
    ("record.agents=[]", "record.agents: expected all, auto or a non-empty list"),
    ("record.quantiles=[0.5, 1.5]", "record.quantiles: 1.5 is outside [0, 1]"),
    ("record.quantiles=[-0.1]", "record.quantiles: -0.1 is outside [0, 1]"),
    ("record.quantiles=0.5", "record.quantiles: expected a non-empty list"),
    ("record.statistics=sometimes", "record.statistics: must be true, false or auto"),
    ("record.sample=0", "record.sample: must be a number of agents >= 1"),
])
def test_bad_recording_policies_are_one_config_error(setting, fragment):
    with pytest.raises(ConfigError) as err:
        load_config(FIVE, [setting])
    assert len(err.value.messages) == 1 and err.value.messages[0].startswith(fragment), err.value.messages


@pytest.mark.slow
def test_a_large_network_logs_quantiles_and_draws_bands(tmp_path, monkeypatch):
    # 24 agents (above AUTO_ALL_AGENTS = 20): 8 kept in full, quantile tags, the band figures and
    # (with the drawing limit lowered) the graph's degree and depth summary
    monkeypatch.setattr("aci.figures_large.DRAWING_UP_TO", 10)
    d = large_network(24, duration=0.02)
    d["solver"].update(compile=False, record_every=0.01, chunk=0.01)
    d["extrapolation"]["redraw_every"] = 0.01
    cfg = from_dict(d)
    result = run(cfg, tmp_path, quiet=True, figures=True)
    traj = result.trajectory
    assert traj.recorded == sample_agents(24, 8) and traj.x.shape[:3] == (3, 1, 8)
    assert traj.statistics["state_norm"].shape == (3, 1, 7)
    assert len(result.summary["agents"]) == 24  # every agent's final weights and states
    for name in ("topology", "states", "consensus", "controls", "learning_errors", "value_weights"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000, name
    acc = EventAccumulator(str(tmp_path), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"consensus/state_norm/q0", "consensus/state_norm/q50", "consensus/state_norm/q100",
            "critic/abs_bellman_error/q95"} <= tags
    per_agent = {t.split("/")[-1] for t in tags if t.startswith("consensus/state_norm/agent_")}
    assert per_agent == {f"agent_{i + 1}" for i in sample_agents(24, 8)}
    logged = [e.value for e in acc.Scalars("consensus/state_norm/q100")]
    np.testing.assert_allclose(logged, traj.statistics["state_norm"][:, 0, -1], rtol=1e-7)  # float32


def test_band_figures_and_the_graph_summary_of_many_agents():
    # A synthetic run of 40 agents, 6 of them kept in full: the figures draw the stored
    # quantiles as bands (the median as the line), the kept agents as thin lines, and the graph
    # (above DRAWING_UP_TO agents) as its degree and depth histograms.
    import matplotlib.pyplot as plt

    from aci.figures_large import run_figures
    from aci.graph import Graph
    from aci.random_graphs import random_graph

    A, pin = random_graph(40, seed=3, pinned=2, max_in_degree=3)
    graph = Graph(A, pin)
    rng = np.random.default_rng(0)
    T, B, N, M = 21, 1, 40, 6
    scalar = lambda: np.abs(rng.normal(size=(T, B, N)))  # noqa: E731
    x = rng.normal(size=(T, B, N, 2)) * np.exp(-np.linspace(0, 3, T))[:, None, None, None]
    full = Trajectory(times=np.linspace(0, 2, T), x=x, error=0.5 * x, policy=rng.normal(size=(T, B, N, 1)),
                      applied_input=rng.normal(size=(T, B, N, 1)), critic_weights=rng.normal(size=(T, B, N, M)),
                      actor_weights=rng.normal(size=(T, B, N, M)), critic_gain_trace=scalar(),
                      bellman_error=scalar(), identifier_error=scalar(), cost=scalar(), n_basis=[M] * N)
    policy = RecordPolicy(N, tuple(sample_agents(N, 6)), True, (0.0, 0.25, 0.5, 0.75, 1.0))
    traj = reduce(full, policy)
    traj.ends = Trajectory.concatenate([full.rows(0, 1), full.rows(T - 1, T)])
    # with the options aci.plot and aci.train pass (aci.figures.figure_options): the basis blocks too
    figs = run_figures(traj, graph, feature_blocks=[["1"] * 3 + ["1·2"] * 3] * N)
    try:
        assert set(figs) == {"topology", "states", "consensus", "controls", "learning_errors", "value_weights"}
        ax = figs["states"].axes[0]
        assert len(ax.collections) == 2  # bands 0-100% and 25-75%
        median = ax.get_lines()[0].get_ydata()
        np.testing.assert_array_equal(median, np.median(np.linalg.norm(x[:, 0], axis=-1), axis=-1))
        assert len(ax.get_lines()) >= 1 + 6  # the median and the six agents kept in full
        assert len(figs["value_weights"].axes) == 6  # one panel per agent kept in full
        summary = figs["topology"]
        assert len(summary.axes) == 3 and f"{graph.n_agents} agents" in summary._suptitle.get_text()
        in_degrees = sum(p.get_height() for p in summary.axes[0].patches)
        assert in_degrees == N  # every agent in the in-degree histogram
    finally:
        for fig in figs.values():
            plt.close(fig)


@pytest.mark.slow
def test_resume_on_a_100_agent_network_is_bitwise(tmp_path):
    d = large_network(100, duration=0.04)
    d["solver"].update(compile=False, record_every=0.01, chunk=0.01, checkpoint_every=1)
    d["log"] = {"tensorboard": False}
    cfg = from_dict(d)
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    run(cfg, part, quiet=True, figures=False, stop=stop_after(2))
    assert Checkpoint.load(part / CHECKPOINT).status == "interrupted"
    run(cfg, part, quiet=True, figures=False, resume=True)
    a = arrays_of(whole)
    assert_same_arrays(a, arrays_of(part))
    assert a["x"].shape == (5, 1, 8, 2) and a["ends_x"].shape == (2, 1, 100, 2)
    assert torch.isfinite(torch.as_tensor(a["statistics_state_norm"])).all()


def test_the_large_network_config_and_the_outputs_comparison(tmp_path):
    cfg = from_dict(large_network(40, duration=1.0))
    pinning = np.asarray(cfg.graph.pinning)
    assert cfg.n_agents == 40 and (pinning > 0).sum() == 2  # 5% pinned
    assert (np.asarray(cfg.graph.adjacency) > 0).sum(axis=1).max() <= 3
    assert cfg.extrapolation.enabled and cfg.solver.method == "rk4_fused" and cfg.solver.duration == 1.0
    from benchmarks.same_outputs import differences

    for name, x in (("a", 1.0), ("b", 1.0), ("c", np.nextafter(1.0, 2.0))):
        (tmp_path / name).mkdir()
        np.savez(tmp_path / name / "trajectory.npz", x=np.array([0.0, x]))
        (tmp_path / name / "summary.json").write_text(f'{{"status": "complete", "wall_time_s": {x}}}')
    assert differences(tmp_path / "a", tmp_path / "b") == []
    assert differences(tmp_path / "a", tmp_path / "c") == ["trajectory.npz x: differs"]  # one ulp


def test_the_extrapolation_diagnostics_are_logged_in_slices(tmp_path, monkeypatch):
    # MAX_DIAGNOSTIC_NUMBERS bounds the points' intermediates per call (1: a record a call); the
    # curves are the same as in one call, to rounding (rows of a batch do not interact)
    from aci.logger import TensorBoardLogger

    ex = build(load_config(str(ROOT / "configs" / "five_agents_extrapolation.yaml")))
    states = ex.initial_state.expand(3, -1).clone()
    states[1:, :10] += 0.1 * torch.arange(1, 3, dtype=states.dtype)[:, None]
    logger = TensorBoardLogger(tmp_path, ex.loop)
    whole = logger._model_based(states)
    monkeypatch.setattr("aci.logger.MAX_DIAGNOSTIC_NUMBERS", 1)
    sliced = logger._model_based(states)
    logger.close()
    assert [tag for tag, _ in whole] == [tag for tag, _ in sliced] and len(whole) == 15  # 3 curves x 5 agents
    for (tag, a), (_, b) in zip(whole, sliced, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-300, err_msg=tag)
