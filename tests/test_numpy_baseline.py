"""The benchmark's NumPy baseline (benchmarks/numpy_baseline.py) against the framework.

The baseline is an independent implementation (a Python loop over agents, hand-written basis and
sigmoid derivatives). Agreement with it checks the framework's vectorised, autograd-based
right-hand side, and is what makes the benchmark's timings a comparison of the same equations.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import ROOT, perturbed_state

from aci.config import load_config
from aci.experiment import build
from benchmarks.agreement import baseline_of, exact_drift, parts_of, trajectory_difference
from benchmarks.networks import network_config
from benchmarks.numpy_baseline import NumpyACI, classic_rk4_step, integrate, rk4_step

FIVE = ROOT / "configs" / "five_agents.yaml"



def _rhs_difference(cfg, t=0.37):
    ex = build(cfg)
    y = perturbed_state(ex)
    base = NumpyACI.from_config(cfg)
    yb = base.from_framework(parts_of(ex.loop, y))
    with torch.no_grad():
        f = ex.loop(torch.tensor(t, dtype=y.dtype), y)
    return base.from_framework(parts_of(ex.loop, f)), base.rhs(t, yb)


@pytest.mark.parametrize("identifier", ["exact", "dnn"])
def test_right_hand_side_matches_the_baseline(identifier):
    cfg = load_config(FIVE, ["solver.compile=false", f"identifier.kind={identifier}"])
    framework, baseline = _rhs_difference(cfg)
    scale = np.abs(baseline).max()
    # The same products and sums in other orders: rounding only, a few ulps of the largest terms
    # (gamma' reaches ~1e6 here); 1e-13 of the largest entry leaves a margin of ~500.
    assert np.abs(framework - baseline).max() < 1e-13 * scale
    assert scale > 1.0  # a non-trivial state


@pytest.mark.parametrize("seed", [0, 1])
def test_right_hand_side_of_a_random_network_matches_the_per_agent_loop(seed):
    """N = 30 agents, neighbourhoods of 1 to 3 agents, stacked bases: the per-agent loop agrees."""
    cfg = network_config(30, seed=seed, overrides={"probe.amplitude": 1.0})
    ex = build(cfg)
    assert len(set(ex.graph.neighbourhood_sizes.tolist())) >= 2  # heterogeneous bases
    framework, baseline = _rhs_difference(cfg, t=1.3)
    assert np.abs(framework - baseline).max() < 1e-13 * np.abs(baseline).max()


def test_baseline_step_is_torchdiffeqs_rk4():
    """The baseline's rk4_step is Kutta's 3/8 rule: exact on cubics, like classic RK4."""
    f = lambda t, y: np.array([3 * t**2 + 2 * t, y[0]])  # noqa: E731
    y = np.array([0.0, 0.0])
    for step in (rk4_step, classic_rk4_step):
        out = integrate(f, y, 0.0, 1.0, 0.25, step=step)
        # y0 = t^3 + t^2 exactly (fourth order is exact on cubics); y1 = t^4/4 + t^3/3 has an
        # O(h^4) error, here below 1e-3.
        assert abs(out[0] - 2.0) < 1e-14 and abs(out[1] - (0.25 + 1 / 3)) < 1e-3


def test_trajectory_matches_the_baseline_to_1e9():
    """Exact drift, RK4 (3/8 rule) at dt = 5e-5 on both sides: the same trajectory to 1e-9.

    Over 0.02 s here (400 steps, to keep the test fast); ``benchmarks/run.py`` asserts the same
    over 1 s before it times anything, and ``test_trajectory_matches_the_baseline_over_1s``
    (slow) does so in the suite.
    """
    cfg = load_config(FIVE, ["solver.compile=false"])
    out = trajectory_difference(cfg, duration=0.02, step_size=5e-5)
    assert out["finite"]
    # Compared every 2 ms, through the gain collapse of the first 15 ms that amplifies rounding
    # differences ~1e6-fold (benchmarks/agreement.py): per quantity, seen <= 1.5e-10 (1e-9 is
    # the requirement); entry by entry, seen 1.7e-9, which a 1e-15 perturbation of the
    # baseline against itself reaches too (1.0e-9), hence the looser 1e-8 there.
    assert out["max_relative_difference"] < 1e-9, out
    assert out["max_entrywise_difference"] < 1e-8, out


@pytest.mark.slow
def test_trajectory_matches_the_baseline_over_1s():
    cfg = load_config(FIVE, ["solver.compile=false"])
    out = trajectory_difference(cfg, duration=1.0, step_size=5e-5)
    assert out["finite"] and out["max_relative_difference"] < 1e-9, out
    assert out["final_relative_difference"] < 1e-9, out


def test_baseline_initial_state_round_trips():
    cfg = exact_drift(load_config(FIVE, ["solver.compile=false"]))
    ex = build(cfg)
    base, yb = baseline_of(cfg, ex)
    assert yb.shape == (base.size,)
    x0 = np.array([a.x0 for a in cfg.agents])
    np.testing.assert_array_equal(np.stack([base.unpack_agent(yb, i)["x"] for i in range(5)]), x0)
    assert base.unpack_agent(yb, 0)["gamma"].shape == (6, 6)


def test_gain_resets_match_the_baseline():
    """The covariance reset at the records, implemented independently on both sides: with the
    DNN identifier, agent 2 (gamma(0) = 5000 I, floor 50) resets every second record from
    t = 0.02 s; over 0.05 s both give the same states to 1e-9 relative (seen 2.7e-14; without the
    reset on one side x differs by 1.1e-3). RK4 at 2.5e-5, its accurate step at the published
    gains (docs/results/stiffness.md): at 5e-5 agent 1's critic (rate up to eta_c / nu =
    40,000 /s) amplifies the two sides' rounding to 6e-5 in x by 0.05 s."""
    from aci.solver import Integrator, run_simulation

    cfg = load_config(FIVE, ["solver.compile=false"])
    ex = build(cfg)
    base, y = baseline_of(cfg, ex)
    h, per_record = 2.5e-5, 400
    resets = 0
    for k in range(5):
        for j in range(per_record):
            y = rk4_step(base.rhs, (k * per_record + j) * h, y, h)
        before = y.copy()
        y = base.reset_gains(y)
        resets += int(not np.array_equal(before, y))
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=0.05, record_every=0.01,
                                integrator=Integrator(ex.loop, method="rk4", step_size=h))
    framework = base.from_framework(parts_of(ex.loop, result.states[-1], 0))
    assert resets >= 2  # the test sees resets, not their absence
    x = np.stack([base.unpack_agent(y, i)["x"] for i in range(base.N)])
    x_aci = np.stack([base.unpack_agent(framework, i)["x"] for i in range(base.N)])
    np.testing.assert_allclose(x_aci, x, rtol=1e-9, atol=1e-9)
    for i in range(base.N):
        np.testing.assert_allclose(base.unpack_agent(framework, i)["gamma"],
                                   base.unpack_agent(y, i)["gamma"], rtol=1e-9, atol=1e-6)
