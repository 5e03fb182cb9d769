"""The Python API (issue 16): aci.run, Experiment.simulate with the config's solver, the example."""

from __future__ import annotations

import json
import os
import runpy

import numpy as np
import pytest
import torch
from conftest import ROOT

import aci
from aci.config import ConfigError, load_config
from aci.experiment import COMPILE_THRESHOLD_STEPS, build, compile_choice
from aci.solver import run_simulation

SINGLE = ROOT / "configs" / "single_agent.yaml"
SHORT = {"solver.duration": 0.05, "solver.compile": False, "log.tensorboard": False}


def test_run_from_a_path_with_overrides(tmp_path):
    result = aci.run(SINGLE, tmp_path / "run", overrides=SHORT, figures=False)
    assert isinstance(result, aci.RunResult)
    assert result.status == "complete" and result.run_dir == tmp_path / "run"
    assert result.config.solver.duration == 0.05
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["agents"] == result.summary["agents"]
    np.testing.assert_array_equal(result.trajectory.x[-1, 0, 0],
                                  result.summary["agents"][0]["final_state"])
    assert result.trajectory.x.shape == (6, 1, 1, 2)  # 5 records of 0.01 s and the start
    assert result.consensus() == [False]  # 0.05 s from [3, -1]


def test_run_from_raw_data_and_from_a_config_give_the_same_run(tmp_path):
    cfg = load_config(SINGLE, [f"{k}={str(v).lower()}" for k, v in SHORT.items()])
    a = aci.run(cfg, tmp_path / "a", figures=False)
    b = aci.run(cfg.to_dict(), tmp_path / "b", figures=False)
    c = aci.run(SINGLE, tmp_path / "c", overrides=SHORT, figures=False)
    for other in (b, c):
        np.testing.assert_array_equal(a.trajectory.x, other.trajectory.x)
        np.testing.assert_array_equal(a.trajectory.critic_weights, other.trajectory.critic_weights)


def test_run_reports_every_config_error_at_once(tmp_path):
    with pytest.raises(ConfigError) as info:
        aci.run(SINGLE, tmp_path / "x", overrides={"solver.step_size": -1, "agents.1.x0": [1.0]})
    assert len(info.value.messages) == 2
    assert not (tmp_path / "x").exists()


def test_experiment_simulate_uses_the_config_solver():
    """Equal, bitwise, to run_simulation called with cfg.solver's fields (as aci.train does),
    including the startup layer and the divergence bound; unequal to the old simulate defaults."""
    cfg = load_config(SINGLE, ["solver.duration=0.04", "solver.compile=false",
                               "solver.startup_duration=0.02", "solver.startup_substeps=4"])
    ex = build(cfg)
    s = cfg.solver
    mine = ex.simulate()
    reference = run_simulation(ex.loop, ex.initial_state, duration=s.duration, method=s.method,
                               step_size=s.step_size, record_every=s.record_every, chunk=s.chunk,
                               startup_duration=s.startup_duration,
                               startup_substeps=s.startup_substeps,
                               divergence_bound=s.divergence_bound)
    assert torch.equal(mine.states, reference.states)
    defaults = aci.simulate(ex.loop, ex.initial_state, duration=s.duration)  # RK4 at 1e-3
    assert not torch.equal(mine.states, defaults[1])
    shorter = ex.simulate(duration=0.01)
    assert len(shorter.times) == 2


@pytest.mark.parametrize("setting, duration, expected", [
    ("auto", 0.05, False), ("auto", 40.0, True), (True, 0.05, True), (False, 40.0, False)])
def test_compile_auto_compiles_long_runs_only(setting, duration, expected):
    cfg = load_config(SINGLE, [f"solver.compile={str(setting).lower()}",
                               f"solver.duration={duration}"])
    compiled, reason = compile_choice(cfg)
    assert compiled is expected
    steps = round(duration / cfg.solver.step_size)
    if setting == "auto":
        assert f"{steps} steps" in reason and str(COMPILE_THRESHOLD_STEPS) in reason
    if setting is False and steps > COMPILE_THRESHOLD_STEPS:
        assert "would pay for itself" in reason


def test_compile_defaults_to_auto_and_rejects_other_values():
    assert aci.ExperimentConfig().solver.compile == "auto"
    with pytest.raises(ConfigError, match="solver.compile: must be true, false or auto"):
        load_config(SINGLE, ["solver.compile=sometimes"])


def test_console_prints_the_run_directory_first_and_a_verdict_last(tmp_path, capsys):
    from aci.train import main

    out = tmp_path / "run"
    assert main(["--config", str(SINGLE), "--out", str(out), "--no-figures",
                 "--set", "solver.duration=0.05", "--set", "log.tensorboard=false"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(f"run directory: {out}")
    assert lines[1].startswith("compile: solver.compile: auto, 100 steps <=")
    assert lines[-1].startswith("consensus: no (||x_i(T)|| < 0.01; agents: 1 no)")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["compile"]["compiled"] is False


def test_a_compiling_run_says_what_its_first_interval_costs():
    from aci.runner import start_notes

    cfg = load_config(SINGLE)
    assert not any("first record interval" in line for line in start_notes(cfg, "r"))
    (reason, cost) = start_notes(cfg, "r", compiling=True)
    assert reason == "compile: r" and "first record interval builds the compiled steps" in cost


def test_the_example_script_runs(tmp_path, monkeypatch):
    """examples/network_in_python.py, shortened to 0.2 s (the default suite's budget)."""
    monkeypatch.setenv("ACI_EXAMPLE_DURATION", "0.2")
    monkeypatch.setenv("ACI_EXAMPLE_OUT", str(tmp_path / "run"))
    namespace = runpy.run_path(str(ROOT / "examples" / "network_in_python.py"), run_name="__main__")
    result = namespace["result"]
    assert result.status == "complete" and (tmp_path / "run" / "example.png").stat().st_size > 0
    assert result.trajectory.x.shape == (21, 1, 3, 2)
    assert os.path.samefile(result.run_dir, tmp_path / "run")


def test_run_into_a_run_directory_needs_overwrite(tmp_path):
    first = aci.run(SINGLE, tmp_path / "run", overrides=SHORT, figures=False)
    with pytest.raises(FileExistsError, match=r"already holds a run .*overwrite=True") as err:
        aci.run(SINGLE, tmp_path / "run", overrides={**SHORT, "solver.duration": 0.02},
                figures=False)
    assert str(tmp_path / "run") in str(err.value)
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == first.summary
    again = aci.run(SINGLE, tmp_path / "run", overrides={**SHORT, "solver.duration": 0.02},
                    figures=False, overwrite=True)
    assert again.summary["duration"] == pytest.approx(0.02)
