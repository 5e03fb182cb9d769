"""Smoke test of the command line (python -m aci.train) and its run directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from aci.config import load_config
from aci.train import main

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("topology.png", "states.png", "consensus.png", "controls.png", "learning_errors.png",
           "value_weights.png")


def run_cli(*args, timeout=120):
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "aci.train", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    proc = run_cli("--config", SINGLE, "--set", "solver.duration=0.05", "--out", str(out),
                   "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # --quiet
    return out


def test_run_directory_files(run_dir):
    for name in ("config.yaml", "trajectory.npz", "summary.json", "checkpoint.pt", *FIGURES):
        assert (run_dir / name).is_file(), name
    assert list(run_dir.glob("events.out.tfevents.*"))  # the TensorBoard log
    for name in FIGURES:
        assert (run_dir / name).read_bytes()[:8] == PNG_MAGIC, name
    assert not list(run_dir.glob(".*.tmp"))  # atomic writes left nothing behind


def test_resolved_config_round_trips(run_dir):
    cfg = load_config(run_dir / "config.yaml")
    assert cfg == load_config(SINGLE, ["solver.duration=0.05"])


def test_summary_keys(run_dir):
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("agents", "wall_time_s", "n_steps", "step_size"):
        assert key in summary, key
    assert summary["status"] == "complete" and summary["diverged"] is False
    assert summary["interrupted"] is False and summary["signal"] is None
    assert summary["n_steps"] == 100  # 0.05 s at dt = 5e-4
    assert summary["step_size"] == 5e-4
    assert summary["wall_time_s"] > 0
    # Five records of 0.01 s each; accumulated in float, so compare to rounding.
    assert abs(summary["duration"] - 0.05) < 1e-12
    (agent,) = summary["agents"]
    for key in ("critic_weights", "actor_weights", "final_state", "cost"):
        assert key in agent, key
    assert len(agent["critic_weights"]) == 3 and len(agent["actor_weights"]) == 3
    assert len(agent["final_state"]) == 2
    assert np.all(np.isfinite(agent["final_state"]))
    # The cost is the integral of r = e'Qe + u'Ru (SPEC section 2; Q = I, R = 1, e = x: pinned,
    # no neighbours) over the run, checked against the trapezoid rule over the recorded
    # trajectory, with u = -1/2 g' dsigma' Wa written out for sigma = [x1^2, x2^2, x1 x2].
    with np.load(run_dir / "trajectory.npz") as data:
        times, x, wa = data["times"], data["x"][:, 0, 0], data["actor_weights"][:, 0, 0]
        policy = data["policy"][:, 0, 0, 0]
    x1, x2 = x[:, 0], x[:, 1]
    u = -0.5 * (np.cos(2 * x1) + 2) * (2 * wa[:, 1] * x2 + wa[:, 2] * x1)
    np.testing.assert_allclose(policy, u, rtol=0, atol=1e-12)  # O(10) products: rounding
    r = x1**2 + x2**2 + u**2
    trapezoid = float(np.sum(np.diff(times) * (r[1:] + r[:-1]) / 2))
    # Trapezoid error T h^2 |r''| / 12, with h^2 r'' from the records' second differences
    # (~0.3 here: 1.3e-3 before the factor 1.5 for r'' between the records; seen 9.6e-4). A
    # spurious 1/2 (0.26 off) or a missing u'Ru (its integral, checked below) would fail.
    tolerance = 1.5 * (times[-1] - times[0]) / 12 * np.abs(np.diff(r, 2)).max()
    assert abs(agent["cost"] - trapezoid) <= tolerance, (agent["cost"], trapezoid, tolerance)
    assert tolerance < 0.01 * trapezoid
    assert np.sum(np.diff(times) * (u[1:] ** 2 + u[:-1] ** 2) / 2) > 10 * tolerance
    # Learning moved the weights away from their initial value 1 (eta_c = 2, a large gain).
    assert not np.allclose(agent["critic_weights"], 1.0)


def test_trajectory_contents(run_dir):
    with np.load(run_dir / "trajectory.npz") as data:
        times, x, wc = data["times"], data["x"], data["critic_weights"]
        assert list(data["n_basis"]) == [3]
        summary = json.loads((run_dir / "summary.json").read_text())
        # Recorded every 0.01 s from 0 to 0.05 s: six records.
        np.testing.assert_allclose(times, np.linspace(0, 0.05, 6), rtol=0, atol=1e-12)
        assert x.shape == (6, 1, 1, 2) and wc.shape == (6, 1, 1, 3)
        np.testing.assert_array_equal(x[0, 0, 0], [3.0, -1.0])
        # summary.json is the last record of the trajectory, exactly.
        np.testing.assert_array_equal(x[-1, 0, 0], summary["agents"][0]["final_state"])
        np.testing.assert_array_equal(wc[-1, 0, 0], summary["agents"][0]["critic_weights"])
        assert data["cost"][-1, 0, 0] == summary["agents"][0]["cost"]


def test_bad_config_exits_2_with_one_line(tmp_path):
    proc = run_cli("--config", SINGLE, "--set", "solver.step_size=-1", "--out",
                   str(tmp_path / "bad"), "--quiet")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "solver.step_size" in lines[0] and "positive" in lines[0]
    assert not (tmp_path / "bad").exists()  # nothing written for an invalid config


@pytest.mark.parametrize("args, fragment", [
    (["--config", "does/not/exist.yaml"], "does not exist"),
    (["--config", SINGLE, "--set", "solver.bogus=1"], "'bogus'"),
    (["--config", SINGLE, "--set", "agents.1.Q=[[1, 2], [2, 1]]"], "agents.1.Q"),
    (["--config", SINGLE, "--set", "graph.pinning=[0]"], "reachable"),
    (["--config", SINGLE, "--set", "solver.step_size"], "KEY=VALUE"),
])
def test_bad_config_in_process(capsys, tmp_path, args, fragment):
    assert main([*args, "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert fragment in err
    assert "Traceback" not in err


def test_a_complete_run_has_nothing_to_resume(run_dir, capsys):
    assert main(["--resume", str(run_dir), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "complete" in err and len(err.strip().splitlines()) == 1


def test_out_into_a_run_directory_is_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--config", SINGLE, "--set", "solver.duration=0.02", "--set", "solver.compile=false",
            "--out", str(out), "--quiet", "--no-figures"]
    assert main(args) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert main([*args, "--set", "solver.duration=0.03"]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "--overwrite" in err and "--resume" in err
    assert len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # untouched
    assert main([*args, "--set", "solver.duration=0.03", "--overwrite"]) == 0
    # the old run's event file is gone: TensorBoard sees one run
    assert len(list(out.glob("events.out.tfevents.*"))) == 1
    assert json.loads((out / "summary.json").read_text())["duration"] == pytest.approx(0.03)
    # an empty directory, or one of other files, is no run directory
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    for d in ("empty", "other"):
        assert main([*args[:-4], "--out", str(tmp_path / d), "--quiet", "--no-figures"]) == 0
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"
