"""Callbacks of aci.run (issue 31): called at every record, they may end the run, the summary says
why, and a callback that only observes leaves the run bitwise as it is."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import rk4_config
from test_gauge import A_DAMPED

import aci
from aci.callbacks import Record, stop_at_consensus
from aci.checkpoint import CHECKPOINT, Checkpoint

# A damped linear agent: ||x|| falls from 1.4 below 0.5 within ~2 s (records every 0.25 s).
CONFIG = rk4_config({
    "graph": {"adjacency": [[0]], "pinning": [1]},
    "dynamics": {"kind": "linear", "A": A_DAMPED, "B": [[0.0], [1.0]]},
    "identifier": {"kind": "exact"},
    "probe": {"amplitude": 0.0},
    "solver": {"method": "rk4", "step_size": 0.05, "duration": 4.0, "record_every": 0.25,
               "chunk": 1.0, "compile": False},
    "log": {"tensorboard": False},
    "agents": {1: {"x0": [1.0, -1.0], "basis": {"kind": "quadratic", "cross_terms": False},
                   "critic": {"eta_c": 5.0, "nu": 1.0, "initial_gain": 20.0},
                   "actor": {"eta_a": 1.0}}},
})


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return aci.run(CONFIG, tmp_path_factory.mktemp("plain") / "run", figures=False)


def test_a_callback_sees_every_record_and_changes_nothing(plain, tmp_path):
    seen = []
    result = aci.run(CONFIG, tmp_path / "run", figures=False,
                     callback=lambda r: seen.append((r.time, r.index, r.x.clone())))
    assert [t for t, _, _ in seen] == list(plain.trajectory.times[1:])
    assert [k for _, k, _ in seen] == list(range(1, 17))
    np.testing.assert_array_equal(np.stack([x.numpy() for *_, x in seen]), plain.trajectory.x[1:])
    np.testing.assert_array_equal(result.trajectory.x, plain.trajectory.x)
    assert "stopped" not in result.summary and result.status == "complete"


def test_stop_at_consensus_ends_the_run_and_the_summary_says_why(plain, tmp_path):
    norms = np.linalg.norm(plain.trajectory.x[:, 0, 0], axis=-1)
    first = int(np.argmax(norms < 0.5))  # the first record in consensus at tol = 0.5
    assert 0 < first and (norms[first:] < 0.5).all()
    result = aci.run(CONFIG, tmp_path / "run", figures=False,
                     callback=stop_at_consensus(window=0.5, tol=0.5))
    s = result.summary
    t_first = plain.trajectory.times[first]
    assert s["status"] == "complete" and s["stopped"] == "callback"
    assert s["duration"] == pytest.approx(t_first + 0.5)
    assert s["stop_reason"] == (f"consensus (every ||x_i|| < 0.5) held for 0.5 s, from t = "
                                f"{t_first:g} s to {t_first + 0.5:g} s")
    n = first + 3  # records 0..first+2
    np.testing.assert_array_equal(result.trajectory.x, plain.trajectory.x[:n])
    assert Checkpoint.load(result.run_dir / CHECKPOINT).status == "complete"
    # a true value that is not a string; then --extend continues from the stop
    stopped = aci.run(CONFIG, tmp_path / "once", figures=False, callback=lambda r: r.index == 2)
    assert stopped.summary["stop_reason"] == "the callback asked"
    assert stopped.summary["duration"] == 0.5
    longer = aci.api.extend(tmp_path / "once", 1.0, figures=False)
    assert longer.summary["duration"] == 5.0 and "stopped" not in longer.summary
    np.testing.assert_array_equal(longer.trajectory.x[:17], plain.trajectory.x)


class _Layout:
    def unpack(self, state):
        return {"x": state[:, None, :]}


class _Loop:
    layout = _Layout()


def _record(t, norm, diverged=False):
    state = torch.tensor([[norm, 0.0], [100.0, 0.0]])
    return Record(t, round(t / 0.5), state, _Loop(), torch.tensor([False, True]) if diverged
                  else torch.tensor([False, False]), 0.01)


def test_stop_at_consensus_restarts_its_window_when_consensus_is_lost():
    assert aci.callbacks.stop_at_consensus is stop_at_consensus  # reachable from `import aci`
    stop = stop_at_consensus(window=1.0, tol=0.1)
    # the second scenario is far away: no consensus until it is counted out as diverged
    assert stop(_record(0.5, 0.0)) is None
    answers = [stop(_record(t, norm, diverged=True))
               for t, norm in [(1.0, 0.05), (1.5, 0.05), (2.0, 0.2), (2.5, 0.05), (3.0, 0.05),
                               (3.5, 0.05)]]
    assert answers[:5] == [None] * 5  # 1.0-1.5 held 0.5 s, then lost at 2.0
    assert answers[5] == "consensus (every ||x_i|| < 0.1) held for 1 s, from t = 2.5 s to 3.5 s"
    assert stop_at_consensus(window=0.0)(_record(0.5, 0.001, diverged=True)).startswith(
        "consensus (every ||x_i|| < 0.01)")  # the config's tolerance by default
    for bad in (-1.0, float("inf"), "5"):
        with pytest.raises(ValueError, match="window"):
            stop_at_consensus(window=bad)
    with pytest.raises(ValueError, match="tol"):
        stop_at_consensus(tol=0.0)
