"""experiments/deeper_critic.py: its known answers, and an end-to-end run on a reduced setting."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest
import torch
from conftest import ROOT

from aci.basis import PolynomialBasis, QuadraticBasis


@pytest.fixture(scope="module")
def dc():
    spec = importlib.util.spec_from_file_location("deeper_critic", ROOT / "experiments" / "deeper_critic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("basis, w_star", [
    (QuadraticBasis(1, 2, cross_terms=False), [0.5, 1.0, 0.0]),
    (PolynomialBasis(1, 2, degree=4), [0.5, 1.0] + [0.0] * 10),
])
def test_the_exact_value_has_no_hjb_residual(dc, basis, w_star):
    value, v_star, residual = dc.hjb_on_grid(basis, np.array(w_star))
    # V* solves the HJB equation exactly; on [-2, 2]^2 the terms are O(100): rounding only.
    assert np.abs(value - v_star).max() <= 1e-13
    assert np.abs(residual).max() <= 1e-12
    # and a wrong value does not: W = [1, 1, 0] gives a residual of order one
    wrong = np.array(w_star)
    wrong[0] = 1.0
    assert np.abs(dc.hjb_on_grid(basis, wrong)[2]).max() > 0.5


def test_time_to_consensus(dc):
    t = np.linspace(0, 1, 11)
    x = np.zeros((11, 2, 2))
    x[:, 1, 0] = [1, 1, 0.001, 0.5, 0.001, 0.001, 0.001, 0, 0, 0, 0]  # leaves the ball once, at 0.3
    assert dc.time_to_consensus(t, x) == pytest.approx(0.4)
    x[-1, 0, 1] = 1.0
    assert math.isnan(dc.time_to_consensus(t, x))
    assert dc.time_to_consensus(t, np.zeros((11, 2, 2))) == 0.0


def test_a_polynomial_starts_at_the_quadratic_initial_weights(dc):
    quadratic = QuadraticBasis(2, 2)
    w0 = np.linspace(-1, 1, 10)
    w, error = dc.fitted_weights(PolynomialBasis(2, 2, degree=3), quadratic, w0, 4)
    # The quadratic value lies in the span: the fit is exact up to the rounding of the normal
    # equations (condition number ~1e4 on [-3, 3]^4).
    np.testing.assert_allclose(w[:10], w0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(w[10:], 0, rtol=0, atol=1e-9)
    assert error < 1e-10


def test_deeper_critic_runs_end_to_end(dc, tmp_path):
    dc.main(["--quick", "--out", str(tmp_path)])
    text = (tmp_path / "results.md").read_text()
    data = json.loads((tmp_path / "results.json").read_text())
    assert (tmp_path / "deeper_critic.png").stat().st_size > 0
    names = list(dc.QUICK_BASES)
    for table in (data["single_agent"], data["five_agents"]):
        assert [r["basis"] for r in table] == names
    for r in data["single_agent"]:
        assert all(np.isfinite(r[k]) for k in ("value_error_max", "value_error_rms", "hjb_residual_max",
                                                "hjb_residual_rms", "final_state_norm"))
        assert not r["diverged"]
    for r in data["five_agents"]:
        assert len(r["cost"]) == 5 and np.isfinite(r["cost"]).all() and not r["diverged"]
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| basis")
            and not line.startswith("| ---")]
    assert len(rows) == 2 * len(names)
    for name in names:
        assert sum(line.startswith(f"| {name} ") for line in rows) == 2


def test_mlp_hidden_layers_stay_fixed_during_a_run():
    from aci.config import load_config
    from aci.experiment import build
    from aci.solver import run_simulation

    cfg = load_config(ROOT / "configs" / "single_agent.yaml",
                      ["agents.1.basis={kind: mlp, hidden: [5, 4], activation: tanh}"])
    ex = build(cfg)
    before = {k: v.clone() for k, v in ex.loop.critic.basis.named_buffers()}
    assert list(ex.loop.parameters()) == []
    result = run_simulation(ex.loop, ex.initial_state, duration=0.02, method="rk4", step_size=1e-3,
                            record_every=0.01, chunk=0.01)
    after = dict(ex.loop.critic.basis.named_buffers())
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    # ... while the critic weights, which are ODE states, did move: the critic's own slice of the
    # state, not the whole flat state (whose x always moves). Over 0.02 s at eta_c = 2 and
    # gamma(0) = 5000 I the weights move by O(1) (seen up to 4.9); 1e-3 is far above rounding.
    assert ex.n_basis_per_agent[0] == 4  # the last hidden layer's width
    critic = ex.loop.layout.unpack(result.states[:, 0])["critic_weights"][:, 0]  # (T, M)
    assert (critic[-1] - critic[0]).abs().max() > 1e-3


@pytest.mark.slow
def test_an_mlp_basis_compiles_and_matches_eager():
    from aci.config import load_config
    from aci.experiment import build
    from aci.solver import run_simulation

    cfg = load_config(ROOT / "configs" / "five_agents.yaml",
                      [f"agents.{i}.basis={{kind: mlp, hidden: [6, 5]}}" for i in range(1, 6)]
                      + [f"agents.{i}.{p}.initial_weights=0.5" for i in range(1, 6) for p in ("critic", "actor")])
    runs = []
    for compile in (False, True):
        ex = build(cfg)
        runs.append(run_simulation(ex.loop, ex.initial_state, duration=0.02, method="split_rk4",
                                   step_size=1e-3, record_every=0.01, chunk=0.01, compile=compile).states)
    # The same arithmetic up to the compiler's reassociation: rounding of O(10) numbers.
    torch.testing.assert_close(runs[1], runs[0], rtol=1e-9, atol=1e-9)
