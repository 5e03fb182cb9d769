"""The critic support ``S_i`` (docs/method.md#critic-support): ``basis.support`` = neighbourhood,
extended or a number of hops.

Known answers: the supports of a chain and of the six-agent graph listed by hand; the default
support reproduces the neighbourhood's tables and runs bitwise; a quadratic critic over the
extended support with ``Wa' sigma(E_i) = e' P e`` has the greedy policy ``u_i = -R_i^-1 ghat_i'
P e`` with ``ghat_i = M[:, block i] g(x_i)`` (docs/method.md#any-graph), equal to autograd's
``-1/2 R^-1 g' dV/dx_i``; ``omega_i`` is ``d sigma_i / dt`` along the closed loop (central
differences); ``r_i`` weighs only ``{i} | N_i``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import ROOT

from aci.config import ConfigError, from_dict, load_config
from aci.experiment import build
from aci.graph import Graph, GraphError
from aci.oracle import weights_from_value_matrix
from aci.solver import run_simulation

SIX = str(ROOT / "configs" / "six_agents_extended.yaml")
SEVEN = str(ROOT / "configs" / "seven_agents.yaml")
# 0-based: N_1 = {}, N_2 = {1}, N_3 = {2}, N_4 = {3, 5}, N_5 = {4}, N_6 = {5} (paper numbering).
SIX_ADJACENCY = [[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0],
                 [0, 0, 1, 0, 1, 0], [0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0]]
SIX_PINNING = [1, 0, 0, 0, 0, 0]
CHAIN = ([[0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0]],
         [1, 0, 0, 0, 0])


def test_supports_of_a_chain_and_of_the_six_agent_graph():
    chain = Graph(*CHAIN, supports="extended")
    assert [chain.support(i) for i in range(5)] == [[0], [0, 1], [0, 1, 2], [0, 1, 2, 3],
                                                    [0, 1, 2, 3, 4]]
    two = Graph(*CHAIN, supports=2)
    assert [two.support(i) for i in range(5)] == [[0], [0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4]]
    six = Graph(SIX_ADJACENCY, SIX_PINNING, supports="extended")
    # 4 and 5 hear each other: both see 1..5 upstream; 6 sees everyone.
    assert [six.support(i) for i in range(6)] == [[0], [0, 1], [0, 1, 2], [0, 1, 2, 3, 4],
                                                  [0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 5]]
    six2 = Graph(SIX_ADJACENCY, SIX_PINNING, supports=2)
    assert [six2.support(i) for i in range(6)] == [[0], [0, 1], [0, 1, 2], [1, 2, 3, 4],
                                                   [2, 3, 4], [3, 4, 5]]
    for g in (chain, two, six, six2):  # hops 2 is what two_hop lets an agent hear
        assert all(set(g.upstream(i, 2)) == set(g.two_hop(i)) for i in range(g.n_agents))
        assert all(g.upstream(i, 1) == g.neighbourhood(i) for i in range(g.n_agents))
    # The padded tables follow the support: agent 4's slots 1..5, L_sigma's -a_ji at 5's slot
    # (5 hears 4) and 0 at 1..3 (nobody there hears 4).
    np.testing.assert_array_equal(six.neighbourhood_index[3], [0, 1, 2, 3, 4, 6])
    np.testing.assert_array_equal(six.policy_coefficients[3], [0, 0, 0, 2, -1, 0])
    np.testing.assert_array_equal(six.policy_coefficients[4], [0, 0, 0, -1, 1, 0])
    assert six.self_slot.tolist() == [0, 1, 2, 3, 4, 5]


def test_the_default_support_is_the_neighbourhood_table_for_table(rng):
    graphs = [CHAIN, (SIX_ADJACENCY, SIX_PINNING)]
    cfg = load_config(SEVEN)
    graphs.append((cfg.graph.adjacency, cfg.graph.pinning))
    for A, a0 in graphs:
        default, hood, one = Graph(A, a0), Graph(A, a0, supports="neighbourhood"), Graph(A, a0, supports=1)
        for g in (hood, one):
            for name in ("neighbourhood_index", "neighbourhood_sizes", "self_slot",
                         "policy_coefficients"):
                np.testing.assert_array_equal(getattr(g, name), getattr(default, name))
        assert [default.support(i) for i in range(default.n_agents)] == \
            [sorted({i, *default.in_neighbours(i)}) for i in range(default.n_agents)]


def test_invalid_supports_are_rejected_naming_the_agent():
    with pytest.raises(GraphError, match="number of hops >= 1"):
        Graph(*CHAIN, supports=0)
    with pytest.raises(GraphError, match="one support per agent"):
        Graph(*CHAIN, supports=["extended"] * 4)
    for bad in ("wide", 0, True, 1.5):
        with pytest.raises(ConfigError, match=r"agents\.3\.basis\.support: expected neighbourhood, "
                                              r"extended or a number of hops"):
            load_config(SIX, [f"agents.3.basis.support={bad}"])


def test_fixed_points_must_cover_the_supports_features():
    # Agent 6's extended quadratic basis: 6 blocks of 2, 78 monomials; the neighbourhood basis
    # needs at most 21 (agent 4).
    cfg = load_config(SIX)
    assert build(dataclasses.replace(cfg, scenarios=dataclasses.replace(cfg.scenarios, count=1))
                 ).loop.critic.basis.n_basis_per_agent == [3, 10, 21, 55, 55, 78]
    with pytest.raises(ConfigError, match="agent 6, which has 78 features"):
        load_config(SIX, ["extrapolation.points=fixed", "extrapolation.n_points=77"])
    load_config(SIX, ["extrapolation.points=fixed", "extrapolation.n_points=78"])
    load_config(SIX, ["extrapolation.points=fixed", "extrapolation.n_points=21",
                      "agent_defaults.basis.support=neighbourhood"])


def short_run(overrides):
    cfg = load_config(SEVEN, ["solver.compile=false", *overrides])
    ex = build(cfg)
    s = cfg.solver
    return run_simulation(ex.loop, ex.initial_state, duration=0.02, method=s.method,
                          step_size=s.step_size, record_every=s.record_every).states


def test_a_run_with_the_neighbourhood_spelled_out_is_bitwise_the_default():
    # seven_agents.yaml: a cycle (4 <-> 5), three-agent neighbourhoods, a probe and the DNN.
    # (The default is ``neighbourhood``; 1 hop reaches the same sets through Graph.upstream.)
    default = short_run([])
    assert torch.equal(short_run(["agent_defaults.basis.support=1"]), default)
    # ... and a wider support is a different run (the test can fail).
    assert not torch.equal(short_run(["agents.4.basis.support=extended"]), default)


def six_agent_loop(support="extended"):
    """The six-agent network without extrapolation or probe, exact identifier: ``Fhat = x'``."""
    cfg = load_config(SIX, ["extrapolation.enabled=false", "scenarios.count=1",
                            f"agent_defaults.basis.support={support}"])
    return cfg, build(cfg)


def ring_loop():
    """A pinned ring 1 -> 2 -> 3 -> 4 -> 1 (weights 1, 2, 0.5, 1.5), extended supports: everyone
    for everyone. Agent 2 hears 1 but is not in N_1 = {4}: ``L_sigma_1`` needs its ``-a_21``."""
    A = [[0, 0, 0, 1.5], [1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 0.5, 0]]
    raw = {"graph": {"adjacency": A, "pinning": [1, 0, 0, 0]}, "dynamics": {"kind": "paper"},
           "identifier": {"kind": "exact"}, "probe": {"amplitude": 0.0},
           "agent_defaults": {"basis": {"support": "extended"}, "R": 0.7},
           "agents": {1: {"x0": [1, 1], "Q_neighbours": {4: 0.5}}, 2: {"x0": [1, -1]},
                      3: {"x0": [-1, 1]}, 4: {"x0": [0.5, 1]}}}
    cfg = from_dict(raw)
    return cfg, build(cfg)


@pytest.mark.parametrize("network", [six_agent_loop, ring_loop])
def test_the_extended_policy_is_the_greedy_policy_of_e_P_e(rng, network):
    cfg, ex = network()
    loop, graph = ex.loop, ex.graph
    N, n = graph.n_agents, loop.n_states
    Upsilon = torch.as_tensor(np.kron(graph.pinned_laplacian, np.eye(n)))
    x = torch.as_tensor(rng.uniform(-1.5, 1.5, (1, N, n)))
    weights = torch.zeros(1, N, loop.n_basis)
    P_full = []
    for i in range(N):
        S = graph.support(i)
        root = rng.standard_normal((len(S) * n,) * 2)
        P_i = root @ root.T / len(S)  # a hand-built value matrix over E_i
        w = weights_from_value_matrix(P_i, len(S), n)
        weights[0, i, : len(w)] = torch.as_tensor(w)
        idx = np.concatenate([np.arange(k * n, (k + 1) * n) for k in S])
        full = np.zeros((N * n, N * n))
        full[np.ix_(idx, idx)] = P_i
        P_full.append(torch.as_tensor(full))
    e = loop.ops.upsilon(x)
    *_, u = loop.policy_terms(e, x, weights)
    g = loop.dynamics.input_gain(x)[0]  # (N, n, m)
    R_inv = loop.input_weights_inv
    for i in range(N):
        ghat = Upsilon[:, i * n:(i + 1) * n] @ g[i]  # M[:, block i] g(x_i), (N n, m)
        closed_form = -R_inv[i] @ ghat.T @ P_full[i] @ e.reshape(-1)
        # autograd: u_i = -1/2 R^-1 g' dV_i/dx_i with V_i(x) = e(x)' P_i e(x)
        xi = x.reshape(-1).clone().requires_grad_(True)
        ex_ = Upsilon @ xi
        (grad,) = torch.autograd.grad(ex_ @ P_full[i] @ ex_, xi)
        by_autograd = -0.5 * R_inv[i] @ g[i].T @ grad[i * n:(i + 1) * n]
        # Both are sums of a few products of O(1) numbers: 1e-12 is rounding.
        torch.testing.assert_close(u[0, i], closed_form, rtol=0, atol=1e-12)
        torch.testing.assert_close(u[0, i], by_autograd, rtol=0, atol=1e-12)
    assert all(len(graph.support(i)) > len(graph.neighbourhood(i)) for i in range(2, N))


@pytest.mark.parametrize("support", ["extended", 2])
def test_omega_is_the_time_derivative_of_the_features_along_the_loop(rng, support):
    _, ex = six_agent_loop(support)
    loop = ex.loop
    parts = loop.layout.unpack(ex.initial_state)
    parts["x"] = torch.as_tensor(rng.uniform(-1.0, 1.0, parts["x"].shape))
    parts["actor_weights"] = parts["actor_weights"] \
        + 0.1 * torch.as_tensor(rng.standard_normal(parts["actor_weights"].shape)) * loop.critic.mask
    t = torch.tensor(0.0)
    ev = loop.evaluate_parts(t, parts)
    xdot = ev.derivatives["x"]
    torch.testing.assert_close(ev.derivative_estimate, xdot, rtol=0, atol=0)  # exact, no probe

    def features(x):
        return loop.critic.basis(loop.ops.gather_neighbourhood(loop.ops.upsilon(x)))[0]

    h = 1e-5  # central differences of quadratics in x along a line: exact up to rounding,
    # sigma ~ 10 so rounding/h ~ 1e-15 * 10 / 1e-5 = 1e-9
    fd = (features(parts["x"] + h * xdot) - features(parts["x"] - h * xdot)) / (2 * h)
    torch.testing.assert_close(ev.regressor, fd, rtol=0, atol=1e-7)
    assert ev.regressor.abs().max() > 1.0


def test_the_cost_weighs_only_the_neighbourhood(rng):
    cfg, ex = six_agent_loop()
    loop, graph = ex.loop, ex.graph
    x = torch.as_tensor(rng.uniform(-1.0, 1.0, (1, 6, 2)))
    e = loop.ops.upsilon(x)[0]
    E, *_, u = loop.policy_terms(loop.ops.upsilon(x), x, loop.layout.unpack(ex.initial_state)["actor_weights"])
    r = loop.running_cost(E, u)[0]
    for i, agent in enumerate(cfg.agents):
        expected = float(e[i] @ e[i]) * agent.Q + float(u[0, i] @ u[0, i]) * agent.R
        for j, q in agent.Q_neighbours.items():
            expected += graph.adjacency[i, j - 1] * q * float(e[j - 1] @ e[j - 1])
        torch.testing.assert_close(r[i], torch.tensor(expected), rtol=1e-14, atol=0)


def _chain_or_tree(kind, n, rng):
    A = np.zeros((n, n))
    for i in range(1, n):
        parent = i - 1 if kind == "chain" else int(rng.integers(0, i))
        A[i, parent] = float(rng.uniform(0.5, 1.5))
    if kind == "tree":  # one cycle between unpinned agents: 3 hears its descendant 4 (0-based)
        A[3, 4] = 1.0 if A[4, 3] > 0 else 0.0
    pin = np.zeros(n)
    pin[0] = 1.0
    return A, pin


@pytest.mark.parametrize("kind, n, seed, support", [("chain", 8, 0, 2), ("tree", 8, 1, 2),
                                                    ("chain", 6, 2, "extended"),
                                                    ("tree", 7, 3, "extended")])
def test_the_information_each_agent_needs(kind, n, seed, support):
    """docs/method.md#critic-support's information structure, by autograd. With S_i = H_h(i)
    (h hops upstream; the extended support U_i is closed: H_h = U_i for every h):
    on the trajectory u_i needs x over H_{h+1}(i), and the learning rates e over S_i and Fhat
    over H_{h+1}(i); at the extrapolation points (evaluation update) the critic needs x over
    H_{2h+2}(i) and the identifiers' and actors' weights over H_{h+1}(i)."""
    rng = np.random.default_rng(seed)
    A, pin = _chain_or_tree(kind, n, rng)
    agents = {i + 1: {"x0": rng.uniform(-1, 1, 2).tolist(),
                      "Q_neighbours": {int(j) + 1: 0.3 for j in np.flatnonzero(A[i])}}
              for i in range(n)}
    cfg = from_dict({"graph": {"adjacency": A.tolist(), "pinning": pin.tolist()}, "seed": seed,
                     "solver": {"method": "split_rk4"}, "probe": {"amplitude": 0.0},
                     "extrapolation": {"enabled": True, "update": "evaluation", "n_points": 4},
                     "agent_defaults": {"basis": {"support": support}}, "agents": agents})
    ex = build(cfg)
    loop, g = ex.loop, ex.graph
    parts = loop.layout.unpack(ex.initial_state)
    mask = loop.critic.mask
    parts["critic_weights"] = (torch.rand(parts["critic_weights"].shape) + 0.1) * mask
    parts["actor_weights"] = (torch.rand(parts["actor_weights"].shape) + 0.1) * mask
    mix = torch.rand(loop.n_basis) + 0.5  # one random combination of each agent's outputs

    def per_agent(J):  # (N, 1, N, ...) -> (N_i, N_j) dependence
        return J[:, 0].abs().flatten(2).sum(-1)

    names = ("x", "identifier_W", "identifier_V", "actor_weights")

    def critic_at_points(*values):
        p = {**parts, **dict(zip(names, values, strict=True))}
        return (loop.evaluate_at_points(p) * mix).sum(-1)[0]  # (N,)

    J = torch.autograd.functional.jacobian(critic_at_points, tuple(parts[k] for k in names))
    dep = {k: per_agent(j) for k, j in zip(names, J, strict=True)}

    def rates(e, F_hat):
        E, _, jac, L_sigma, gx, u = loop.policy_terms(e, parts["x"], parts["actor_weights"])
        omega, r, delta = loop.bellman_terms(E, jac, u, F_hat, parts["critic_weights"])
        return (omega * mix).sum(-1)[0] + r[0] + delta[0]

    Je, JF = torch.autograd.functional.jacobian(rates, (loop.ops.upsilon(parts["x"]),
                                                        torch.randn_like(parts["x"])))

    def policy(x):
        return loop.policy_terms(loop.ops.upsilon(x), x, parts["actor_weights"])[-1].sum(-1)[0]

    Ju = per_agent(torch.autograd.functional.jacobian(policy, parts["x"]))
    wide = False
    for i in range(n):
        S = g.support(i)
        h1 = g.upstream(i) if support == "extended" else g.upstream(i, support + 1)
        h2 = g.upstream(i) if support == "extended" else g.upstream(i, 2 * support + 2)
        out = lambda allowed: [j for j in range(n) if j not in allowed]  # noqa: E731
        assert torch.all(Ju[i, out(h1)] == 0) and Ju[i, h1].sum() > 0, i
        assert torch.all(per_agent(Je)[i, out(S)] == 0), i
        assert torch.all(per_agent(JF)[i, out(h1)] == 0) and per_agent(JF)[i].sum() > 0, i
        assert torch.all(dep["x"][i, out(h2)] == 0) and dep["x"][i, h2].sum() > 0, i
        for name in names[1:]:
            assert torch.all(dep[name][i, out(h1)] == 0), (name, i)
        wide |= len(h2) < n or len(h1) < len(h2)
    assert wide  # deep enough that some agent has a non-empty outside set


def test_the_check_warns_when_points_do_not_outnumber_the_features(capsys):
    from aci.check import main as check_main

    for points, warned in (("78", True), ("79", False)):
        code = check_main([SIX, "--set", f"extrapolation.n_points={points}", "--set", "solver.duration=1"])
        text = capsys.readouterr().out
        assert code == 0  # the cooperative start is locally admissible (largest real part -0.86)
        assert ("does not exceed agent 6's 78 critic features" in text) is warned, text[-600:]
    assert "support (extended) [1, 2, 3, 4, 5, 6] (E_6 in this order)" in text


def _extended_random_config(n_agents: int = 10, basis=None):
    from aci.random_graphs import network_dict, random_graph

    A, pinning = random_graph(n_agents, seed=3, pinned=1, max_in_degree=3, cycles=True)
    d = network_dict(A, pinning, seed=3)
    d["agent_defaults"]["basis"] = {**(basis or d["agent_defaults"]["basis"]), "support": "extended"}
    d["identifier"] = {"kind": "exact"}
    d["probe"] = {"amplitude": 0.0}
    d["solver"] = {"method": "rk4_fused", "step_size": 1e-3, "startup_duration": 0.0, "compile": False}
    d["extrapolation"] = {"enabled": True, "n_points": 8, "update": "evaluation"}
    return from_dict(d)


@pytest.mark.parametrize("which", ["six_agents_extended", "random_10", "random_8_mlp"])
def test_directional_derivatives_equal_the_full_jacobian_path(which):
    """With a wider support the loop takes ``L_sigma`` (n directions) and ``omega`` (one) by
    forward-mode directional derivatives instead of contracting the full jacobian (K n
    directions); on the trajectory, at the extrapolation points and in the least-squares critic
    both paths agree to 1e-12 relative (float64: the same products, summed in another order).
    For the quadratic basis they agree bitwise (each derivative has at most two non-zero terms);
    for an MLP basis they do not, and still agree to 1e-12."""
    if which == "six_agents_extended":
        cfg = load_config(SIX, ["solver.compile=false", "scenarios.count=2"])
    elif which == "random_10":
        cfg = _extended_random_config()
    else:
        cfg = _extended_random_config(8, {"kind": "mlp", "hidden": [12]})
    ex = build(cfg)
    loop = ex.loop
    assert loop.directional and max(len(ex.graph.support(i)) for i in range(loop.n_agents)) >= 5
    gen = torch.Generator().manual_seed(0)
    y = ex.initial_state.clone()
    parts = loop.layout.unpack(y)
    parts["x"] = parts["x"] + torch.randn(parts["x"].shape, generator=gen, dtype=y.dtype)
    mask = loop.critic.mask
    for name in ("critic_weights", "actor_weights"):
        parts[name] = (torch.rand(parts[name].shape, generator=gen, dtype=y.dtype) + 0.1) * mask
    y = loop.layout.pack(parts)
    t = torch.tensor(0.3, dtype=y.dtype)

    def everything():
        ev = loop.evaluate(t, y)
        pts = loop.point_terms(loop.layout.unpack(y))
        return {"rates": loop(t, y), "L_sigma": ev.policy_jacobian, "omega": ev.regressor,
                "delta": ev.bellman_error, "points_omega": pts.regressor,
                "points_L_sigma": pts.policy_jacobian, "points_delta": pts.bellman_error,
                "least_squares": loop.evaluate_at_points(loop.layout.unpack(y))}

    new = everything()
    loop.directional = False
    old = everything()
    if which == "random_8_mlp":
        # the least squares of 8 points for 12 features (ridge 1e-10) amplifies rounding by its
        # condition number: compared above, on what enters it
        del new["least_squares"], old["least_squares"]
    for key, value in old.items():
        scale = value.abs().max()
        assert scale > 0, key
        err = (new[key] - value).abs().max() / scale
        assert err <= 1e-12, (key, float(err))
    if which == "random_8_mlp":
        assert not all(torch.equal(new[k], old[k]) for k in old)  # two paths, not one
