"""The check that the NumPy baseline and the framework integrate the same equations.

With the exact drift in place of the identifier (``identifier.kind: exact``; the identifier's
``sgn`` would turn rounding differences into O(beta_1f dt) jumps), both integrate the five-agent
closed loop with the same fixed-step RK4 (Kutta's 3/8 rule, torchdiffeq's ``rk4``) from the same
initial state. The framework's trajectory is mapped to the baseline's layout and compared quantity
by quantity: for every agent and state component (x, Wc, gamma, Wa, cost, the identifier's), the
largest difference relative to ``max(1, largest |entry| of that quantity)``, at ten times along
the way. That is the difference asserted to be below 1e-9.

Why per quantity and not entry by entry: in the first ~15 ms the least-squares gain gamma of
agent 1 (nu = 5e-4, gamma(0) = 100 I) collapses along the regressor, and entries of order 1 are
left by the cancellation of entries of order 100. This is ill-conditioned in itself: two runs of
the baseline alone, one with its initial state perturbed by 1e-15 (relative), differ there by
1e-9 entry by entry, 1e-10 per quantity, and 2e-11 outside gamma (seen at t = 10 ms; the
framework against the baseline: 1.7e-9, 1.5e-10, 3e-11). Rounding differences between two
implementations are perturbations of that size, so entry by entry 1e-9 is at the limit of what
the problem allows in the transient; per quantity it holds with a margin. Both are reported.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from aci.config import ExperimentConfig
from aci.experiment import build
from aci.solver import Integrator

from .numpy_baseline import NumpyACI, integrate


def parts_of(loop, y: torch.Tensor, row: int = 0) -> dict:
    """The state components of scenario ``row`` of ``y`` (B, D), as NumPy arrays."""
    return {k: v[row].detach().cpu().numpy() for k, v in loop.layout.unpack(y).items()}


def baseline_of(cfg: ExperimentConfig, experiment, row: int = 0):
    """The NumPy network of ``cfg`` and the baseline's copy of the framework's initial state."""
    base = NumpyACI.from_config(cfg)
    return base, base.from_framework(parts_of(experiment.loop, experiment.initial_state, row))


def quantity_difference(base: NumpyACI, a: np.ndarray, b: np.ndarray) -> float:
    """Max over agents and state components of ``max |a - b| / max(1, max |b|)``."""
    worst = 0.0
    for i in range(base.N):
        qa, qb = base.unpack_agent(a, i), base.unpack_agent(b, i)
        for name, ref in qb.items():
            scale = max(1.0, float(np.abs(ref).max()))
            worst = max(worst, float(np.abs(qa[name] - ref).max()) / scale)
    return worst


def exact_drift(cfg: ExperimentConfig) -> ExperimentConfig:
    return dataclasses.replace(cfg, identifier=dataclasses.replace(cfg.identifier, kind="exact"))


def trajectory_difference(cfg: ExperimentConfig, *, duration: float, step_size: float,
                          compile: bool = False, n_records: int = 10) -> dict:
    """Integrate ``cfg`` with the exact drift on both sides and compare at ``n_records`` times.

    The trajectories are compared at ``duration * k / n_records``, ``k = 1..n_records``; each
    side runs with the same uniform grid of ``step_size``. Returns ``max_relative_difference``
    (over the records, of :func:`quantity_difference`), ``final_relative_difference`` (at the
    end), ``max_entrywise_difference`` (of ``|a - b| / max(1, |b|)`` entry by entry),
    ``largest_entry`` and the wall seconds of each side.
    """
    cfg = exact_drift(cfg)
    ex = build(cfg)
    base, yb = baseline_of(cfg, ex)
    # no gain reset: the baseline's integrate() has none (test_gain_resets_match_the_baseline
    # compares the reset separately)
    integrator = Integrator(ex.loop, method="rk4", step_size=step_size, compile=compile,
                            events=False)
    n_steps = round(duration / step_size / n_records)
    y, times = ex.initial_state, [0.0]
    framework, baseline = [], []
    start = time.perf_counter()
    with torch.no_grad():
        for k in range(n_records):
            y = integrator(y, k * n_steps * step_size, (k + 1) * n_steps * step_size)
            framework.append(base.from_framework(parts_of(ex.loop, y)))
    framework_s = time.perf_counter() - start
    start = time.perf_counter()
    for k in range(n_records):
        yb = integrate(base.rhs, yb, k * n_steps * step_size, (k + 1) * n_steps * step_size,
                       step_size)
        baseline.append(yb)
        times.append((k + 1) * n_steps * step_size)
    baseline_s = time.perf_counter() - start
    per_quantity = [quantity_difference(base, a, b) for a, b in zip(framework, baseline, strict=True)]
    per_entry = [float((np.abs(a - b) / np.maximum(1.0, np.abs(b))).max())
                 for a, b in zip(framework, baseline, strict=True)]
    return {"max_relative_difference": max(per_quantity),
            "final_relative_difference": per_quantity[-1],
            "max_entrywise_difference": max(per_entry),
            "largest_entry": float(max(np.abs(b).max() for b in baseline)),
            "finite": bool(all(np.isfinite(b).all() and np.isfinite(a).all()
                               for a, b in zip(framework, baseline, strict=True))),
            "times": times[1:], "framework_s": framework_s, "baseline_s": baseline_s}
