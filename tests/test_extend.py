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
from aci.train import main

# 0.06 s of the single-agent benchmark at dt = 1e-3 (as tests/test_resume.py), extended to 0.1 s
SHORT = ["solver.duration=0.06", "solver.step_size=1e-3", "solver.chunk=0.03", "solver.compile=false"]
LONGER = [s if not s.startswith("solver.duration") else "solver.duration=0.1" for s in SHORT]


@pytest.mark.parametrize("extra", [["solver.method=rk4"], ["solver.method=split_rk4", "scenarios.count=2"]])
def test_an_extended_run_equals_one_longer_run(tmp_path, extra, capsys):
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(load_config(SINGLE, [*LONGER, *extra]), whole, quiet=True, figures=False)
    run(load_config(SINGLE, [*SHORT, *extra]), part, quiet=True, figures=False)
    assert main(["--resume", str(part), "--extend", "0.04", "--quiet", "--no-figures"]) == 0
    a, b = Checkpoint.load(whole / CHECKPOINT), Checkpoint.load(part / CHECKPOINT)
    assert b.status == "complete" and b.time == a.time == 0.1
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
