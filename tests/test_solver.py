"""The solver: ``rk4_fused`` (torchdiffeq's rk4 in one step function: same numbers, order 4) and
the startup layer of ``run_simulation``."""

import math

import torch
from conftest import ROOT

from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator, run_simulation
from aci.solvers.rk4_fused import FusedRK4


def _five_agents():
    return build(load_config(ROOT / "configs/five_agents.yaml", ["solver.compile=false"]))


def test_one_fused_step_is_torchdiffeq_rk4_bit_for_bit():
    """Same stages in the same order with the same constants: identical to the last bit."""
    ex = _five_agents()
    with torch.no_grad():
        ref = Integrator(ex.loop, method="rk4", step_size=1e-4)(ex.initial_state, 0.0, 1e-4)
        fused = Integrator(ex.loop, method="rk4_fused", step_size=1e-4)(ex.initial_state, 0.0, 1e-4)
    assert torch.equal(ref, fused)


def test_fused_rk4_follows_torchdiffeq_rk4_over_many_steps():
    """At RK4's accurate step, over 400 steps, only the stage times differ (t0 + k h against
    torchdiffeq's linspace) in their last bits; the states agree to ~1e-12 relative (seen 3.7e-12
    after 2,800 steps). At dt = 1e-4, near RK4's stability edge for the stiff critic, the same
    rounding differences grow to ~7e-9: this test would see a wrong stage at any step."""
    ex = _five_agents()
    with torch.no_grad():
        ref = Integrator(ex.loop, method="rk4", step_size=2.5e-5)(ex.initial_state, 0.0, 0.01)
        fused = Integrator(ex.loop, method="rk4_fused", step_size=2.5e-5)(ex.initial_state, 0.0,
                                                                              0.01)
    rel = ((ref - fused).abs() / (ref.abs() + 1.0)).max().item()
    assert rel < 1e-10, rel


def test_fused_rk4_convergence_order_is_four():
    """``y' = -a y + cos t`` has a closed form; halving h divides the error by ~16."""
    a = 5.0

    def rhs(t, y):
        return -a * y + torch.cos(t)

    def exact(t, y0):
        particular = (a * math.cos(t) + math.sin(t)) / (a * a + 1)
        return (y0 - a / (a * a + 1)) * math.exp(-a * t) + particular

    y0, T = torch.tensor([[1.0]]), 2.0
    steps = [0.05, 0.025, 0.0125, 0.00625]
    errors = [abs(FusedRK4(rhs).integrate(0.0, y0, h, round(T / h)).item() - exact(T, 1.0))
              for h in steps]
    slopes = [math.log(errors[k] / errors[k + 1]) / math.log(2) for k in range(len(errors) - 1)]
    # Order 4; 3.8..4.2 leaves room for the pre-asymptotic term at a h = 0.25 (seen 3.89, 3.96).
    assert all(3.8 < s < 4.2 for s in slopes), (slopes, errors)


def _weights(ex, y):
    return ex.loop.layout.unpack(y)["critic_weights"]


def test_startup_layer_integrates_its_intervals_at_the_fine_step():
    """The first startup intervals are the fine integrator's, the rest the normal one's: the
    same numbers as calling them by hand, bit for bit."""
    ex = _five_agents()
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=0.04, method="split_rk4",
                                step_size=1e-3, record_every=0.01, startup_duration=0.02,
                                startup_substeps=4)
        fine = Integrator(ex.loop, method="split_rk4", step_size=2.5e-4)
        coarse = Integrator(ex.loop, method="split_rk4", step_size=1e-3)
        y = ex.initial_state
        expected = [y]
        for k, integ in enumerate([fine, fine, coarse, coarse]):
            y = integ(y, 0.01 * k, 0.01 * (k + 1))  # the gain reset is the integrator's event
            expected.append(y)
    assert torch.equal(result.states, torch.stack(expected))


def test_startup_layer_removes_the_initial_splitting_error():
    """At t = 0 the critic collapses the initial Bellman error and the RISE loop settles within
    milliseconds, where Strang splitting at dt = 1e-3 errs most: after 0.02 s its weights are
    ~5e-2 from RK4 at its accurate step 2.5e-5 (seen 6.1e-2); 16 substeps over those 0.02 s
    cut that by ~16^2 = 256 (seen 1.8e-4, 340x)."""
    ex = _five_agents()
    with torch.no_grad():
        ref = Integrator(ex.loop, method="rk4_fused", step_size=2.5e-5)(ex.initial_state, 0.0,
                                                                        0.02)
        runs = {substeps: run_simulation(ex.loop, ex.initial_state, duration=0.02,
                                         method="split_rk4", step_size=1e-3, record_every=0.02,
                                         startup_duration=0.02, startup_substeps=substeps)
                for substeps in (1, 16)}
    error = {k: (_weights(ex, r.states[-1]) - _weights(ex, ref)).abs().max().item()
             for k, r in runs.items()}
    assert error[1] > 1e-2, error  # the error the layer is there for
    assert error[16] < error[1] / 50 and error[16] < 1e-3, error
