"""Continuing a finished run (``--resume DIR --extend SECONDS``) and warm starts from a run
(``initial_weights: {from_run: DIR}``), issue 31.

Integration from record k depends only on the state at k and on k, so a run extended from its
final checkpoint must equal one longer run bitwise: the comparisons are exact.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_resume import SINGLE, assert_same_trajectory, ms, steps_of

from aci.api import extend, run
from aci.checkpoint import CHECKPOINT, Checkpoint, CheckpointError
from aci.config import ConfigError, load_config
from aci.controller import Controller
from aci.runner import start_notes
from aci.train import main

# 0.06 s of the single-agent benchmark at dt = 1e-3 (as tests/test_resume.py), extended to 0.1 s
SHORT = ["solver.duration=0.06", "solver.step_size=1e-3", "solver.chunk=0.03", "solver.compile=false"]
LONGER = [s if not s.startswith("solver.duration") else "solver.duration=0.1" for s in SHORT]


@pytest.mark.parametrize("extra, block", [
    (["solver.method=rk4"], None), (["solver.method=split_rk4", "scenarios.count=2"], None),
    # evaluation blocks of 4 records: the checkpoint holds records 4-6, trajectory.npz 0-3
    (["solver.method=split_rk4"], 4)])
def test_an_extended_run_equals_one_longer_run(tmp_path, extra, block, monkeypatch):
    if block is not None:
        monkeypatch.setattr("aci.trajectory.BLOCK_RECORDS", block)
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(load_config(SINGLE, [*LONGER, *extra]), whole, quiet=True, figures=False)
    run(load_config(SINGLE, [*SHORT, *extra]), part, quiet=True, figures=False)
    assert main(["--resume", str(part), "--extend", "0.04", "--quiet", "--no-figures"]) == 0
    a, b = Checkpoint.load(whole / CHECKPOINT), Checkpoint.load(part / CHECKPOINT)
    assert b.status == "complete" and b.time == a.time == 0.1
    assert b.first_record == (8 if block else 0)
    assert np.array_equal(a.state.numpy(), b.state.numpy())  # the final states, bitwise
    assert_same_trajectory(whole, part)  # every record of the whole run, bitwise
    sa = json.loads((whole / "summary.json").read_text())
    sb = json.loads((part / "summary.json").read_text())
    assert sa["agents"] == sb["agents"] and sa["n_steps"] == sb["n_steps"]
    assert sb["duration"] == 0.1 and sa.get("scenarios") == sb.get("scenarios")
    # config.yaml is the longer run's; TensorBoard holds every record once
    assert load_config(part / "config.yaml") == load_config(whole / "config.yaml")
    assert steps_of(part) == ms(11)
    # and once more through the API, from the extended run
    result = extend(part, 0.02, figures=False)
    assert result.status == "complete" and result.trajectory.times[-1] == 0.12
    assert len(result.trajectory) == 13


def test_an_interrupted_extension_resumes(tmp_path):
    cfg = load_config(SINGLE, SHORT)
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(load_config(SINGLE, LONGER), whole, quiet=True, figures=False)
    run(cfg, part, quiet=True, figures=False)
    calls = iter(range(100))
    summary = extend(part, 0.04, stop=lambda: next(calls) >= 2, figures=False).summary
    assert summary["status"] == "interrupted"
    # config.yaml already holds the longer duration: a plain --resume continues the extension
    assert main(["--resume", str(part), "--quiet", "--no-figures"]) == 0
    assert_same_trajectory(whole, part)


def test_extend_refuses_what_it_cannot_continue(tmp_path, capsys):
    def error(args):
        assert main([*map(str, args), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        return err

    done = tmp_path / "done"
    run(load_config(SINGLE, SHORT), done, quiet=True, figures=False)
    for bad in ("0", "-1", "nan", "inf"):
        assert "positive number of seconds" in error(["--resume", done, "--extend", bad])
    assert "whole number of solver.record_every = 0.01 s" in error(
        ["--resume", done, "--extend", "0.015"])
    assert "not a run directory" in error(["--resume", tmp_path / "nowhere", "--extend", "1"])
    assert "give it with --resume" in error(["--config", SINGLE, "--extend", "1"])
    assert "--extend SECONDS" in error(["--resume", done])  # complete: resume says how to extend
    diverged = tmp_path / "diverged"
    assert run(load_config(SINGLE, [*SHORT, "solver.divergence_bound=1"]), diverged,
               quiet=True, figures=False).status == "diverged"
    err = error(["--resume", diverged, "--extend", "1"])
    assert "diverged" in err and "extending it would go on from a diverged state" in err
    (tmp_path / "fresh").mkdir()
    (tmp_path / "fresh" / "config.yaml").write_text((done / "config.yaml").read_text())
    assert "no checkpoint" in error(["--resume", tmp_path / "fresh", "--extend", "1"])
    # a config that differs in more than the duration is not an extension
    other = load_config(SINGLE, [*LONGER, "agents.1.critic.eta_c=3"])
    with pytest.raises(CheckpointError, match="differs"):
        run(other, done, resume=True)
    with pytest.raises(CheckpointError, match="positive"):
        extend(done, 0)
    with pytest.raises(ConfigError):
        (done / "config.yaml").write_text("solver: {duration: -1}\n")
        extend(done, 1.0)


def _warm(source, **extra):
    start = json.dumps({"from_run": str(source), **extra})
    return [f"agents.1.critic.initial_weights={start}", f"agents.1.actor.initial_weights={start}"]


def test_from_run_starts_exactly_at_the_runs_final_weights(tmp_path):
    source = run(load_config(SINGLE, [*SHORT, "scenarios.count=2"]), tmp_path / "source",
                 quiet=True, figures=False)
    for scenario in (0, 1):
        extra = {"scenario": scenario} if scenario else {}
        warm = run(load_config(SINGLE, [*SHORT, *_warm(source.run_dir, **extra)]),
                   tmp_path / f"warm{scenario}", quiet=True, figures=False)
        for name in ("critic_weights", "actor_weights"):
            final = getattr(source.trajectory, name)[-1, scenario]
            start = getattr(warm.trajectory, name)[0, 0]
            assert np.array_equal(start, final), name  # bitwise
            assert not np.array_equal(start, getattr(source.trajectory, name)[0, scenario])
    assert warm.config.agents[0].critic.initial_weights == {"from_run": str(source.run_dir),
                                                            "scenario": 1}
    assert f"a warm start from the final weights of {source.run_dir} (scenario 1)" in "\n".join(
        start_notes(warm.config, ""))
    # the controller of scenario 1 holds the same final weights
    controller = Controller.from_run(source.run_dir, scenario=1)
    np.testing.assert_array_equal(controller.actor_weights.numpy(),
                                  source.trajectory.actor_weights[-1, 1])


def test_from_run_errors_name_the_run_the_agent_and_the_sizes(tmp_path):
    source = run(load_config(SINGLE, SHORT), tmp_path / "source", quiet=True, figures=False)

    def error(start, *settings):
        with pytest.raises(ConfigError) as info:
            load_config(SINGLE, [*settings, f"agents.1.critic.initial_weights={json.dumps(start)}"])
        return str(info.value)

    assert "no run directory" in error({"from_run": str(tmp_path / "nowhere")})
    assert "scenarios 0..0" in error({"from_run": str(source.run_dir), "scenario": 1})
    assert "unknown keys ['scenarios']" in error({"from_run": str(source.run_dir), "scenarios": 1})
    err = error({"from_run": str(source.run_dir)}, "agents.1.basis.kind=polynomial",
                "agents.1.basis.degree=4")
    assert "agent 1's basis is 'polynomial' here but 'quadratic' in the run" in err
    # the same kind, another size: the run's config says polynomial, its weights are 3
    other = tmp_path / "other"
    other.mkdir()
    for name in ("summary.json", "trajectory.npz"):
        (other / name).write_bytes((source.run_dir / name).read_bytes())
    (other / "config.yaml").write_text((source.run_dir / "config.yaml").read_text().replace(
        "kind: quadratic", "kind: polynomial"))
    err = error({"from_run": str(other)}, "agents.1.basis.kind=polynomial", "agents.1.basis.degree=4")
    assert "agents.1.critic.initial_weights: agent 1's basis has 12 functions here but 3 in the run" in err
    diverged = run(load_config(SINGLE, [*SHORT, "solver.divergence_bound=1"]), tmp_path / "diverged",
                   quiet=True, figures=False)
    assert "diverged" in error({"from_run": str(diverged.run_dir)})
