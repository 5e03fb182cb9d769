"""Checkpoints and --resume: an interrupted and resumed run equals the uninterrupted one.

With fixed steps every interval depends only on its start state and its index, and the
checkpoint holds the full state (the identifier's random initial weights included), so the
resumed run must be bitwise equal, not merely within 1e-12: the comparisons are exact.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from aci.api import run
from aci.checkpoint import CHECKPOINT, Checkpoint, CheckpointError
from aci.config import load_config
from aci.train import main
from aci.trajectory import Trajectory

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
# 0.12 s of the single-agent benchmark at dt = 1e-3 (RK4 is stable there for eta_c = 2: the
# critic's rate eta_c / nu = 400 /s, the RISE loop's |lambda| ~ 500 /s), chunks of 0.02 s and a
# checkpoint after each chunk.
SHORT = ["solver.duration=0.12", "solver.step_size=1e-3", "solver.chunk=0.02",
         "solver.checkpoint_every=1", "solver.compile=false"]


def assert_same_trajectory(a_dir, b_dir):
    a, b = Trajectory.load(a_dir / "trajectory.npz"), Trajectory.load(b_dir / "trajectory.npz")
    for name in a.__dataclass_fields__:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                      err_msg=name)


def steps_of(run_dir, tag="critic/weights/agent_1/w01"):
    """The logged steps of ``tag``; there must be one event file."""
    assert len(list(run_dir.glob("events.out.tfevents.*"))) == 1
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


def ms(n_records):
    """The steps of records 0..n_records-1 of 10 ms: simulated milliseconds."""
    return list(range(0, 10 * n_records, 10))


def stop_after(n_records):
    """A stop request after ``n_records`` more records (the run checks it at every record)."""
    calls = itertools.count(1)
    return lambda: next(calls) >= n_records


@pytest.mark.parametrize("method, extra", [
    ("rk4", []), ("split_rk4", []), ("rk4", ["scenarios.count=3"]),
    # a startup layer of 0.06 s: the interruption after 5 records falls inside it
    ("split_rk4", ["solver.startup_duration=0.06", "solver.startup_substeps=4"]),
])
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, method, extra):
    cfg = load_config(SINGLE, [*SHORT, f"solver.method={method}", *extra])
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    summary = run(cfg, part, quiet=True, figures=False, stop=stop_after(5)).summary
    assert summary["status"] == "interrupted" and summary["interrupted"] is True
    ckpt = Checkpoint.load(part / CHECKPOINT)
    assert ckpt.status == "interrupted" and ckpt.record_index == 5  # between two chunks
    summary = run(cfg, part, quiet=True, figures=False, resume=True).summary
    assert summary["status"] == "complete"
    assert Checkpoint.load(part / CHECKPOINT).status == "complete"
    assert_same_trajectory(whole, part)
    a = json.loads((whole / "summary.json").read_text())
    b = json.loads((part / "summary.json").read_text())
    # 0.12 s at 1e-3; with the startup layer 0.06 s of it at 1e-3 / 4: 240 + 60 steps
    steps = 300 if "solver.startup_substeps=4" in extra else 120
    assert a["agents"] == b["agents"] and a["n_steps"] == b["n_steps"] == steps
    assert a.get("scenarios") == b.get("scenarios")
    # Every record is logged once: the resumed log continues at record 6.
    assert steps_of(part) == ms(13)


def test_a_run_without_the_critic_gain_resumes_bitwise(tmp_path):
    """configs/five_agents_extrapolation.yaml's evaluation update carries no gain in its state
    (``ClosedLoop.carries_gain``): its checkpoint, resume, records and summary work without it,
    and the resumed run equals the uninterrupted one bitwise (0.3 s, redraws every 0.05 s, an
    interruption after 5 records, between two evaluations)."""
    cfg = load_config(ROOT / "configs" / "five_agents_extrapolation.yaml",
                      ["solver.duration=0.3", "solver.chunk=0.05", "solver.checkpoint_every=1",
                       "solver.compile=false", "extrapolation.redraw_every=0.05", "log.tensorboard=false"])
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    assert run(cfg, part, quiet=True, figures=False, stop=stop_after(5)).summary["status"] == "interrupted"
    ckpt = Checkpoint.load(part / CHECKPOINT)
    assert ckpt.states.shape[-1] == 5 * (2 + 10 + 10 + 1 + 50 * 2)  # x, Wc, Wa, cost, offsets: no gamma
    assert run(cfg, part, quiet=True, figures=False, resume=True).summary["status"] == "complete"
    assert_same_trajectory(whole, part)
    a = json.loads((whole / "summary.json").read_text())
    b = json.loads((part / "summary.json").read_text())
    assert a["agents"] == b["agents"]


@pytest.mark.parametrize("block", [2, 4, 5])
def test_the_checkpoint_holds_one_block_and_trajectory_npz_the_rest(tmp_path, monkeypatch, block):
    # Blocks of 2, 4 or 5 records: stopped at record 5, the checkpoint keeps records 4-5, 4-5 or
    # 5 and takes records 0..3 (or 0..4) from trajectory.npz; the resumed run evaluates the
    # block again whole, so the result is still bitwise the uninterrupted run's.
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", block)
    cfg = load_config(SINGLE, SHORT)
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    run(cfg, part, quiet=True, figures=False, stop=stop_after(5))
    ckpt = Checkpoint.load(part / CHECKPOINT)
    assert ckpt.record_index == 5 and len(ckpt.times) == 6
    assert ckpt.first_record == 5 // block * block and len(ckpt.states) == 6 - ckpt.first_record
    assert len(Trajectory.load(part / "trajectory.npz")) == 6
    run(cfg, part, quiet=True, figures=False, resume=True)
    assert_same_trajectory(whole, part)
    assert steps_of(part) == ms(13)


def test_records_are_evaluated_in_blocks_counted_from_record_0(monkeypatch):
    # The contract behind the bitwise resume: a record's row is always evaluated with the same
    # rows, the block of BLOCK_RECORDS records that holds it, wherever the given range starts.
    # (On this CPU the evaluation happens to be row-independent, so the resume tests alone
    # cannot show a broken grouping; this test sees the groups themselves.)
    import types

    import torch

    import aci.trajectory as trajectory

    monkeypatch.setattr(trajectory, "BLOCK_RECORDS", 4)
    groups = []

    def derived(loop, t, y):
        groups.append([round(float(v) * 100) for v in t])
        return {name: y[:, :1] for name in ("x", "error", "policy", "applied_input",
                                            "critic_weights", "actor_weights",
                                            "critic_gain_trace", "bellman_error",
                                            "identifier_error", "cost")}

    monkeypatch.setattr(trajectory, "_derived", derived)
    loop = types.SimpleNamespace(critic=types.SimpleNamespace(
        basis=types.SimpleNamespace(n_basis_per_agent=[1])))
    records = torch.arange(3, 13, dtype=torch.float64)
    traj = trajectory.Trajectory.from_states(loop, records / 100, records[:, None, None],
                                             first_record=3)
    assert groups == [[3], [4, 5, 6, 7], [8, 9, 10, 11], [12]]
    np.testing.assert_array_equal(traj.x[:, 0, 0], records.numpy())
    assert trajectory.block_start(7, 1) == 4 and trajectory.block_records(2000) == 2


def test_resume_needs_the_records_before_the_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", 4)
    cfg = load_config(SINGLE, SHORT)
    run(cfg, tmp_path, quiet=True, figures=False, stop=stop_after(5))
    # An interrupted run keeps the records before its checkpoint in trajectory.parts, and
    # consolidates all of them into trajectory.npz for the readers; either one resumes it.
    assert [p.name for p in (tmp_path / "trajectory.parts").iterdir()] == ["000000000-000000004.npz"]
    (tmp_path / "trajectory.npz").unlink()
    shutil.rmtree(tmp_path / "trajectory.parts")
    with pytest.raises(CheckpointError, match="trajectory.parts"):
        run(cfg, tmp_path, quiet=True, figures=False, resume=True)


def test_an_interrupted_run_resumes_from_trajectory_npz_alone(tmp_path, monkeypatch):
    # A run directory whose records before the checkpoint are only in trajectory.npz (as every
    # run directory before trajectory.parts): its records 0..3 become the first part.
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", 4)
    cfg = load_config(SINGLE, SHORT)
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    run(cfg, part, quiet=True, figures=False, stop=stop_after(5))
    shutil.rmtree(part / "trajectory.parts")
    run(cfg, part, quiet=True, figures=False, resume=True)
    assert_same_trajectory(whole, part)
    assert not (part / "trajectory.parts").exists()  # complete: the parts are consolidated


def test_a_periodic_checkpoint_writes_the_records_it_does_not_hold(tmp_path, monkeypatch):
    # A hard kill after a periodic checkpoint leaves trajectory.npz of that checkpoint: stop the
    # run inside on_chunk right after the checkpoint at record 6 (chunks of 2 records), as a
    # SIGKILL would, and resume from what is on disk.
    monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", 4)
    cfg = load_config(SINGLE, SHORT)
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)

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
    ckpt = Checkpoint.load(part / CHECKPOINT)
    assert ckpt.status == "running" and ckpt.first_record == 4 and len(ckpt.states) == 3
    assert len(Trajectory.load(part / "trajectory.npz")) == 4  # the complete block 0..3
    run(cfg, part, quiet=True, figures=False, resume=True)
    assert_same_trajectory(whole, part)
    assert steps_of(part) == ms(13)


def test_resume_after_a_crash_purges_what_the_lost_records_logged(tmp_path):
    # A killed run (SIGKILL) has logged records after its last checkpoint; the resumed run
    # logs them again, and TensorBoard's purge_step must hide the first copies.
    cfg = load_config(SINGLE, SHORT)
    run(cfg, tmp_path, quiet=True, figures=False, stop=stop_after(5))
    ckpt = Checkpoint.load(tmp_path / CHECKPOINT)
    # Roll the checkpoint back to the chunk boundary at record 4, as if killed after record 5.
    assert ckpt.first_record == 0  # the 6 records lie in the first block
    Checkpoint(times=ckpt.times[:5], states=ckpt.states[:5], config=ckpt.config,
               status="running", wall_time_s=ckpt.wall_time_s).save(tmp_path / CHECKPOINT)
    # ... and the event file ends in half a record, as a kill in mid-write leaves it.
    (events,) = tmp_path.glob("events.out.tfevents.*")
    with open(events, "ab") as f:
        f.write(b"\x10\x00\x00")
    assert steps_of(tmp_path) == ms(6)
    run(cfg, tmp_path, quiet=True, figures=False, resume=True)
    assert steps_of(tmp_path) == ms(13)


def test_resume_refuses_what_it_cannot_continue(tmp_path, capsys):
    cfg = load_config(SINGLE, SHORT)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        run(cfg, tmp_path / "empty", resume=True)
    run(cfg, tmp_path / "done", quiet=True, figures=False)
    with pytest.raises(CheckpointError, match="complete"):
        run(cfg, tmp_path / "done", resume=True)
    other = load_config(SINGLE, [*SHORT, "agents.1.critic.eta_c=3"])
    with pytest.raises(CheckpointError, match="differs"):
        run(other, tmp_path / "done", resume=True)
    assert main(["--resume", str(tmp_path / "done"), "--set", "solver.duration=1"]) == 2
    assert "do not apply" in capsys.readouterr().err
    assert main(["--resume", str(tmp_path / "nowhere")]) == 2
    assert "config.yaml" in capsys.readouterr().err


def test_sigterm_checkpoints_and_the_checkpoint_resumes(tmp_path):
    # A real process, stopped by SIGTERM right after its first periodic checkpoint. 0.6 s at
    # dt = 2e-3 (RK4 stable: h * 500 /s = 1) is ~1200 right-hand sides, a few seconds here; the
    # first checkpoint comes after 0.05 s, so the signal arrives with most of the run ahead.
    overrides = ["solver.duration=0.6", "solver.step_size=2e-3", "solver.chunk=0.05",
                 "solver.checkpoint_every=1", "solver.compile=false"]
    out = tmp_path / "killed"
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    args = [sys.executable, "-m", "aci.train", "--config", SINGLE, "--out", str(out), "--quiet"]
    for o in overrides:
        args += ["--set", o]
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / CHECKPOINT).exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "--resume" in err and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] == "SIGTERM"
    ckpt = Checkpoint.load(out / CHECKPOINT)
    assert ckpt.status == "interrupted" and 5 <= ckpt.record_index < 60
    assert main(["--resume", str(out), "--quiet", "--no-figures"]) == 0
    whole = tmp_path / "whole"
    run(load_config(SINGLE, overrides), whole, quiet=True, figures=False)
    assert_same_trajectory(whole, out)
    assert steps_of(out) == ms(61)


def _train_process(out, overrides):
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    args = [sys.executable, "-m", "aci.train", "--config", SINGLE, "--out", str(out), "--quiet",
            "--no-figures", *sum((["--set", o] for o in overrides), [])]
    return subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _interrupt(proc, when):
    """SIGINT once ``when()`` holds; returns the exit status and stderr."""
    try:
        deadline = time.monotonic() + 120
        while not when():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the moment never came within 120 s"
            time.sleep(0.005)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err


def _loading_torch(pid) -> bool:
    """Whether process ``pid`` has begun to load torch's library (its imports take seconds)."""
    try:
        return "libtorch" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc/PID/maps")
def test_ctrl_c_while_importing_exits_130_without_a_traceback(tmp_path):
    # Once torch's library is mapped the process is in aci.train's imports (aci itself imports
    # nothing eagerly); before that it is the interpreter's own start, out of aci's reach.
    proc = _train_process(tmp_path / "run", SHORT)
    code, err = _interrupt(proc, lambda: _loading_torch(proc.pid))
    assert code == 128 + signal.SIGINT, err
    assert "Traceback" not in err and "interrupted (SIGINT) before the run started" in err, err
    assert not (tmp_path / "run").exists()


def test_ctrl_c_once_the_config_is_written_exits_130_and_resumes(tmp_path, capsys):
    # The directory and its config come before anything slow; a Ctrl-C from then on, before
    # the first checkpoint or after it, leaves a directory that --resume continues.
    out = tmp_path / "run"
    code, err = _interrupt(_train_process(out, SHORT), (out / "config.yaml").is_file)
    assert code == 128 + signal.SIGINT, err
    assert "Traceback" not in err and f"--resume {out}" in err, err
    assert main(["--resume", str(out), "--quiet", "--no-figures"]) == 0
    if "before the first checkpoint" in err:
        assert "starting it from t = 0" in capsys.readouterr().err
    run(load_config(SINGLE, SHORT), tmp_path / "whole", quiet=True, figures=False)
    assert_same_trajectory(tmp_path / "whole", out)
    assert steps_of(out) == ms(13)  # one event file, every record once


def test_resume_without_a_checkpoint_starts_from_0_and_says_so(tmp_path, capsys, monkeypatch):
    # Ctrl-C while the experiment is built (before the run loop): the directory holds the
    # config and the start's event file, no checkpoint.
    import aci.runner

    def interrupted(cfg):
        raise KeyboardInterrupt

    out = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(aci.runner, "build", interrupted)
        assert main(["--config", SINGLE, *sum((["--set", o] for o in SHORT), []), "--out",
                     str(out), "--quiet"]) == 128 + signal.SIGINT
    err = capsys.readouterr().err
    assert "Traceback" not in err and "before the first checkpoint" in err
    assert f"python -m aci.train --resume {out}" in err
    assert (out / "config.yaml").is_file() and not (out / CHECKPOINT).exists()
    assert main(["--resume", str(out), "--quiet", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert f"{out} has no checkpoint yet" in err and "starting it from t = 0" in err
    run(load_config(SINGLE, SHORT), tmp_path / "whole", quiet=True, figures=False)
    assert_same_trajectory(tmp_path / "whole", out)
