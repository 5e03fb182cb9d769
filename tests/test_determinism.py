"""Determinism: the same config and seed give bitwise-identical runs on the CPU; the seed moves
only the identifier's random initial weights."""

from __future__ import annotations

import torch
from conftest import ROOT

from aci.config import load_config
from aci.experiment import build
from aci.solver import run_simulation

FIVE = str(ROOT / "configs" / "five_agents.yaml")
IDENTIFIER_WEIGHTS = ("identifier_W", "identifier_V")


def simulate(seed: int):
    cfg = load_config(FIVE, ["solver.compile=false", f"seed={seed}"])
    ex = build(cfg)
    s = cfg.solver
    result = run_simulation(ex.loop, ex.initial_state, duration=0.03, method=s.method,
                            step_size=s.step_size, record_every=s.record_every)
    return ex, result.states


def test_same_seed_is_bitwise_identical():
    (_, a), (_, b) = simulate(7), simulate(7)
    assert a.shape == (4, 1, 755)
    assert torch.equal(a, b)  # bitwise: no tolerance


def test_the_seed_moves_only_the_identifier_initialisation():
    (ex, a), (_, b) = simulate(7), simulate(8)
    layout = ex.loop.layout
    pa, pb = layout.unpack(a[0]), layout.unpack(b[0])
    for name in layout.shapes:
        if name in IDENTIFIER_WEIGHTS:
            # Uniform in [-1, 1]: two seeds agree in no entry.
            assert not (pa[name] == pb[name]).any(), name
        else:
            assert torch.equal(pa[name], pb[name]), name
    # ... and through the identifier, the trajectory.
    xa, xb = layout.unpack(a[-1])["x"], layout.unpack(b[-1])["x"]
    assert not torch.equal(xa, xb)
