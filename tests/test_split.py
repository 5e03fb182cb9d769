"""The split integrator (aci.split): exact critic flow, convergence order, stability, gradients."""

import math

import pytest
import torch
from conftest import rk4_config

from aci.experiment import build
from aci.solver import Integrator
from aci.split import NEWTON_ITERATIONS, SplitProblem, SplitRK4, critic_flow, log_growth


def _critic_rhs(w, gain, omega, r, eta_c, nu, lam):
    g_omega = gain @ omega
    norm = 1 + nu * omega @ g_omega
    delta = r + w @ omega
    return (-eta_c * delta / norm * g_omega,
            eta_c * lam * gain - eta_c / norm * torch.outer(g_omega, g_omega))


def _rk4_critic(w, gain, omega, r, h, n, eta_c, nu, lam):
    dt = h / n
    for _ in range(n):
        k = []
        ws, gs = w, gain
        for c in (0.0, 0.5, 0.5, 1.0):
            if k:
                ws, gs = w + c * dt * k[-1][0], gain + c * dt * k[-1][1]
            k.append(_critic_rhs(ws, gs, omega, r, eta_c, nu, lam))
        w = w + dt / 6 * (k[0][0] + 2 * k[1][0] + 2 * k[2][0] + k[3][0])
        gain = gain + dt / 6 * (k[0][1] + 2 * k[1][1] + 2 * k[2][1] + k[3][1])
    return w, gain


@pytest.mark.parametrize("nu,scale", [(0.005, 1.0), (0.0005, 30.0), (0.005, 1e-4)])
def test_critic_flow_matches_fine_rk4(nu, scale):
    """The closed-form flow equals a converged RK4 solution of the frozen critic ODE."""
    gen = torch.Generator().manual_seed(0)
    M = 3
    omega = scale * torch.randn(M, generator=gen)
    a = torch.randn(M, M, generator=gen)
    gain = 50.0 * (a @ a.T + M * torch.eye(M))
    w = torch.randn(M, generator=gen)
    r = 0.7
    h, eta_c = 1e-3, 20.0
    # The fast rate is eta_c / nu <= 4e4 /s; 2e4 RK4 substeps over 1e-3 s give h*rate <= 2e-3,
    # deep in RK4's accuracy regime (error ~ (h rate)^4 ~ 1e-11 relative).
    w_ref, g_ref = _rk4_critic(w, gain, omega, r, h, 20000, eta_c, nu, 0.0)
    expand = lambda t: t[None, None]  # noqa: E731
    w_new, g_new = critic_flow(expand(w), expand(gain), expand(omega), torch.tensor([[r]]), h,
                               eta_c=torch.tensor([eta_c]), nu=torch.tensor([nu]),
                               forgetting=None)
    assert torch.allclose(w_new[0, 0], w_ref, rtol=1e-8, atol=1e-9)
    assert torch.allclose(g_new[0, 0], g_ref, rtol=1e-8, atol=1e-6)


def _bisect_log_growth(ct, s0, nu, iterations=200):
    """The root of expm1(q) + nu s0 q - ct s0 by bisection on [0, log1p(ct s0)] (H is increasing)."""
    lo, hi = torch.zeros_like(s0), torch.log1p(ct * s0)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        above = torch.expm1(mid) + nu * s0 * mid - ct * s0 > 0
        lo, hi = torch.where(above, lo, mid), torch.where(above, mid, hi)
    return 0.5 * (lo + hi)


def test_newton_reaches_the_root_over_24_decades():
    """log_growth's fixed Newton steps solve H(q) = 0 to rounding for c t s0, nu s0 in [1e-12, 1e12].

    Reference: bisection (an independent method; 200 halvings of an interval of length <= 28
    reach the spacing of doubles). Tolerance 8 ulp of q: the residual of a double q is rounding.
    A step fewer than the module uses must still be converged (the margin the docstring claims).
    """
    a = torch.logspace(-12, 12, 97, dtype=torch.float64)[:, None]  # c t s0
    b = torch.logspace(-12, 12, 97, dtype=torch.float64)[None, :]  # nu s0
    s0 = torch.ones_like(a * b)
    ct, nu = a * s0, b * s0  # s0 = 1: a and b are ct and nu themselves
    reference = _bisect_log_growth(ct, s0, nu)
    q = log_growth(ct, s0, nu)
    tolerance = 8 * torch.finfo(torch.float64).eps * reference.abs().clamp_min(1e-300)
    assert ((q - reference).abs() <= tolerance).all()
    import aci.split as split
    try:
        split.NEWTON_ITERATIONS = NEWTON_ITERATIONS - 1
        fewer = log_growth(ct, s0, nu)
    finally:
        split.NEWTON_ITERATIONS = NEWTON_ITERATIONS
    assert ((fewer - reference).abs() <= tolerance).all()
    # and the test can fail: three steps are far from converged somewhere on the grid
    try:
        split.NEWTON_ITERATIONS = 3
        assert not ((log_growth(ct, s0, nu) - reference).abs() <= tolerance).all()
    finally:
        split.NEWTON_ITERATIONS = NEWTON_ITERATIONS


def test_critic_flow_with_forgetting_is_second_order():
    """With lambda > 0 the forgetting factor is split off: the error falls as h^3 per step."""
    gen = torch.Generator().manual_seed(1)
    M = 2
    omega = torch.randn(M, generator=gen)
    # gamma(0) = I keeps the least-squares rate near eta_c |omega|^2 ~ 40 /s, so h = 0.01 is in
    # the asymptotic regime (h * rate ~ 0.4) where the splitting error shows its order.
    gain = torch.eye(M)
    w = torch.randn(M, generator=gen)
    eta_c, nu, lam = 20.0, 0.005, 0.5
    errors = []
    for h in (0.01, 0.005):
        w_ref, _ = _rk4_critic(w, gain, omega, 0.3, h, 2000, eta_c, nu, lam)
        w_new, _ = critic_flow(w[None, None], gain[None, None], omega[None, None],
                               torch.tensor([[0.3]]), h, eta_c=torch.tensor([eta_c]),
                               nu=torch.tensor([nu]), forgetting=torch.tensor([lam]))
        errors.append((w_new[0, 0] - w_ref).norm().item())
    # Local error of a Strang split is O(h^3): halving h divides it by ~8 (accept 6..10).
    assert 6 < errors[0] / errors[1] < 10


class LinearForced(SplitProblem):
    """``y' = -a y + cos(t)``: stiff part ``-a y`` (exact flow), non-stiff part ``cos t``."""

    def __init__(self, a):
        self.a = a

    def nonstiff(self, t, y):
        return torch.cos(t) * torch.ones_like(y), None

    def stiff(self, y, aux, h):
        return y * math.exp(-self.a * h)

    def exact(self, t, y0):
        a = self.a
        particular = (a * math.cos(t) + math.sin(t)) / (a * a + 1)
        return (y0 - a / (a * a + 1)) * math.exp(-a * t) + particular


def test_split_convergence_order_is_two():
    """Slope of log(error) against log(h) matches the stated order 2 (exact solution known)."""
    prob = LinearForced(a=20.0)
    y0, T = torch.tensor([[1.0]]), 2.0
    errors, steps = [], [0.1, 0.05, 0.025, 0.0125]
    for h in steps:
        y = SplitRK4(prob).integrate(0.0, y0, h, round(T / h))
        errors.append(abs(y.item() - prob.exact(T, 1.0)))
    slopes = [math.log(errors[k] / errors[k + 1]) / math.log(2) for k in range(len(errors) - 1)]
    # Order 2: each halving divides the error by 4; allow 1.8..2.2 for pre-asymptotic terms.
    assert all(1.8 < s < 2.2 for s in slopes), slopes


def test_split_stable_where_rk4_explodes_on_the_linear_problem():
    """At a h = 50, far outside RK4's stability interval (|a h| < 2.78), RK4 blows up."""
    a, h, n = 5e4, 1e-3, 200
    prob = LinearForced(a)
    y0 = torch.tensor([[1.0]])
    y = SplitRK4(prob).integrate(0.0, y0, h, n)
    assert abs(y.item() - prob.exact(h * n, 1.0)) < 1e-3
    z = y0.clone()
    for k in range(n):  # classic RK4 on the same problem
        t = torch.tensor(k * h)
        f = lambda t, y: -a * y + torch.cos(t)  # noqa: E731
        k1 = f(t, z)
        k2 = f(t + h / 2, z + h / 2 * k1)
        k3 = f(t + h / 2, z + h / 2 * k2)
        k4 = f(t + h, z + h * k3)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert not torch.isfinite(z).all() or z.abs().item() > 1e100


def _stiff_single_agent(method_free=True):
    """The single-agent benchmark with the stiff critic of the paper's agent 1 (nu = 5e-4)."""
    return rk4_config({
        "name": "stiff", "graph": {"adjacency": [[0]], "pinning": [1]},
        "identifier": {"kind": "exact"},
        "probe": {"amplitude": 1.0, "off_after": 16.0},
        "solver": {"step_size": 1e-3, "duration": 0.2, "record_every": 0.01},
        "agents": {1: {"x0": [3.0, -1.0], "basis": {"cross_terms": False},
                       "critic": {"eta_c": 20.0, "nu": 0.0005, "initial_gain": 5000.0},
                       "actor": {"eta_a": 10.0}}},
    })


def test_split_stable_where_rk4_explodes_on_the_closed_loop():
    """The critic's rate eta_c / nu = 4e4 /s: RK4 at dt = 1e-3 diverges, the split scheme not."""
    cfg = _stiff_single_agent()
    ex = build(cfg)
    y_rk4 = ex.initial_state
    y_split = ex.initial_state
    rk4 = Integrator(ex.loop, method="rk4", step_size=1e-3)
    split = Integrator(ex.loop, method="split_rk4", step_size=1e-3)
    with torch.no_grad():
        for k in range(20):
            y_rk4 = rk4(y_rk4, 0.01 * k, 0.01 * (k + 1))
            y_split = split(y_split, 0.01 * k, 0.01 * (k + 1))
    rk4_w = ex.loop.layout.unpack(y_rk4)["critic_weights"]
    split_w = ex.loop.layout.unpack(y_split)["critic_weights"]
    assert not torch.isfinite(rk4_w).all() or rk4_w.abs().max() > 1e6
    assert torch.isfinite(y_split).all() and split_w.abs().max() < 10


def test_split_matches_accurate_rk4_on_the_closed_loop():
    """Split at dt = 1e-3 agrees with RK4 at its accurate step 2.5e-5 over 0.2 s."""
    cfg = _stiff_single_agent()
    ex = build(cfg)
    with torch.no_grad():
        y_split = Integrator(ex.loop, method="split_rk4", step_size=1e-3)(ex.initial_state, 0, 0.1)
        y_ref = Integrator(ex.loop, method="rk4", step_size=2.5e-5)(ex.initial_state, 0, 0.1)
    lay = ex.loop.layout
    ws, wr = lay.unpack(y_split)["critic_weights"], lay.unpack(y_ref)["critic_weights"]
    xs, xr = lay.unpack(y_split)["x"], lay.unpack(y_ref)["x"]
    # Second-order splitting at h = 1e-3: the weights move by O(1) over 0.1 s; 1e-3 is ~h^2 * 1e3.
    assert (ws - wr).abs().max() < 1e-3
    assert (xs - xr).abs().max() < 1e-4


def test_split_gradients_match_finite_differences():
    """Gradients flow through the scheme (Newton iterations included) and match central FD."""
    cfg = _stiff_single_agent()
    ex = build(cfg)
    y0 = ex.initial_state.clone()
    lay = ex.loop.layout
    stepper = SplitRK4(ex.loop)

    def final_value(x0):
        y = y0.clone()
        y[:, lay.slices["x"]] = x0
        y = stepper.integrate(0.0, y, 1e-3, 5)
        return lay.unpack(y)["critic_weights"].sum() + lay.unpack(y)["x"].sum()

    x0 = y0[:, lay.slices["x"]].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(final_value(x0), x0)
    eps = 1e-6
    fd = torch.zeros_like(x0)
    with torch.no_grad():
        for j in range(x0.shape[1]):
            e = torch.zeros_like(x0)
            e[0, j] = eps
            fd[0, j] = (final_value(x0 + e) - final_value(x0 - e)) / (2 * eps)
    # Central differences at eps = 1e-6 carry ~eps^2 truncation and ~1e-16/eps rounding: 1e-6 rel.
    assert torch.allclose(grad, fd, rtol=1e-6, atol=1e-8), (grad, fd)
