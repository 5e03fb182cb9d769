"""Many steps per compiled call (aci.solver.MultiStep): the same numbers as one call per step.

The multi-step path runs the steps between two events as one ``while_loop`` whose body is the
traced step, at the times ``k.to(float64) * h``: the same floating-point operations as the
per-step loop at ``as_time(k * h)``, so the comparisons here are exact (``torch.equal``).
"""

from __future__ import annotations

import pytest
import torch
from conftest import ROOT
from torch._dynamo.utils import counters

from aci import autodiff
from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator, MultiStep, run_simulation
from aci.split import as_time

H = 1e-3


def _toy_step(t, carry):
    """A step that uses what the closed loop's step uses: forward-mode jacobians
    (aci.autodiff), the time, and a carry with a ``None`` leaf and a size-1 batch axis."""
    y, aux = carry
    value, jac = autodiff.value_and_jacobian(torch.tanh, y)  # (1, 3), (1, 3, 3)
    rate = -value + torch.sin(t) * jac.sum(-1) + 0.1 * aux[0]
    return y + H * rate, (rate, None)


def test_multistep_equals_the_step_by_step_loop_and_compiles_once():
    """Steps k0 .. k0 + n - 1 in one call equal the Python loop of the same steps bit for bit,
    for two interval lengths and starts, through one compiled graph (no recompile)."""
    torch.manual_seed(0)
    y0 = torch.randn(1, 3, dtype=torch.float64)
    carry0 = (y0, (torch.zeros(1, 3, dtype=torch.float64), None))
    many = MultiStep(_toy_step, H)
    counters.clear()
    for k0, n in ((0, 7), (7, 30)):
        with torch.no_grad():
            got = many(k0, n, carry0)
        carry = carry0
        for k in range(k0, k0 + n):
            carry = _toy_step(as_time(k * H, like=y0), carry)
        assert got[1][1] is None
        assert torch.equal(got[0], carry[0]) and torch.equal(got[1][0], carry[1][0]), (k0, n)
    assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])


def _compare(config, method, step_size, duration, overrides=()):
    """Final states of ``duration`` seconds through the compiled per-step path (``False``) and
    the multi-step path (``True``), each checked to have taken its path."""
    ex = build(load_config(str(ROOT / "configs" / config),
                           ["solver.startup_duration=0", *overrides]))
    finals = {}
    for multistep in (False, True):
        integ = Integrator(ex.loop, method=method, step_size=step_size, compile=True,
                           multistep=multistep)
        with torch.no_grad():
            result = run_simulation(ex.loop, ex.initial_state, duration=duration,
                                    record_every=0.01, chunk=duration, integrator=integ)
        finals[multistep] = result.states[-1]
        assert bool(multistep) == bool(integ._multistep and integ._multistep._compiled)
    return finals


@pytest.mark.slow
def test_five_agents_split_rk4_multistep_equals_per_step():
    """0.1 s of configs/five_agents.yaml (split_rk4, 5e-4, 200 steps) with the gain reset every
    3.5 ms (7 steps: the events fall inside the record intervals, which the multi-step path
    ends at): the multi-step path equals the per-step compiled path bit for bit. That the
    resets act is checked eagerly: without them the final gain differs."""
    every = ["agent_defaults.critic.reset_every=0.0035"]
    finals = _compare("five_agents.yaml", "split_rk4", 5e-4, 0.1, every)
    assert torch.equal(finals[True], finals[False])
    eager = {}
    for name, overrides in (("reset", every), ("none", ["agent_defaults.critic.reset_every=1"])):
        ex = build(load_config(str(ROOT / "configs" / "five_agents.yaml"),
                               ["solver.startup_duration=0", "solver.compile=false", *overrides]))
        with torch.no_grad():
            eager[name] = run_simulation(ex.loop, ex.initial_state, duration=0.1,
                                         method="split_rk4", step_size=5e-4).states[-1]
    gain = ex.loop.layout.slices["critic_gain"]
    assert not torch.equal(eager["reset"][:, gain], eager["none"][:, gain])
    assert torch.allclose(eager["reset"], finals[True], rtol=1e-9, atol=1e-9)


@pytest.mark.slow
def test_five_agents_extrapolation_rk4_fused_multistep_equals_per_step():
    """0.1 s of configs/five_agents_extrapolation.yaml (rk4_fused, 1e-3) with the points
    redrawn every 35 ms (an event that changes the rates, inside the record intervals): the
    multi-step path equals the per-step compiled path bit for bit."""
    finals = _compare("five_agents_extrapolation.yaml", "rk4_fused", 1e-3, 0.1,
                      ["extrapolation.redraw_every=0.035"])
    assert torch.equal(finals[True], finals[False])
