"""Known answer of docs/method.md#known-answers: at W* with the exact drift the Bellman error vanishes."""

from __future__ import annotations

import pytest
import torch
from conftest import FIVE_AGENT_ADJACENCY, FIVE_AGENT_PINNING, ROOT

from aci.config import apply_overrides, from_dict, load_raw
from aci.experiment import build

W_STAR = [0.5, 1.0, 0.0]  # V* = 0.5 x1^2 + x2^2 in the basis [e1^2, e2^2, e1 e2]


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
    # Exact identifier: Fhat is the true closed-loop derivative under u.
    torch.testing.assert_close(ev.derivative_estimate, ev.derivatives["x"], rtol=0, atol=1e-13)


@pytest.mark.parametrize("critic_weights", [[0.6, 1.0, 0.0], [0.5, 0.9, 0.0], [0.5, 1.0, 0.05]])
def test_perturbed_critic_gives_nonzero_bellman_error(loop, x, critic_weights):
    ev = loop.evaluate(torch.zeros(x.shape[0]), states(loop, x, critic_weights, W_STAR))
    delta = ev.bellman_error[:, 0]
    # delta = (Wc - W*)' omega; it vanishes only on a measure-zero set of states.
    assert delta.abs().max() > 1e-2
    assert (delta.abs() > 1e-8).float().mean() > 0.95
    omega = ev.regressor[:, 0]
    expected = ((torch.as_tensor(critic_weights) - torch.as_tensor(W_STAR)) * omega).sum(-1)
    # Same cancellation as above, so the same rounding bound.
    torch.testing.assert_close(delta, expected, rtol=0, atol=1e-10)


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
    cfg = from_dict({"graph": {"adjacency": FIVE_AGENT_ADJACENCY.tolist(),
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


def test_optimal_value_helper_matches_weights():
    from aci.dynamics import PaperAgent

    x = torch.randn(20, 2)
    sigma = torch.stack([x[:, 0] ** 2, x[:, 1] ** 2, x[:, 0] * x[:, 1]], dim=-1)
    # Same polynomial two ways.
    torch.testing.assert_close(PaperAgent.optimal_value(x), sigma @ torch.tensor(W_STAR),
                               rtol=0, atol=1e-14)
