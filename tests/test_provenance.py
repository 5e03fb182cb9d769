"""Provenance in summary.json and TensorBoard, and the run's torch thread count (issue 31)."""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
import sys

import numpy
import pytest
import torch
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.util import tensor_util

import aci
from aci.provenance import NOT_REPRODUCED, git_commit
from aci.threads import DEFAULT_THREADS, check_threads, run_threads
from aci.train import main as train_main

SINGLE = ROOT / "configs" / "single_agent.yaml"
SHORT = {"solver.duration": 0.03, "solver.compile": False, "log.tensorboard": False}


def test_the_summary_records_versions_call_and_config_hash(tmp_path):
    result = aci.run(SINGLE, tmp_path / "run", overrides=SHORT, figures=False)
    record = result.summary["provenance"]
    assert record["torch_version"] == torch.__version__
    assert record["numpy_version"] == numpy.__version__
    assert record["python_version"] == platform.python_version()
    assert record["platform"] == platform.platform()
    assert record["aci_version"] not in ("", None)
    # the hash is of config.yaml as written: equal hashes, equal configs
    written = (tmp_path / "run" / "config.yaml").read_bytes()
    assert record["config_sha256"] == hashlib.sha256(written).hexdigest()
    assert record["invocation"] == (f"aci.run({str(SINGLE)!r}, out_dir={str(tmp_path / 'run')!r}, "
                                    f"overrides={SHORT!r})")
    assert record["resumed"] is False
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["provenance"] == record


def test_the_git_commit_is_the_checkouts():
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    if head.returncode != 0:
        pytest.skip("not a git checkout")
    assert git_commit()["commit"] == head.stdout.strip()
    assert git_commit(ROOT.parent / "no such directory") is None
    # a directory inside the checkout that is not at its top is not the package of that checkout
    assert git_commit(ROOT / "docs" / "img") is None


def test_the_cli_records_its_command_line_in_the_summary_and_tensorboard(tmp_path):
    out = tmp_path / "run"
    argv = ["--config", str(SINGLE), "--out", str(out), "--quiet", "--no-figures",
            "--set", "solver.duration=0.03", "--set", "solver.compile=false"]
    assert train_main(argv) == 0
    record = json.loads((out / "summary.json").read_text())["provenance"]
    assert record["invocation"].startswith(f"python -m aci.train --config {SINGLE} --out {out}")
    assert record["invocation"].endswith("--set solver.duration=0.03 --set solver.compile=false")
    acc = EventAccumulator(str(out)).Reload()
    (text,) = acc.Tensors("run/provenance/text_summary")
    table = tensor_util.make_ndarray(text.tensor_proto).item().decode()
    assert f"| config_sha256 | `{record['config_sha256']}` |" in table
    assert f"| torch_version | `{torch.__version__}` |" in table


def test_a_resumed_run_differs_from_the_whole_one_only_in_the_unreproduced_keys(tmp_path):
    overrides = {**SHORT, "solver.duration": 0.04, "solver.chunk": 0.01,
                 "solver.checkpoint_every": 1}
    whole = aci.run(SINGLE, tmp_path / "whole", overrides=overrides, figures=False).summary
    calls = iter(range(100))
    aci.run(SINGLE, tmp_path / "part", overrides=overrides, figures=False,
            stop=lambda: next(calls) >= 2)
    part = aci.run(SINGLE, tmp_path / "part", overrides=overrides, figures=False,
                   resume=True).summary
    assert part["provenance"]["resumed"] is True
    assert part["provenance"]["config_sha256"] == whole["provenance"]["config_sha256"]
    assert part["provenance"]["invocation"] != whole["provenance"]["invocation"]
    strip = lambda s: {k: v for k, v in s.items() if k not in NOT_REPRODUCED}  # noqa: E731
    assert strip(part) == strip(whole)
    assert set(whole) - set(strip(whole)) == set(NOT_REPRODUCED)


def test_run_sets_the_thread_count_and_restores_it(tmp_path):
    before = torch.get_num_threads()
    result = aci.run(SINGLE, tmp_path / "run", overrides=SHORT, figures=False, threads=2)
    assert result.summary["provenance"]["torch_threads"] == 2
    assert torch.get_num_threads() == before


def test_the_default_thread_count_is_the_rule_unless_omp_num_threads_is_set(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert run_threads(None, 5, False)[0] == DEFAULT_THREADS
    assert run_threads(None, 50, True)[0] == DEFAULT_THREADS
    assert run_threads(3, 5, False) == (3, "threads: 3 (asked for)")
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert run_threads(None, 5, False) == (2, "threads: 2 (OMP_NUM_THREADS)")


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_a_bad_thread_count_is_refused(tmp_path, bad):
    with pytest.raises(ValueError, match=r"threads must be a whole number >= 1"):
        check_threads(bad)
    with pytest.raises(ValueError, match=r"threads must be a whole number >= 1"):
        aci.run(SINGLE, tmp_path / "run", overrides=SHORT, threads=bad)
    assert not (tmp_path / "run").exists()  # refused before anything is written


def test_the_cli_refuses_a_bad_thread_count(capsys):
    with pytest.raises(SystemExit) as exit_:
        train_main(["--config", str(SINGLE), "--threads", "0"])
    assert exit_.value.code == 2
    assert "--threads: must be a whole number >= 1, got '0'" in capsys.readouterr().err


def test_importing_aci_leaves_the_thread_count_alone():
    code = ("import torch; torch.set_num_threads(2); import aci, aci.api, aci.train; "
            "print(torch.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.stdout.strip() == "2"


def test_the_verdict_of_a_batch_is_scenario_zeros():
    """A batch where another scenario diverged printed "consensus: no" for a scenario 0 whose
    every agent was in consensus (seen on the 21-start batch of the robustness page)."""
    from aci.train import verdict

    agents = [{"agent": 1, "final_state_norm": 1e-9}, {"agent": 2, "final_state_norm": 2e-9}]
    batch = {"agents": agents, "consensus": True, "failed_agents": [], "diverged": True}
    assert verdict(batch, 0.01).startswith("consensus: yes")
    assert verdict({**batch, "consensus": False}, 0.01).startswith("consensus: no")
    assert verdict({"agents": agents, "diverged": True}, 0.01).startswith("consensus: no")
