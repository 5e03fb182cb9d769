"""Divergence: detected between intervals, named (agent, quantity, time), and saved."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import torch
from conftest import ROOT

from aci.checkpoint import CHECKPOINT, Checkpoint
from aci.config import load_config
from aci.experiment import build
from aci.solver import diverged_rows, divergence_message, run_simulation
from aci.train import main

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
FIVE = str(ROOT / "configs" / "five_agents.yaml")
FAST = ["solver.compile=false", "log.tensorboard=false"]


@pytest.fixture(scope="module")
def five():
    return build(load_config(FIVE, FAST))


def test_padded_gain_entries_are_not_indefinite(five):
    # Agent 2's basis has 3 functions, agent 1's 6, the others 10: their gains are padded with
    # zero rows and columns, whose eigenvalue 0 must not count as losing definiteness.
    loop, y = five.loop, five.initial_state
    assert loop.critic.basis.n_basis_per_agent == [6, 3, 10, 10, 10]
    smallest = loop.critic.smallest_gain_eigenvalue(loop.layout.unpack(y)["critic_gain"])
    # gamma(0) = initial_gain * I on the real block: its smallest eigenvalue is initial_gain.
    torch.testing.assert_close(smallest, loop.critic.initial_gain[None])
    assert not bool(diverged_rows(loop, y, bound=1e6).any())


def test_an_indefinite_gain_is_divergence_and_named(five):
    loop, y = five.loop, five.initial_state.clone()
    parts = loop.layout.unpack(y)
    gain = parts["critic_gain"].clone()
    gain[0, 2, 4, 4] = -0.5  # agent 3, inside its real block
    y = loop.layout.pack(dict(parts, critic_gain=gain))
    assert diverged_rows(loop, y, bound=1e6).tolist() == [True]
    msg = divergence_message(loop, y[0], 1.25, 1e6)
    assert msg.startswith("agent 3:") and "positive definiteness" in msg and "-0.5" in msg
    assert "t = 1.250 s" in msg


def test_a_non_finite_gain_is_reported_as_non_finite(five):
    loop, y = five.loop, five.initial_state.clone()
    y[0, loop.layout.slices["critic_gain"].start + 3] = math.nan  # agent 1's gain
    smallest = loop.critic.smallest_gain_eigenvalue(loop.layout.unpack(y)["critic_gain"])
    assert math.isnan(smallest[0, 0]) and torch.isfinite(smallest[0, 1:]).all()
    loop.critic.reset_gain(loop.layout.unpack(y)["critic_gain"])  # does not raise on NaN
    assert diverged_rows(loop, y, bound=1e6).tolist() == [True]
    assert divergence_message(loop, y[0], 0.5, 1e6) == \
        "agent 1: critic_gain became non-finite at t = 0.500 s"


def test_rk4_beyond_its_critic_stability_limit_loses_definiteness():
    # The paper's single-agent gains eta_c = 20, nu = 0.005: the critic's rate reaches
    # eta_c / nu = 4000 /s, and h * 4000 = 4 at dt = 1e-3 lies outside RK4's stability interval
    # (-2.79, 0). gamma overshoots through zero within the first record. With no state bound only
    # the definiteness check can see it there; checked after the gain reset (floor 50), gamma
    # would be back at gamma(0) and the run would go on.
    cfg = load_config(SINGLE, [*FAST, "agents.1.critic.eta_c=20", "solver.step_size=1e-3",
                               "solver.divergence_bound=.inf"])
    ex = build(cfg)
    result = run_simulation(ex.loop, ex.initial_state, duration=0.5, method="rk4",
                            step_size=1e-3, record_every=0.01, divergence_bound=math.inf)
    assert result.any_diverged
    assert float(result.diverged_at[0]) == pytest.approx(0.01, abs=1e-12)
    assert result.divergence[0].startswith("agent 1: the critic gain gamma lost positive")
    # the step that diverged, found by replaying the interval, and the record that saw it
    assert "at t = 0.003 s" in result.divergence[0]
    assert result.divergence[0].endswith("(seen at the record t = 0.010 s)")
    # The run stopped there; the last record repeats the last good (initial) state.
    assert result.states.shape[0] == 2
    torch.testing.assert_close(result.states[1], result.states[0], rtol=0, atol=0)


def test_divergence_saves_trajectory_summary_and_checkpoint(tmp_path, capsys):
    # x(0) = [3, -1] starts beyond a bound of 2.5: the first check, at t = 0.01, fires.
    out = tmp_path / "run"
    code = main(["--config", SINGLE, "--set", "solver.duration=0.1", "--set",
                 "solver.divergence_bound=2.5", "--set", "solver.compile=false", "--out",
                 str(out), "--quiet", "--no-figures"])
    assert code == 3
    err = capsys.readouterr().err
    assert "diverged" in err and "agent 1" in err and "t = 0.010 s" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["diverged"] is True
    (msg,) = summary["divergence"]
    # x_1(0) = 3 lies beyond the bound: the replay of the first interval finds it after the
    # first step (x_1 has barely moved), the record at 0.01 s saw it.
    assert re.fullmatch(r"agent 1: \|x\| = 3 exceeded the divergence bound 2\.5 at "
                        r"t = 0\.001 s \(seen at the record t = 0\.010 s\)", msg), msg
    with np.load(out / "trajectory.npz") as data:
        np.testing.assert_allclose(data["times"], [0.0, 0.01], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(data["x"][-1], data["x"][0])  # frozen at the last good
    ckpt = Checkpoint.load(out / CHECKPOINT)
    assert ckpt.status == "diverged" and ckpt.record_index == 1
    assert ckpt.divergence == {0: msg}
    assert float(ckpt.diverged_at[0]) == pytest.approx(0.01, abs=1e-12)
    # Nothing to resume: the command says so instead of integrating on.
    assert main(["--resume", str(out), "--quiet"]) == 2
    assert "diverged" in capsys.readouterr().err


def test_rounding_below_zero_is_not_divergence(five):
    """A collapsed gain direction can round to -1e-13 (seen in the paper-gains run): not a failure,
    while -1e-6 of gamma(0) is (both checked against the same tolerance)."""
    loop, y = five.loop, five.initial_state.clone()
    parts = loop.layout.unpack(y)
    for value, expected in ((-9.9e-14, False), (-1e-6 * 20.0, True)):
        gain = parts["critic_gain"].clone()
        gain[0, 2, 4, 4] = value  # agent 3 (gamma(0) = 20 I), inside its real block
        y_bad = loop.layout.pack(dict(parts, critic_gain=gain))
        assert bool(diverged_rows(loop, y_bad, bound=1e6).any()) is expected


def test_guarded_linalg_is_bitwise_torch_on_finite_matrices_and_nan_on_the_rest():
    from aci import linalg

    gen = torch.Generator().manual_seed(0)
    a = torch.randn(3, 4, 4, generator=gen, dtype=torch.float64)
    spd = a @ a.transpose(-1, -2) + 0.1 * torch.eye(4, dtype=torch.float64)
    rhs = torch.randn(3, 4, 1, generator=gen, dtype=torch.float64)
    bad = spd.clone()
    bad[1, 0, 2] = math.nan
    bad[2, 3, 3] = math.inf
    for f, ref in ((linalg.eigvalsh, torch.linalg.eigvalsh),
                   (lambda m: linalg.eigh(m)[0], lambda m: torch.linalg.eigh(m)[0]),
                   (lambda m: linalg.eigh(m)[1], lambda m: torch.linalg.eigh(m)[1]),
                   (linalg.spectral_norm, lambda m: torch.linalg.matrix_norm(m, ord=2)),
                   (lambda m: linalg.solve(m, rhs), lambda m: torch.linalg.solve(m, rhs))):
        torch.testing.assert_close(f(spd), ref(spd), rtol=0, atol=0)
        out = f(bad)  # torch.linalg raises or returns finite nonsense on these
        torch.testing.assert_close(out[0], ref(spd)[0], rtol=0, atol=0)
        assert torch.isnan(out[1:]).all()


def test_a_divergence_inside_the_flow_update_with_a_learnt_model_is_named(tmp_path, capsys):
    # The authors' flowing laws with the concurrent identifier at a 10x step: the state blows up
    # within a record, and non-finite values reached the bounded-forgetting gain law's spectral
    # norm (linalg.svd raised) and the stack update's eigvalsh (linalg.eigh raised) inside the step.
    out = tmp_path / "run"
    code = main(["--config", str(ROOT / "configs" / "single_agent_extrapolation.yaml"),
                 *sum((["--set", s] for s in (
                     "extrapolation.update=flow", "identifier.kind=concurrent",
                     "agents.1.critic.gain_law=scaled_forgetting", "solver.method=rk4",
                     "solver.step_size=0.01", "solver.record_every=0.1",
                     "solver.divergence_bound=.inf", "solver.duration=0.5", *FAST)), []),
                 "--out", str(out), "--quiet", "--no-figures"])
    err = capsys.readouterr().err
    assert code == 3, err
    assert re.search(r"the run diverged: agent 1: \w+ became non-finite at t = 0\.1\d0 s", err), err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["divergence"][0].startswith("agent 1:")
    assert Checkpoint.load(out / CHECKPOINT).status == "diverged"
