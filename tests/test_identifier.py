"""The DNN identifier with RISE feedback (docs/method.md#identifier) on the paper's agent."""

from __future__ import annotations

import torch
from torchdiffeq import odeint

from aci.dynamics import PaperAgent
from aci.identifier import DynamicNeuralIdentifier, ExactIdentifier
from aci.state import StateLayout

# Paper gains (docs/method.md#five-agent-network). The linear part of the RISE loop is
# xtilde'' + k_f xtilde' + (k_f alpha_f + gamma_f) xtilde = (forcing), poles -300 +/- 300i.
GAINS = dict(n_hidden=5, k_f=600.0, alpha_f=300.0, gamma_f=5.0, beta_1f=0.2, gamma_wf=0.1,
             gamma_vf=0.1)


def test_identifier_state_error_converges():
    plant = PaperAgent()
    N = 2
    ident = DynamicNeuralIdentifier(plant, N, **GAINS)
    layout = StateLayout(N, {"x": (2,), **ident.state_shapes})
    x0 = torch.tensor([[[1.0, -0.5], [-1.5, 2.0]]])
    state = ident.initial_state(x0, torch.Generator().manual_seed(1))
    # Start the estimate away from the truth, so that there is an error to remove.
    state["xhat"] = x0 + torch.tensor([[[0.5, -0.5], [-0.8, 0.3]]])
    state["xtilde0"] = x0 - state["xhat"]
    y0 = layout.pack({"x": x0, **state})

    def u_of(t, x):
        # A fixed smooth input: the known optimal feedback (keeps the open-loop unstable agent
        # bounded) plus sin t for agent 1 and cos 2t for agent 2.
        drive = torch.stack([torch.sin(t), torch.cos(2 * t)])
        return (-(torch.cos(2 * x[..., 0]) + 2) * x[..., 1] + drive)[..., None]

    def rhs(t, y):
        p = layout.unpack(y)
        u = u_of(t, p["x"])
        _, d = ident.derivatives(p["x"], u, u, p)
        return layout.pack({"x": plant(p["x"], u), **d})

    times = torch.linspace(0.0, 1.0, 11)
    # dt = 1e-3: |h lambda| = 0.42 for the RISE poles, well inside RK4's stability region; in a
    # check outside the suite, dt = 5e-4 changed ||xtilde|| at t = 0.9 s by less than 1e-11.
    ys = odeint(rhs, y0, times, method="rk4", options={"step_size": 1e-3})
    parts = [layout.unpack(y) for y in ys]
    xtilde = torch.stack([(p["x"] - p["xhat"]).norm(dim=-1)[0] for p in parts])  # (T, N)
    assert torch.all(torch.isfinite(ys))
    assert torch.all(xtilde[0] > 0.5)  # it starts large ...
    # ... and after the transient (e-folding 1/300 s) it is set by the network's approximation
    # error, ~ |d/dt (f - fhat)| / (k_f alpha_f) ~ 1e-5 here (seen: <= 6e-5 over t in [0.3, 3] s).
    # 1e-3 is 20x above that and 700x below the initial error.
    assert torch.all(xtilde[3:] < 1e-3), xtilde
    # xtilde' = x' - Fhat when the applied input is the policy: the estimate of the derivative
    # converges too (seen <= 5e-4 after 0.3 s; 1e-2 is 5x below typical |x'| ~ 0.5 - 2.5).
    p = parts[-1]
    u = u_of(times[-1], p["x"])
    F_hat, _ = ident.derivatives(p["x"], u, u, p)
    assert (F_hat - plant(p["x"], u)).norm(dim=-1).max() < 1e-2


def test_derivative_estimate_excludes_probe():
    """Fhat uses the policy's u; the identifier state is driven by u + probe (docs/method.md#identifier)."""
    plant = PaperAgent()
    ident = DynamicNeuralIdentifier(plant, 3, **GAINS)
    x = torch.randn(4, 3, 2)
    state = ident.initial_state(x + 0.1 * torch.randn(4, 3, 2), torch.Generator().manual_seed(2))
    u, u_applied = torch.randn(4, 3, 1), torch.randn(4, 3, 1)
    F_hat, d = ident.derivatives(x, u, u_applied, state)
    g = plant.input_gain(x)
    # Same terms summed in the same order except the input: rounding of O(100) numbers (k_f mu).
    torch.testing.assert_close(d["xhat"] - F_hat, (g @ (u_applied - u)[..., None])[..., 0],
                               rtol=0, atol=1e-12)
    assert torch.all(d["xtilde0"] == 0)


def test_initial_state_and_seed():
    ident = DynamicNeuralIdentifier(PaperAgent(), 2, **GAINS, init_range=0.7)
    x0 = torch.randn(3, 2, 2)
    s1 = ident.initial_state(x0, torch.Generator().manual_seed(5))
    s2 = ident.initial_state(x0, torch.Generator().manual_seed(5))
    s3 = ident.initial_state(x0, torch.Generator().manual_seed(6))
    assert torch.equal(s1["xhat"], x0) and torch.all(s1["xtilde0"] == 0)
    assert torch.all(s1["rise_v"] == 0)
    assert s1["identifier_W"].shape == (3, 2, 6, 2) and s1["identifier_V"].shape == (3, 2, 2, 5)
    assert s1["identifier_W"].abs().max() <= 0.7 and s1["identifier_V"].abs().max() <= 0.7
    assert torch.equal(s1["identifier_W"], s2["identifier_W"])
    assert not torch.equal(s1["identifier_W"], s3["identifier_W"])


def test_weight_projection_is_tangent_on_the_boundary():
    W = torch.randn(2, 3, 6, 2)
    # On the sphere of radius 2 (a hair outside, so that rounding cannot put it inside).
    W = W / W.flatten(-2).norm(dim=-1)[..., None, None] * (2.0 + 1e-12)
    rate = torch.randn(2, 3, 6, 2)
    projected = DynamicNeuralIdentifier._project(W, rate, torch.tensor([2.0, 2.0, 2.0]))
    outward = (W * rate).flatten(-2).sum(-1)
    radial = (W * projected).flatten(-2).sum(-1)
    # Outward rates lose their radial part (to rounding); inward ones are untouched.
    assert torch.all(radial[outward > 0].abs() < 1e-12)
    torch.testing.assert_close(projected[outward <= 0], rate[outward <= 0], rtol=0, atol=0)
    # Inside the ball nothing changes.
    inside = DynamicNeuralIdentifier._project(0.5 * W, rate, torch.tensor([2.0, 2.0, 2.0]))
    torch.testing.assert_close(inside, rate, rtol=0, atol=0)


def test_exact_identifier_is_the_true_closed_loop():
    """Fhat = f(x) + g(x) u under the policy's u (not the applied u + probe), with SPEC 5's f and
    g written out here: f = [-x1 + x2, -0.5 x1 - 0.5 x2 (1 - (cos 2x1 + 2)^2)], g = [0, cos 2x1 + 2]'."""
    x, u = 2 * torch.randn(5, 2, 2), torch.randn(5, 2, 1)
    F_hat, d = ExactIdentifier(PaperAgent()).derivatives(x, u, u + 1.0, {})
    assert d == {}
    x1, x2 = x[..., 0], x[..., 1]
    c = torch.cos(2 * x1) + 2
    hand = torch.stack([-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - c**2) + c * u[..., 0]], dim=-1)
    # The same operations on O(10) numbers, possibly in another order: a few ulps.
    torch.testing.assert_close(F_hat, hand, rtol=0, atol=1e-12)


def _weight_rates_by_hand(state, x, xhat_dot, gamma_wf, gamma_vf):
    """docs/method.md#identifier's weight laws with s' = [diag(sigmoid'(z)); 0] written out as matrices."""
    W, V, xhat = state["identifier_W"], state["identifier_V"], state["xhat"]
    z = torch.einsum("bndm,bnd->bnm", V, xhat)
    sig = torch.sigmoid(z)
    ds = torch.diag_embed(sig * (1 - sig))
    ds = torch.cat([ds, torch.zeros_like(ds[..., :1, :])], dim=-2)  # (B, N, M_f + 1, M_f)
    xtilde = x - xhat
    a = torch.einsum("bnjm,bndm,bnd->bnj", ds, V, xhat_dot)  # s' Vf' xhat'
    W_dot = gamma_wf * a[..., :, None] * xtilde[..., None, :]
    b = torch.einsum("bnd,bnjd,bnjm->bnm", xtilde, W, ds)  # xtilde' Wf' s'
    V_dot = gamma_vf * xhat_dot[..., :, None] * b[..., None, :]
    return W_dot, V_dot


def test_elementwise_and_general_jacobian_paths_agree():
    """The sigmoid's s' kept as its diagonal gives the weight rates of the full-jacobian path
    (one forward-mode pass per hidden unit) and of the matrices written out, to rounding."""
    torch.manual_seed(3)
    plant = PaperAgent()
    B, N = 4, 3
    x = torch.randn(B, N, 2)
    u = torch.randn(B, N, 1)
    diagonal = DynamicNeuralIdentifier(plant, N, **GAINS)
    general = DynamicNeuralIdentifier(plant, N, elementwise=False, **GAINS)
    assert diagonal.elementwise and not general.elementwise
    state = diagonal.initial_state(x + 0.1, torch.Generator().manual_seed(0))
    state["xhat"] = x - 0.05 * torch.randn(B, N, 2)
    state["rise_v"] = torch.randn(B, N, 2)
    F1, d1 = diagonal.derivatives(x, u, u + 0.3, state)
    F2, d2 = general.derivatives(x, u, u + 0.3, state)
    for key in d1:
        torch.testing.assert_close(d1[key], d2[key], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(F1, F2, rtol=0, atol=0)
    W_dot, V_dot = _weight_rates_by_hand(state, x, d1["xhat"], GAINS["gamma_wf"], GAINS["gamma_vf"])
    torch.testing.assert_close(d1["identifier_W"], W_dot, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(d1["identifier_V"], V_dot, rtol=1e-13, atol=1e-13)
