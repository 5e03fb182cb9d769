"""Known answer of docs/method.md#known-answers: at W* with the exact drift the Bellman error vanishes."""

from __future__ import annotations

import pytest
import torch
from conftest import FIVE_AGENT_ADJACENCY, FIVE_AGENT_PINNING, ROOT, rk4_config

from aci.config import apply_overrides, from_dict, load_raw
from aci.experiment import build

W_STAR = [0.5, 1.0, 0.0]  # V* = 0.5 x1^2 + x2^2 in the basis [e1^2, e2^2, e1 e2]


# SPEC section 5 written out here, independently of aci.dynamics: the agent's drift f, input
# gain g (as the scalar c = cos(2 x1) + 2 in g = [0, c]') and the optimal policy u*.
def hand_drift(x1, x2):
    c = torch.cos(2 * x1) + 2
    return torch.stack([-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - c**2)], dim=-1)


def hand_gain(x1):
    return torch.cos(2 * x1) + 2


def hand_u_star(x1, x2):
    return -(torch.cos(2 * x1) + 2) * x2


def hand_closed_loop(x1, x2, u):
    """``f(x) + g(x) u`` (B, 2) for a scalar input u (B,)."""
    F = hand_drift(x1, x2)
    return torch.stack([F[:, 0], F[:, 1] + hand_gain(x1) * u], dim=-1)


def hand_bellman_error(x1, x2, u, critic_weights):
    """``delta = r + Wc' omega`` with ``r = x'x + u^2`` (Q = I, R = 1, e = x) and
    ``omega = d sigma / dx F`` for sigma = [x1^2, x2^2, x1 x2], F = f + g u, all by hand."""
    F = hand_closed_loop(x1, x2, u)
    omega = torch.stack([2 * x1 * F[:, 0], 2 * x2 * F[:, 1], x2 * F[:, 0] + x1 * F[:, 1]], dim=-1)
    return x1**2 + x2**2 + u**2 + omega @ torch.as_tensor(critic_weights), omega


def single_agent_loop():
    raw = apply_overrides(load_raw(ROOT / "configs" / "single_agent.yaml"),
                          ["identifier.kind=exact", "probe.amplitude=0"])
    return build(from_dict(raw)).loop


def states(loop, x, critic_weights, actor_weights):
    """A batch of flat states (B, D) packed through the loop's layout."""
    B, N = x.shape[:2]
    M = loop.n_basis
    w = lambda v: torch.as_tensor(v).expand(B, N, M).clone()  # noqa: E731
    gain = 5000.0 * torch.eye(M).expand(B, N, M, M).clone()
    return loop.layout.pack({"x": x, "critic_weights": w(critic_weights),
                             "actor_weights": w(actor_weights), "critic_gain": gain,
                             "cost": torch.zeros(B, N)})


@pytest.fixture
def loop():
    return single_agent_loop()


@pytest.fixture
def x():
    return 4 * torch.rand(400, 1, 2) - 2  # states in [-2, 2]^2


def test_bellman_error_vanishes_at_optimum(loop, x):
    ev = loop.evaluate(torch.rand(x.shape[0]) * 40, states(loop, x, W_STAR, W_STAR))
    # r and Wc' omega are O(10) and cancel; float64 rounding of a handful of terms is ~1e-14.
    assert ev.bellman_error.abs().max() < 1e-10
    x1, x2 = x[:, 0, 0], x[:, 0, 1]
    u_star = -(torch.cos(2 * x1) + 2) * x2
    # u = -1/2 g' dsigma' W: a few products of O(1) numbers.
    torch.testing.assert_close(ev.policy[:, 0, 0], u_star, rtol=0, atol=1e-12)
    # With the probe at amplitude 0 the applied input is the policy itself.
    torch.testing.assert_close(ev.applied_input, ev.policy, rtol=0, atol=0)
    # The agent is pinned with a_10 = 1 and no neighbours: e = x.
    torch.testing.assert_close(ev.error, x, rtol=0, atol=0)
    # Exact identifier: Fhat is f(x) + g(x) u* of SPEC section 5, written out by hand; products
    # and sums of O(10) numbers, the same operations in another order: a few ulps.
    torch.testing.assert_close(ev.derivative_estimate[:, 0], hand_closed_loop(x1, x2, u_star),
                               rtol=0, atol=1e-12)
    # and the Bellman error of the hand formula vanishes too, so delta = 0 above is not an
    # artefact of the loop's own arithmetic.
    assert hand_bellman_error(x1, x2, u_star, W_STAR)[0].abs().max() < 1e-10


@pytest.mark.parametrize("critic_weights", [[0.6, 1.0, 0.0], [0.5, 0.9, 0.0], [0.5, 1.0, 0.05]])
def test_perturbed_critic_gives_nonzero_bellman_error(loop, x, critic_weights):
    ev = loop.evaluate(torch.zeros(x.shape[0]), states(loop, x, critic_weights, W_STAR))
    delta = ev.bellman_error[:, 0]
    # The loop's delta against r + Wc' omega computed by hand from SPEC 5 (u = u*, as Wa = W*):
    # r and Wc' omega are O(10) and cancel to O(1); rounding ~1e-14.
    x1, x2 = x[:, 0, 0], x[:, 0, 1]
    hand, omega = hand_bellman_error(x1, x2, hand_u_star(x1, x2), critic_weights)
    torch.testing.assert_close(delta, hand, rtol=0, atol=1e-10)
    torch.testing.assert_close(ev.regressor[:, 0], omega, rtol=0, atol=1e-12)
    # It vanishes only on a measure-zero set of states.
    assert delta.abs().max() > 1e-2
    assert (delta.abs() > 1e-8).float().mean() > 0.95
    # The critic's update decreases delta^2 at every state: with x held, d delta / dt =
    # omega' Wc' = -eta_c omega' gamma omega delta / (1 + nu omega' gamma omega), of sign -delta.
    # (A flipped sign or a missing delta in the critic's law makes this fail.)
    rate = (omega * ev.derivatives["critic_weights"][:, 0]).sum(-1) * delta
    moving = delta.abs() > 1e-6
    assert torch.all(rate[moving] < 0)


def test_perturbed_critic_bellman_error_at_chosen_states(loop):
    """delta at two states worked out by hand, for Wc = W* + 0.1 on one weight at a time.

    x = (1, 0): u* = 0, F = f(1, 0) = (-1, -0.5), omega = (2 x1 F1, 2 x2 F2, x2 F1 + x1 F2)
    = (-2, 0, -0.5), r = 1, and W*' omega = -1: delta = (Wc - W*)' omega.
    x = (0, 1): c = 3, f = (1, 4), u* = -3, F = (1, -5), omega = (0, -10, 1), r = 1 + 9 = 10,
    W*' omega = -10.
    """
    x = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])
    expected = {(0.6, 1.0, 0.0): [-0.2, 0.0], (0.5, 1.1, 0.0): [0.0, -1.0],
                (0.5, 1.0, 0.1): [-0.05, 0.1]}
    for wc, delta in expected.items():
        ev = loop.evaluate(torch.zeros(2), states(loop, x, list(wc), W_STAR))
        # O(10) terms cancelling: rounding of a few ulps.
        torch.testing.assert_close(ev.bellman_error[:, 0], torch.tensor(delta), rtol=0, atol=1e-13)


def test_perturbed_actor_gives_hamiltonian_gap(loop, x):
    """With Wc = W* and another actor, delta = H(u) - H(u*) = R (u - u*)^2 > 0 (H is quadratic in u)."""
    wa = [0.7, 0.8, 0.3]
    ev = loop.evaluate(torch.zeros(x.shape[0]), states(loop, x, W_STAR, wa))
    x1, x2 = x[:, 0, 0], x[:, 0, 1]
    u_star = -(torch.cos(2 * x1) + 2) * x2
    gap = (ev.policy[:, 0, 0] - u_star) ** 2
    assert gap.max() > 1e-1
    # Same cancellation as in the optimum test.
    torch.testing.assert_close(ev.bellman_error[:, 0], gap, rtol=0, atol=1e-10)


def test_agent_two_of_the_five_agent_network_is_the_benchmark():
    """docs/method.md#known-answers: agent 2 (pinned, no neighbours) has W* = [0.5, 1, 0] inside the network."""
    agents = {1: {"x0": [0, 0], "Q_neighbours": {3: 0.5}, "basis": {"cross_terms": False}},
              2: {"x0": [0, 0], "basis": {"cross_terms": False},
                  "critic": {"initial_weights": W_STAR}, "actor": {"initial_weights": W_STAR}},
              3: {"x0": [0, 0], "Q_neighbours": {1: 0.5}},
              4: {"x0": [0, 0], "Q_neighbours": {1: 0.1}},
              5: {"x0": [0, 0], "Q_neighbours": {2: 0.1}}}
    cfg = rk4_config({"graph": {"adjacency": FIVE_AGENT_ADJACENCY.tolist(),
                               "pinning": FIVE_AGENT_PINNING.tolist()},
                     "identifier": {"kind": "exact"}, "probe": {"amplitude": 0.0},
                     "agents": agents})
    ex = build(cfg)
    loop = ex.loop
    B = 300
    y = ex.initial_state.expand(B, -1).clone()
    parts = loop.layout.unpack(y)
    parts["x"] = 4 * torch.rand(B, 5, 2) - 2
    # The other agents keep their initial weights (all 1): their policies differ from agent 2's,
    # which must not matter to agent 2.
    ev = loop.evaluate(torch.zeros(B), loop.layout.pack(parts))
    assert ev.bellman_error[:, 1].abs().max() < 1e-10  # as in the single-agent test
    x1, x2 = parts["x"][:, 1, 0], parts["x"][:, 1, 1]
    torch.testing.assert_close(ev.policy[:, 1, 0], -(torch.cos(2 * x1) + 2) * x2, rtol=0, atol=1e-12)
    # The other agents are not at their optimum: their Bellman errors are far from zero.
    assert ev.bellman_error[:, [0, 2, 3, 4]].abs().max() > 1e-1


def test_optimal_value_helper_solves_the_hjb_equation():
    """PaperAgent.optimal_value is V*: its HJB residual with SPEC 5's f and g (written out here),
    V_x' f - 1/4 V_x' g g' V_x + x'x (Q = I, R = 1), vanishes; a wrong V* does not."""
    from aci.dynamics import PaperAgent

    x = (4 * torch.rand(200, 2) - 2).requires_grad_(True)
    (grad,) = torch.autograd.grad(PaperAgent.optimal_value(x).sum(), x)
    x1, x2 = x.detach().unbind(-1)
    gV = hand_gain(x1) * grad[:, 1]  # g' V_x
    residual = (grad * hand_drift(x1, x2)).sum(-1) - 0.25 * gV**2 + x1**2 + x2**2
    # Terms of O(100) on [-2, 2]^2 cancelling: rounding ~1e-13.
    assert residual.abs().max() < 1e-11
    # The known values at two points: V*(1, 2) = 0.5 + 4, V*(-2, 0.5) = 2 + 0.25.
    torch.testing.assert_close(PaperAgent.optimal_value(torch.tensor([[1.0, 2.0], [-2.0, 0.5]])),
                               torch.tensor([4.5, 2.25]), rtol=0, atol=0)
    # and the residual can fail: V = x1^2 + x2^2 leaves one of order 1.
    x = x.detach().requires_grad_(True)
    (wrong,) = torch.autograd.grad((x**2).sum(), x)
    gV = hand_gain(x1) * wrong[:, 1]
    assert ((wrong * hand_drift(x1, x2)).sum(-1) - 0.25 * gV**2 + x1**2 + x2**2).abs().max() > 0.5
