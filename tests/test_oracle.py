"""The Lyapunov/Riccati oracle for linear agents (SPEC 7, 10) against independent constructions."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch
from conftest import rk4_config

from aci.basis import QuadraticBasis
from aci.experiment import build
from aci.gauge import FrozenNetwork
from aci.oracle import (
    LinearNetwork,
    best_response,
    detectable,
    known_answer_weights,
    learnt_cost_matrices,
    stabilisable,
    weights_from_value_matrix,
)

A_STABLE = [[0.0, 1.0], [-1.0, -0.5]]
B_MATRIX = [[0.0], [1.0]]
CHAIN = ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [1, 0, 0])
CYCLE = ([[0, 0, 1], [1, 0, 0], [0, 1, 0]], [1, 0, 0])  # 1 hears 3, 2 hears 1, 3 hears 2


def linear_config(adjacency, pinning, A=A_STABLE, *, q_neighbour=0.5):
    N = len(pinning)
    agents = {}
    for i in range(N):
        nbrs = [j + 1 for j in range(N) if adjacency[i][j]]
        agents[i + 1] = {"x0": [1.0 - 0.5 * i, (-1.0) ** i], "Q": 1.0, "R": 1.0 + 0.5 * i,
                         "Q_neighbours": {j: q_neighbour for j in nbrs}}
    return rk4_config({
        "graph": {"adjacency": adjacency, "pinning": pinning},
        "dynamics": {"kind": "linear", "A": A, "B": B_MATRIX},
        "identifier": {"kind": "exact"},
        "probe": {"amplitude": 0.0},
        "solver": {"method": "rk4", "step_size": 0.05, "duration": 1.0, "record_every": 0.5,
                   "chunk": 1.0},
        "agent_defaults": {"basis": {"kind": "quadratic", "cross_terms": True}},
        "agents": agents,
    })


def random_weights(ex, scale=0.3, seed=0):
    rng = np.random.default_rng(seed)
    M = ex.loop.n_basis
    w = np.zeros((ex.loop.n_agents, M))
    for i, m in enumerate(ex.n_basis_per_agent):
        w[i, :m] = scale * rng.uniform(-1, 1, m)
    return torch.as_tensor(w)


@pytest.mark.parametrize("graph", [CHAIN, CYCLE], ids=["chain", "cycle"])
def test_feedback_gains_match_aci_policy(graph):
    """u = -K x from the basis coefficients equals aci's autograd policy at random states."""
    ex = build(linear_config(*graph))
    net = LinearNetwork.from_loop(ex.loop)
    W = random_weights(ex)
    K = net.feedback_gains(list(ex.loop.critic.basis.bases), W.numpy())
    frozen = FrozenNetwork(ex.loop, W[None], [0], [-1])
    frozen.linear = False  # the policy_terms path, not the linear matrix built from it
    x = torch.randn(7, 3, 2, generator=torch.Generator().manual_seed(3))
    u = frozen.policy(x).reshape(7, -1).numpy()
    u_oracle = -np.einsum("jmk,bk->bj", K, x.reshape(7, -1).numpy())
    assert np.abs(u).max() > 0.1
    # Two independent derivations of one linear map: equal to rounding.
    np.testing.assert_allclose(u, u_oracle, rtol=0, atol=1e-12)


def test_lyapunov_cost_matches_quadrature():
    """x0' P_i x0 equals the integral of r_i along the closed loop's matrix exponential."""
    ex = build(linear_config(*CYCLE))
    net = LinearNetwork.from_loop(ex.loop)
    # Seed 1: a stable loop (seed 0 at this scale makes the cycle unstable, max Re +0.012).
    K = net.feedback_gains(list(ex.loop.critic.basis.bases), random_weights(ex, seed=1).numpy())
    Acl = net.closed_loop(K)
    P = learnt_cost_matrices(net, K)
    assert P[0] is not None, np.linalg.eigvals(Acl)
    x0 = np.array([1.0, -1.0, 0.5, 1.0, 0.0, 2.0])
    ts = np.linspace(0, 60, 6001)
    xs = np.stack([scipy.linalg.expm(Acl * t) @ x0 for t in ts])
    for i in range(3):
        Qi = net.state_cost(i) + K[i].T @ net.R[i] @ K[i]
        r = np.einsum("tk,kl,tl->t", xs, Qi, xs)
        quad = scipy.integrate.simpson(r, x=ts)
        # Simpson at dt = 0.01 on an exponentially decaying integrand: ~1e-9 relative.
        assert abs(quad - x0 @ P[i] @ x0) < 1e-7 * quad


def test_best_response_of_a_pinned_agent_is_its_lqr():
    """A pinned agent that hears nobody: its best response is the LQR of e_1 = x_1, whatever the
    others do (they do not reach its cost), and the reduced network is agent 1 alone."""
    ex = build(linear_config(*CHAIN))
    net = LinearNetwork.from_loop(ex.loop)
    K = net.feedback_gains(list(ex.loop.critic.basis.bases), random_weights(ex).numpy())
    br = best_response(net, K, 0)
    assert br.agents == [0] and br.stabilisable and br.detectable
    P = scipy.linalg.solve_continuous_are(np.array(A_STABLE), np.array(B_MATRIX), np.eye(2),
                                          np.eye(1))
    np.testing.assert_allclose(br.P[:2, :2], P, rtol=0, atol=1e-12)
    assert np.abs(br.P[2:]).max() == 0
    # Agent 3 hears 2, which hears 1: its cost is reached by all three.
    assert best_response(net, K, 2).agents == [0, 1, 2]


def test_best_response_is_a_fixed_point_at_the_nash_feedback():
    """Best responses iterated (policy iteration on the chain, each agent best-responding in turn)
    converge; at the limit every agent's learnt cost equals its best-response cost."""
    ex = build(linear_config(*CHAIN))
    net = LinearNetwork.from_loop(ex.loop)
    K = net.feedback_gains(list(ex.loop.critic.basis.bases), np.zeros((3, ex.loop.n_basis)))
    for _ in range(30):
        for i in range(3):
            K[i] = best_response(net, K, i).gain
    P = learnt_cost_matrices(net, K)
    for i in range(3):
        np.testing.assert_allclose(P[i], best_response(net, K, i).P, rtol=0, atol=1e-9)


def test_known_answer_of_a_follower():
    """SPEC 7, as tests/test_riccati.py writes it out: agent 2 hears only agent 1, pinned alone."""
    A, Bm = np.array(A_STABLE), np.array(B_MATRIX)
    cfg = linear_config([[0, 0], [1, 0]], [1, 0], q_neighbour=0.5)
    ex = build(cfg)
    net = LinearNetwork.from_loop(ex.loop)
    P1 = scipy.linalg.solve_continuous_are(A, Bm, np.eye(2), np.eye(1))
    K1 = Bm.T @ P1
    Az = np.block([[A - Bm @ K1, np.zeros((2, 2))], [Bm @ K1, A]])
    Bz = np.vstack([np.zeros((2, 1)), Bm])
    Pz = scipy.linalg.solve_continuous_are(Az, Bz, np.diag([0.5, 0.5, 1.0, 1.0]), 1.5 * np.eye(1))
    pairs = QuadraticBasis.monomials(2, 2, cross_terms=True)
    w2 = np.array([Pz[p, q] if p == q else 2 * Pz[p, q] for p, q in pairs])
    np.testing.assert_allclose(known_answer_weights(net, 1), w2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(known_answer_weights(net, 0, cross_terms=False),
                               [P1[0, 0], P1[1, 1], 2 * P1[0, 1]], rtol=0, atol=1e-12)
    # The follower's value couples e_1 and e_2: a basis without cross terms cannot hold it.
    with pytest.raises(ValueError, match="cannot represent"):
        known_answer_weights(net, 1, cross_terms=False)


def test_known_answer_refuses_unknown_cases():
    net = LinearNetwork.from_loop(build(linear_config(*CHAIN)).loop)
    with pytest.raises(ValueError, match="not pinned alone"):
        known_answer_weights(net, 2)  # agent 3 hears agent 2, which hears agent 1


def test_weights_round_trip_through_the_basis():
    basis = QuadraticBasis(2, 2, cross_terms=True)
    w = np.arange(1.0, 11.0)
    P = np.einsum("m,mde->de", w, basis.coefficients.numpy())
    np.testing.assert_allclose(weights_from_value_matrix(P, 2, 2), w, rtol=0, atol=1e-14)


def test_stabilisability_and_detectability_checks():
    A = np.diag([1.0, -1.0])
    assert stabilisable(A, np.array([[1.0], [0.0]]))
    assert not stabilisable(A, np.array([[0.0], [1.0]]))  # the unstable mode is not reached
    assert detectable(np.diag([1.0, 0.0]), A)
    assert not detectable(np.diag([0.0, 1.0]), A)  # the unstable mode is not seen by the cost
