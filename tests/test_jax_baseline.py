"""The benchmark's JAX baseline (benchmarks/jax_baseline.py) against the framework.

The JAX baseline is written independently of aci (vectorised by hand, hand-written basis and
sigmoid derivatives, its own split integrator); agreement is what makes the benchmark's JAX
columns a comparison of the same equations. JAX is an optional benchmark extra: without it these
tests are skipped. Nothing here is timed.

Tolerances: per quantity (``quantity_difference``: per agent and component, relative to
``max(1, max |entry|)``), 1e-9 as the issue asks; seen ~1e-13 (the same operations in other
orders; the gain collapse of the first milliseconds amplifies rounding, benchmarks/agreement.py).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import ROOT, perturbed_state

from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator, run_simulation

jax = pytest.importorskip("jax")
jax_baseline = pytest.importorskip("benchmarks.jax_baseline", exc_type=ImportError)
JaxACI, quantity_difference = jax_baseline.JaxACI, jax_baseline.quantity_difference
EinsumJaxACI = jax_baseline.EinsumJaxACI  # the first version, kept to be timed against JaxACI
BOTH = [JaxACI, EinsumJaxACI]

FIVE = ROOT / "configs" / "five_agents.yaml"
TOLERANCE = 1e-9


def _config(identifier, reset_every=0.01):
    every = [f"agents.{i}.critic.reset_every={reset_every}" for i in range(1, 6)]
    return load_config(FIVE, ["solver.compile=false", f"identifier.kind={identifier}", *every])


def _parts(loop, y):
    """aci's components of ``y`` (B, D) as NumPy arrays, scenario axis kept."""
    return {k: v.detach().cpu().numpy() for k, v in loop.layout.unpack(y).items()}



def _aci_run(ex, method, duration, step, record_every):
    """aci's eager run with its gain reset at every record; the records after t = 0."""
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=duration,
                                record_every=record_every,
                                integrator=Integrator(ex.loop, method=method, step_size=step))
    return [_parts(ex.loop, y) for y in result.states[1:]]


def _records_difference(model, aci_records, jax_records, row=0):
    """Worst :func:`quantity_difference` over the records, scenario ``row``."""
    worst = 0.0
    for r, ref in enumerate(aci_records):
        ref = {k: v[row] for k, v in model.from_framework(ref).items()}
        got = {k: np.asarray(v[r] if v.ndim == ref[k].ndim + 1 else v[r, row]) for k, v in
               jax_records.items()}
        worst = max(worst, quantity_difference(got, ref))
    return worst


def _resets(model, records, agent, row=None):
    """How many records hold agent ``agent``'s gamma exactly at gamma(0): the gain resets seen."""
    gamma = np.asarray(records["gamma"])
    gamma = gamma[:, agent] if row is None else gamma[:, row, agent]
    M = model.n_basis[agent]
    fresh = float(model.initial_gain[agent]) * np.eye(M)
    return sum(np.array_equal(g[:M, :M], fresh) for g in gamma)


def _rhs_difference(cfg, cls, seed=1):
    """Largest |JAX rate - aci's rate| at a perturbed state, and the largest |rate| (aci's)."""
    ex = build(cfg)
    y = perturbed_state(ex, seed=seed)
    with torch.no_grad():
        rate = ex.loop(torch.tensor(0.37, dtype=y.dtype), y)
    model = cls.from_config(cfg)
    state = {k: v[0] for k, v in model.from_framework(_parts(ex.loop, y)).items()}
    reference = {k: v[0] for k, v in model.from_framework(_parts(ex.loop, rate)).items()}
    got = jax.jit(model.rhs)(0.37, state)
    assert set(got) <= set(reference) and "x" in got and "Wa" in got
    scale = max(float(np.abs(v).max()) for v in reference.values())
    return max(float(np.abs(np.asarray(got[k]) - np.asarray(reference[k])).max()) for k in got), scale


@pytest.mark.parametrize("cls", BOTH)
@pytest.mark.parametrize("identifier", ["exact", "dnn"])
def test_right_hand_side_matches_aci(identifier, cls):
    difference, scale = _rhs_difference(_config(identifier), cls)
    # As tests/test_numpy_baseline.py: rounding only, a few ulps of the largest terms (gamma'
    # reaches ~1e6 here); 1e-13 of the largest entry leaves a margin of ~100.
    assert scale > 1.0
    assert difference < 1e-13 * scale


def test_right_hand_side_of_a_large_random_network_matches_aci():
    """JaxACI reads the neighbourhoods from a padded neighbour list (no dense N x N product):
    a 200-agent random graph (in-degree <= 2, DNN identifiers) of the scaling benchmark."""
    from benchmarks.networks import network_config

    cfg = network_config(200, seed=3)
    difference, scale = _rhs_difference(cfg, JaxACI)
    assert scale > 1.0
    assert difference < 1e-13 * scale


def test_extrapolation_step_matches_aci():
    """configs/five_agents_extrapolation.yaml between two of its events: the critic evaluated at
    the points (aci's, at t = 0) and held, RK4 of x, Wa and the cost at the config's step
    (aci's rk4_fused without events), 0.05 s. JaxACI carries no gamma and no point offsets."""
    cfg = load_config(ROOT / "configs" / "five_agents_extrapolation.yaml", ["solver.compile=false"])
    ex = build(cfg)
    step, duration = cfg.solver.step_size, 0.05
    with torch.no_grad():
        y = Integrator(ex.loop, method="rk4_fused", step_size=step, events=False)(
            ex.initial_state, 0.0, duration)
    model = JaxACI.from_config(cfg, reset_every=duration)
    assert "gamma" not in model.names
    start = {k: v[0] for k, v in model.from_framework(_parts(ex.loop, ex.initial_state)).items()}
    final, _ = model.run(start, duration, step, method="rk4")
    reference = {k: v[0] for k, v in model.from_framework(_parts(ex.loop, y)).items()}
    assert quantity_difference(final, reference) < TOLERANCE
    # the check can fail: the actor moved, and by more than the tolerance
    assert np.abs(np.asarray(final["Wa"]) - start["Wa"]).max() > 1e3 * TOLERANCE
    np.testing.assert_array_equal(np.asarray(final["Wc"]), start["Wc"])


@pytest.mark.parametrize("method, step", [("rk4", 5e-5), ("split_rk4", 5e-4)])
def test_the_two_versions_integrate_the_same_steps(method, step):
    """JaxACI (flat state, carried evaluation) against EinsumJaxACI over 100 steps from the
    configured start, with the DNN identifier and a gain reset after 50: the same numbers to
    rounding. (From a perturbed state the published gains' stiff critic parts the two RK4 runs
    by rounding within 100 steps, as benchmarks/agreement.py describes.)"""
    cfg = _config("dnn", reset_every=50 * step)
    ex = build(cfg)
    new, old = JaxACI.from_config(cfg), EinsumJaxACI.from_config(cfg)
    start = {k: v[0] for k, v in new.from_framework(_parts(ex.loop, ex.initial_state)).items()}
    a, rec_a = new.simulate(start, 0.37, step, method, 2, 50)
    b, rec_b = old.simulate(start, 0.37, step, method, 2, 50)
    assert quantity_difference(a, b) < 1e-12
    assert quantity_difference({k: v[0] for k, v in rec_a.items()},
                               {k: v[0] for k, v in rec_b.items()}) < 1e-12


def test_split_run_with_the_dnn_identifier_matches_aci_over_025s():
    """Two scenarios (different x0 and identifier seeds) batched with vmap, the configured
    split integrator at its step, gain resets every record (0.01 s = 20 steps): 0.25 s."""
    cfg = _config("dnn")
    x0 = np.array([a.x0 for a in cfg.agents])
    ex = build(cfg, batch_x0=np.stack([x0, x0 + 0.3]), seeds=[0, 1])
    step, duration = cfg.solver.step_size, 0.25
    aci = _aci_run(ex, "split_rk4", duration, step, record_every=0.01)
    model = JaxACI.from_config(cfg, reset_every=0.01)
    _, records = model.run(model.from_framework(_parts(ex.loop, ex.initial_state)), duration,
                           step, method="split_rk4", batched=True)
    assert np.asarray(records["x"]).shape[:2] == (len(aci), 2)
    for row in (0, 1):
        assert _records_difference(model, aci, records, row) < TOLERANCE
    # the run is not trivial: agent 2 (gamma(0) = 5000 I, floor 50) was reset several times
    assert _resets(model, records, agent=1, row=0) >= 3


def test_rk4_run_with_the_exact_drift_matches_aci():
    """Kutta's 3/8 rule at 2.5e-5 (aci's rk4_fused), 0.02 s, gain reset every 2 ms (80 steps).
    2.5e-5 is RK4's accurate step at the published gains (docs/results/stiffness.md's
    reference); at 5e-5 the two implementations part from rounding (1e-13 at 10 ms, a gain
    reset on one side only at 14 ms)."""
    cfg = _config("exact", reset_every=0.002)
    ex = build(cfg)
    aci = _aci_run(ex, "rk4_fused", 0.02, 2.5e-5, record_every=0.002)
    model = JaxACI.from_config(cfg, reset_every=0.002)
    _, records = model.run({k: v[0] for k, v in model.from_framework(_parts(ex.loop, ex.initial_state)).items()},
                           0.02, 2.5e-5, method="rk4")
    assert _records_difference(model, aci, records) < TOLERANCE
    assert _resets(model, records, agent=1) >= 1


@pytest.mark.slow
def test_split_run_with_the_exact_drift_matches_aci_over_1s():
    """The issue's check: exact drift, 1 s at the configured split step (2,000 steps, 100 gain
    resets)."""
    cfg = _config("exact")
    ex = build(cfg)
    step = cfg.solver.step_size
    aci = _aci_run(ex, "split_rk4", 1.0, step, record_every=0.01)
    model = JaxACI.from_config(cfg, reset_every=0.01)
    _, records = model.run({k: v[0] for k, v in model.from_framework(_parts(ex.loop, ex.initial_state)).items()},
                           1.0, step, method="split_rk4")
    assert _records_difference(model, aci, records) < TOLERANCE
    assert _resets(model, records, agent=1) >= 10


def test_gain_reset_acts_on_the_real_block_only():
    """A gamma whose real block is twice the floor times I is kept, although its padded entries
    are zero; one with an eigenvalue below the floor in the real block goes back to gamma(0)."""
    cfg = _config("exact")
    model = JaxACI.from_config(cfg)
    M, Mi = model.M, model.n_basis[0]  # agent 1: 6 of 10 features, floor 5, gamma(0) = 20 I
    floor = np.asarray(model.reset_floor)
    gamma = np.zeros((model.N, M, M))
    for i, size in enumerate(model.n_basis):
        gamma[i, :size, :size] = 2 * floor[i] * np.eye(size)
    gamma[0, :Mi, :Mi] = np.diag([10.0] * (Mi - 1) + [4.9])
    out = np.asarray(model.reset_gains({"gamma": gamma})["gamma"])
    np.testing.assert_array_equal(out[0, :Mi, :Mi], 20 * np.eye(Mi))
    np.testing.assert_array_equal(out[0, Mi:, :], 0.0)
    np.testing.assert_array_equal(out[1:], gamma[1:])


def test_composed_and_two_step_reads_of_the_basis_factors_agree():
    """JaxACI reads E[p_m], E[q_m] through composed (index, weight) lists up to
    COMPOSED_PAIRS_UP_TO agents and as Upsilon, then the pick, beyond: the same right-hand side
    to rounding at five agents (the 200-agent test covers the two-step path against aci)."""
    cfg = _config("dnn")
    ex = build(cfg)
    model = JaxACI.from_config(cfg)
    assert model.compose_pairs
    state = {k: v[0] for k, v in model.from_framework(_parts(ex.loop, perturbed_state(ex, seed=2))).items()}
    composed = jax.jit(model.rhs)(0.37, state)
    model.compose_pairs = False
    two_step = jax.jit(model.rhs)(0.37, state)
    assert quantity_difference(composed, two_step) < 1e-13
    # the check can fail: a feature's weights off shifts the rates
    model.compose_pairs = True
    model.pq_weight = model.pq_weight.at[0, 0].multiply(1.01)
    assert quantity_difference(jax.jit(model.rhs)(0.37, state), two_step) > 1e-6
