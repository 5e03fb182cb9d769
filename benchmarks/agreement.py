"""The check that the NumPy baseline and the framework integrate the same equations.

With the exact drift in place of the identifier (``identifier.kind: exact``; the identifier's
``sgn`` would turn rounding differences into O(beta_1f dt) jumps), both integrate the five-agent
closed loop with the same fixed-step RK4 (Kutta's 3/8 rule, torchdiffeq's ``rk4``) from the same
initial state. The framework's trajectory is mapped to the baseline's layout and compared entry by
entry, relative to ``max(1, |entry|)``, at ten times along the way.

How tight 1e-9 is: the stiff critic's gain collapse in the first ~10 ms amplifies a relative
perturbation of 1e-15 of the initial state to ~1e-9 of the gains (seen with the baseline alone,
two runs); rounding differences between two implementations (other summation orders, compiled
kernels) are perturbations of that size. Past the transient the difference decays again.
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


def exact_drift(cfg: ExperimentConfig) -> ExperimentConfig:
    return dataclasses.replace(cfg, identifier=dataclasses.replace(cfg.identifier, kind="exact"))


def trajectory_difference(cfg: ExperimentConfig, *, duration: float, step_size: float,
                          compile: bool = False, n_records: int = 10) -> dict:
    """Integrate ``cfg`` with the exact drift on both sides and compare at ``n_records`` times.

    The trajectories are compared at ``duration * k / n_records``, ``k = 1..n_records``; each
    side runs with the same uniform grid of ``step_size``. Returns ``max_relative_difference``
    (over the records and entries, of ``|a - b| / max(1, |b|)``), ``final_relative_difference``,
    ``largest_entry`` and the wall seconds of each side.
    """
    cfg = exact_drift(cfg)
    ex = build(cfg)
    base, yb = baseline_of(cfg, ex)
    integrator = Integrator(ex.loop, method="rk4", step_size=step_size, compile=compile)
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
    rel = [np.abs(a - b) / np.maximum(1.0, np.abs(b)) for a, b in zip(framework, baseline, strict=True)]
    return {"max_relative_difference": float(max(r.max() for r in rel)),
            "final_relative_difference": float(rel[-1].max()),
            "largest_entry": float(max(np.abs(b).max() for b in baseline)),
            "finite": bool(all(np.isfinite(b).all() and np.isfinite(a).all()
                               for a, b in zip(framework, baseline, strict=True))),
            "times": times[1:], "framework_s": framework_s, "baseline_s": baseline_s}
