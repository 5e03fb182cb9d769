"""Sweeps with Ray Tune and Optuna (aci.sweep): ranking, best config, resume, divergence, bad input.

Marked ``sweep`` (excluded from the default suite: Ray and Optuna are the optional extra
``.[sweep]``); ``make sweep-test`` installs them and runs this file. Each sweep starts a local
Ray of 2 CPUs; trials are 0.2 s of the five-agent network (configs/sweeps/smoke.yaml).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import yaml
from conftest import ROOT

from aci.provenance import NOT_REPRODUCED
from aci.train import main as train_main

pytestmark = pytest.mark.sweep
if importlib.util.find_spec("ray") is None or importlib.util.find_spec("optuna") is None:
    pytest.skip("needs Ray Tune and Optuna, the extra .[sweep] (make sweep-test)",
                allow_module_level=True)
# aci.sweep imports Ray Tune (seconds): only in the tests, so that collecting the default suite,
# which deselects them, stays fast.

SMOKE = ROOT / "configs" / "sweeps" / "smoke.yaml"
BASE = ROOT / "configs" / "five_agents.yaml"
SHORT = ["solver.duration=0.2", "solver.step_size=1e-3", "solver.startup_duration=0",
         "solver.chunk=0.1", "solver.compile=false", "log.tensorboard=false"]


def sweep_command(*args):
    return [sys.executable, "-m", "aci.sweep", *map(str, args), "--cpus", "2"]


def run_sweep(*args, timeout=240):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.run(sweep_command(*args), cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


def read_table(sweep_dir):
    with open(sweep_dir / "results.csv") as f:
        return list(csv.DictReader(f))


def log_events(sweep_dir, event):
    """Trial ids of the ``event`` lines of trials.log, in order."""
    lines = (sweep_dir / "trials.log").read_text().splitlines()
    return [line.split()[2] for line in lines if line.split()[1] == event]


def numbers_close(a, b, where="summary"):
    """Every number of ``a`` and ``b`` agrees to 1e-12 (relative to max(1, |a|)); same structure."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            if k not in NOT_REPRODUCED:  # wall time and provenance: the machine and the call
                numbers_close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            numbers_close(x, y, f"{where}.{i}")
    elif isinstance(a, float) and not isinstance(a, bool):
        assert abs(a - b) <= 1e-12 * max(1.0, abs(a)), (where, a, b)
    else:
        assert a == b, (where, a, b)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The 8-trial smoke sweep, run once, uninterrupted."""
    out = tmp_path_factory.mktemp("sweep") / "smoke"
    started = time.perf_counter()
    proc = run_sweep(SMOKE, "--out", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    print(f"smoke sweep: {time.perf_counter() - started:.0f} s wall")
    return out


def test_results_table_ranks_every_trial_by_the_objective(smoke):
    rows = read_table(smoke)
    assert len(rows) == 8 and all(r["status"] == "complete" for r in rows)
    assert [int(r["rank"]) for r in rows] == list(range(1, 9))
    # The objective, recomputed from each trial's own summary.json: total cost, minimised.
    costs = []
    for r in rows:
        summary = json.loads((smoke / "trials" / r["trial"] / "summary.json").read_text())
        total = sum(a["cost"] for a in summary["agents"])
        assert float(r["objective"]) == pytest.approx(total, rel=1e-15)
        assert summary["scenarios"]["count"] == 2  # each trial is a batch
        costs.append(total)
    assert costs == sorted(costs) and len(set(costs)) == 8
    assert (smoke / "results.md").read_text().count(" | complete | ") == 8


def test_each_trial_runs_its_parameters(smoke):
    """The sampled values land on their --set keys, a label's on all of its keys."""
    for r in read_table(smoke):
        trial = smoke / "trials" / r["trial"]
        params = json.loads((trial / "params.json").read_text())
        cfg = yaml.safe_load((trial / "config.yaml").read_text())
        assert 1 <= params["agents.2.critic.eta_c"] <= 40 and 1 <= params["agents.2.actor.eta_a"] <= 10
        assert cfg["agents"][2]["critic"]["eta_c"] == params["agents.2.critic.eta_c"]
        assert cfg["agents"][2]["actor"]["eta_a"] == params["agents.2.actor.eta_a"]
        assert params["eta_c_134"] in (2.0, 20.0)
        assert [cfg["agents"][i]["critic"]["eta_c"] for i in (1, 3, 4)] == [params["eta_c_134"]] * 3
        assert cfg["solver"]["duration"] == 0.2 and cfg["agents"][5]["critic"]["eta_c"] == 10.0


def test_best_config_reproduces_its_trial(smoke, tmp_path):
    best = read_table(smoke)[0]["trial"]
    out = tmp_path / "rerun"
    assert train_main(["--config", str(smoke / "best.yaml"), "--out", str(out), "--quiet",
                       "--no-figures"]) == 0
    trial = json.loads((smoke / "trials" / best / "summary.json").read_text())
    rerun = json.loads((out / "summary.json").read_text())
    numbers_close(trial, rerun)


def test_interrupted_sweep_resumes_without_rerunning_finished_trials(smoke, tmp_path):
    out = tmp_path / "resumed"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(sweep_command(SMOKE, "--out", out), cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 150
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "trials.log").is_file() and len(log_events(out, "end")) >= 3:
            break
        time.sleep(0.2)
    if proc.poll() is not None:  # say why: seen once (rc 1) in a run of the whole file, not reproduced
        pytest.fail(f"the sweep ended (rc {proc.returncode}) before it could be interrupted:\n"
                    f"{proc.stdout.read()[-4000:]}")
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, output[-3000:]
    # aci's own advice, not Ray's (issue 30): no Tuner.restore(...), auth token or metrics lines
    assert "rerun the same command to resume it" in output
    for foreign in ("Tuner.restore", "Token authentication", "authentication token",
                    "Failed to fetch metrics"):
        assert foreign not in output, output[-3000:]
    finished_before = log_events(out, "end")
    assert 3 <= len(finished_before) < 8
    assert len(read_table(out)) < 8 or any(r["status"] != "complete" for r in read_table(out))

    again = run_sweep(SMOKE, "--out", out)
    assert again.returncode == 0, again.stderr[-3000:]
    runs = log_events(out, "run")
    # Every trial simulated once over both sessions, and none of those that had finished again.
    assert len(runs) == len(set(runs)) == 8
    rows = read_table(out)
    assert len(rows) == 8 and all(r["status"] == "complete" for r in rows)
    assert set(finished_before) <= {r["trial"] for r in rows}
    # Ray restored Optuna's sampler too: the 8 settings and scores are those of the uninterrupted
    # sweep (the seeded TPE draws its first 10 points at random, in a fixed sequence).
    def scored(rows):
        return sorted((r["agents.2.critic.eta_c"], r["agents.2.actor.eta_a"], r["eta_c_134"],
                       r["objective"]) for r in rows)
    assert scored(rows) == scored(read_table(smoke))


def write_sweep(path, **changes):
    data = {"name": "bad", "base": str(BASE), "set": SHORT,
            "space": {"agents.2.critic.eta_c": {"uniform": [1.0, 4.0]}},
            "objective": {"metric": "total_cost", "mode": "min"}, "trials": 2}
    data.update(changes)
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_diverging_trial_is_scored_not_a_crash(tmp_path):
    """A grid of two: a divergence bound of 0.5 (below |x(0)| = 3) makes the run diverge."""
    sweep = write_sweep(tmp_path / "diverge.yaml", name="diverge", algorithm="grid",
                        set=[*SHORT, "scenarios.count=2"],
                        space={"solver.divergence_bound": {"choice": [1.0e6, 0.5]}},
                        objective={"metric": "consensus_minus_divergence", "mode": "max"})
    out = tmp_path / "out"
    proc = run_sweep(sweep, "--out", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = read_table(out)
    assert [(r["solver.divergence_bound"], r["status"]) for r in rows] == [
        ("1000000.0", "complete"), ("0.5", "diverged")]
    assert float(rows[0]["objective"]) == 0.0  # 0.2 s: no consensus, no divergence
    assert float(rows[1]["objective"]) == -1.0 and rows[1]["diverged"] == "2/2"


def bad_input(capsys, argv):
    from aci.sweep import main

    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aci.sweep: ") and err.count("\n") == 1 and "Traceback" not in err
    return err


def test_unknown_key_in_the_space(tmp_path, capsys):
    sweep = write_sweep(tmp_path / "s.yaml", space={"agents.2.critic.eta_x": {"uniform": [1, 2]}})
    err = bad_input(capsys, [sweep])
    assert "space.agents.2.critic.eta_x" in err and "unknown key 'eta_x'" in err
    assert "valid keys: eta_c, nu, forgetting, initial_gain" in err


def test_empty_range(tmp_path, capsys):
    sweep = write_sweep(tmp_path / "s.yaml", space={"agents.2.critic.eta_c": {"loguniform": [4, 2]}})
    err = bad_input(capsys, [sweep])
    assert "space.agents.2.critic.eta_c.loguniform" in err and "[4.0, 2.0] is empty" in err
    sweep = write_sweep(tmp_path / "s.yaml", space={"x": {"keys": ["seed"], "choice": []}})
    assert "space.x.choice: the list of values is empty" in bad_input(capsys, [sweep])


def test_objective_naming_no_summary_field(tmp_path, capsys):
    sweep = write_sweep(tmp_path / "s.yaml", objective={"metric": "scenarios.consensus_fraction"})
    err = bad_input(capsys, [sweep])
    assert "'scenarios.consensus_fraction' names no field" in err  # a single run has no batch
    assert "total_cost" in err and "agents.<agent>.cost" in err


def test_unreachable_address(tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    err = bad_input(capsys, [write_sweep(tmp_path / "s.yaml"), "--address", f"127.0.0.1:{port}"])
    assert f"no Ray cluster reachable at 127.0.0.1:{port}" in err and "ray start --head" in err


def test_objective_paths():
    from aci.sweep import Objective

    summary = {"agents": [{"agent": 1, "cost": 2.0}, {"agent": 2, "cost": 5.0}],
               "scenarios": {"consensus_fraction": 0.25, "diverged_fraction": 0.5,
                             "agents": [{"agent": 2, "cost": None}]}}
    assert Objective("agents.2.cost").value(summary) == 5.0
    assert Objective("total_cost").value(summary) == 7.0
    assert Objective("consensus_minus_divergence").value(summary) == -0.25
    assert math.isnan(Objective("scenarios.agents.2.cost").value(summary))
    assert Objective("scenarios.agents.2.cost", "min").score(summary) == math.inf


def test_gain_search_file_is_valid():
    from aci.sweep import load_sweep

    sweep = load_sweep(ROOT / "configs" / "sweeps" / "gain_search.yaml", check_objective=False)
    assert sweep.trials >= 48 and len(sweep.points_to_evaluate) == 4
    cfg = sweep.trial_config(dict(sweep.points_to_evaluate[1]))
    assert cfg.scenarios.count == 21 and cfg.scenarios.spread == 3.0
    assert cfg.scenarios.initial_state == "uniform"
    from aci.config import load_config

    # the second point, the published gains, is the default the search chose
    assert cfg == load_config(BASE, list(sweep.fixed))
    assert sweep.trial_config(dict(sweep.points_to_evaluate[0])) != cfg  # the former default
