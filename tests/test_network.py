"""The networked controller: conventions of docs/method.md#numerics and two-hop locality by autograd."""

import numpy as np
import pytest
import torch
from conftest import rk4_config

from aci.config import load_config
from aci.experiment import build


def _linearised_eigenvalues(overrides):
    cfg = load_config("configs/five_agents.yaml",
                      ["solver.compile=false", "probe.amplitude=0", *overrides])
    ex = build(cfg)
    loop, y0 = ex.loop, ex.initial_state
    sl = loop.layout.slices["x"]

    def xdot(x):
        y = y0.clone()
        y[:, sl] = x
        return loop(torch.tensor(0.0), y)[:, sl]

    J = torch.autograd.functional.jacobian(xdot, torch.zeros(1, 10))[0, :, 0, :]
    return np.linalg.eigvals(J.numpy())


def test_paper_initial_weights_are_not_admissible():
    """docs/method.md#numerics: with all Wa = 1 the linearised loop has an eigenvalue at +3.1."""
    ones = [f"agents.{i}.{part}.initial_weights=1.0" for i in range(1, 6)
            for part in ("critic", "actor")]
    ev = _linearised_eigenvalues(ones)
    # docs/method.md#numerics quotes +3.1 (two digits); the convention errors it guards against move it by > 1.
    assert abs(ev.real.max() - 3.1) < 0.05


def test_configured_initial_weights_are_admissible():
    """docs/method.md#numerics: own block at the single-agent W*, the rest 0: max real part -0.47."""
    ev = _linearised_eigenvalues([])
    assert abs(ev.real.max() - (-0.47)) < 0.01


def _random_graph(rng, n):
    """A random digraph with in-degree <= 2 in which every agent is reachable from the leader."""
    order = rng.permutation(n)
    A = np.zeros((n, n))
    pin = np.zeros(n)
    pin[order[0]] = 1.0
    for pos in range(1, n):
        i = order[pos]
        A[i, order[rng.integers(0, pos)]] = rng.uniform(0.5, 2.0)  # a spanning tree
    for i in range(n):
        if rng.random() < 0.5:
            j = rng.integers(0, n)
            if j != i and (A[i] > 0).sum() < 2:
                A[i, j] = rng.uniform(0.5, 2.0)
        if rng.random() < 0.3:
            pin[i] = rng.uniform(0.5, 1.5)
    return A, pin


def _random_experiment(seed, n=7):
    rng = np.random.default_rng(seed)
    A, pin = _random_graph(rng, n)
    agents = {i + 1: {"x0": rng.uniform(-2, 2, 2).tolist(),
                      "Q_neighbours": {int(j) + 1: 0.3 for j in np.flatnonzero(A[i])},
                      "critic": {"initial_weights": float(rng.uniform(0.2, 1.0))},
                      "actor": {"initial_weights": float(rng.uniform(0.2, 1.0))}}
              for i in range(n)}
    cfg = rk4_config({"graph": {"adjacency": A.tolist(), "pinning": pin.tolist()},
                     "seed": seed, "agents": agents})
    ex = build(cfg)
    # random, distinct weights so that no derivative vanishes by symmetry
    lay = ex.loop.layout
    parts = lay.unpack(ex.initial_state)
    mask = ex.loop.critic.mask
    parts["critic_weights"] = torch.rand(parts["critic_weights"].shape) * mask
    parts["actor_weights"] = torch.rand(parts["actor_weights"].shape) * mask
    return ex, lay.pack(parts)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_policy_uses_only_two_hop_states(seed):
    """d u_i / d x_k = 0 outside i's two-hop in-neighbourhood, and nonzero for some inside."""
    ex, y = _random_experiment(seed)
    loop, g = ex.loop, ex.graph
    parts = loop.layout.unpack(y)

    def policy(x):
        e = loop.ops.upsilon(x)
        return loop.policy_terms(e, x, parts["actor_weights"])[-1]

    J = torch.autograd.functional.jacobian(policy, parts["x"])  # (1, N, m, 1, N, n)
    dep = J[0, :, :, 0].abs().sum(dim=(1, 3))  # (N_i, N_k)
    for i in range(g.n_agents):
        allowed = set(g.two_hop(i))
        outside = [k for k in range(g.n_agents) if k not in allowed]
        assert torch.all(dep[i, outside] == 0), (i, outside)
        assert dep[i, sorted(allowed)].sum() > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_learning_rates_use_only_two_hop_information(seed):
    """With every e and Fhat an input, agent i's Wc', gamma', Wa' ignore agents beyond two hops."""
    ex, y = _random_experiment(seed)
    loop, g = ex.loop, ex.graph
    parts = loop.layout.unpack(y)
    x = parts["x"]
    N = g.n_agents
    e0 = loop.ops.upsilon(x)
    F0 = torch.randn_like(x)

    def rates(e, F_hat):
        E, sigma, jac, L_sigma, gx, u = loop.policy_terms(e, x, parts["actor_weights"])
        _, _, _, w_dot, gain_dot, actor_dot = loop.learning_rates(E, jac, L_sigma, gx, u, F_hat,
                                                                  parts)
        return torch.cat([w_dot.flatten(2), gain_dot.flatten(2), actor_dot.flatten(2)], dim=2)

    Je, JF = torch.autograd.functional.jacobian(rates, (e0, F0))  # (1, N, P, 1, N, n)
    dep = (Je[0, :, :, 0].abs().sum(dim=(1, 3)) + JF[0, :, :, 0].abs().sum(dim=(1, 3)))
    dep_e = Je[0, :, :, 0].abs().sum(dim=(1, 3))
    for i in range(N):
        allowed = set(g.two_hop(i))
        outside = [k for k in range(N) if k not in allowed]
        assert torch.all(dep[i, outside] == 0), (i, outside)
        # e enters only through E_i: one hop
        one_hop = set(g.neighbourhood(i))
        assert torch.all(dep_e[i, [k for k in range(N) if k not in one_hop]] == 0)
        assert dep[i, sorted(allowed)].sum() > 0
    # The graphs are deep enough that some agent has a non-empty outside set.
    assert any(len(g.two_hop(i)) < N for i in range(N))
