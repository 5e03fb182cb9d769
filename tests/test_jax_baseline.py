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


@pytest.mark.parametrize("identifier", ["exact", "dnn"])
def test_right_hand_side_matches_aci(identifier):
    cfg = _config(identifier)
    ex = build(cfg)
    y = perturbed_state(ex)
    with torch.no_grad():
        rate = ex.loop(torch.tensor(0.37, dtype=y.dtype), y)
    model = JaxACI.from_config(cfg)
    state = {k: v[0] for k, v in model.from_framework(_parts(ex.loop, y)).items()}
    reference = {k: v[0] for k, v in model.from_framework(_parts(ex.loop, rate)).items()}
    got = jax.jit(model.rhs)(0.37, state)
    scale = max(float(np.abs(v).max()) for v in reference.values())
    # As tests/test_numpy_baseline.py: rounding only, a few ulps of the largest terms (gamma'
    # reaches ~1e6 here); 1e-13 of the largest entry leaves a margin of ~100.
    assert scale > 1.0
    for k, ref in reference.items():
        assert np.abs(np.asarray(got[k]) - np.asarray(ref)).max() < 1e-13 * scale, k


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
