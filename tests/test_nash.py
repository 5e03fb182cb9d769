"""The Nash oracle of the LQ graphical game (aci.nash.solve_nash; docs/nash.md) against closed
forms, Riccati answers and independent constructions on the error state; support and projection."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg
import torch

from aci.basis import PolynomialBasis, QuadraticBasis
from aci.config import from_dict
from aci.dynamics import PaperAgent
from aci.experiment import build
from aci.graph import Graph, GraphError
from aci.nash import (
    NashError,
    block_support,
    cooperative_start,
    graphical_game,
    linearised_network,
    nash_equilibrium,
    nash_of_loop,
    project_value,
    solve_nash,
    upstream_agents,
)
from aci.oracle import LinearNetwork, known_answer_weights

# The paper's agent linearised at the origin (docs/method.md#agent): f = [-x1 + x2,
# -0.5 x1 - 0.5 x2 (1 - (cos 2x1 + 2)^2)] has df/dx(0) = [[-1, 1], [-0.5, -0.5 (1 - 9)]] and
# g(0) = [0, cos 0 + 2] = [0, 3].
PAPER_A = np.array([[-1.0, 1.0], [-0.5, 4.0]])
PAPER_B = np.array([[0.0], [3.0]])
FIVE = [[0, 0, 1, 0, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0, 1, 0, 0, 0]]
FIVE_PINNING = [1, 1, 0, 0, 0]
FIVE_Q = {0: {2: 0.5}, 2: {0: 0.5}, 3: {0: 0.1}, 4: {1: 0.1}}  # docs/method.md#five-agent-network


def paper_network():
    return nash_equilibrium(PAPER_A, PAPER_B, FIVE, FIVE_PINNING, 1.0, FIVE_Q, 1.0)


def error_state_game(net: LinearNetwork):
    """``M Abar M^-1``, ``Bhat_i`` and ``Qbar_i`` on ``e``, written from docs/nash.md's block
    formulas (not from the oracle's x-coordinates): block ``j`` of ``Bhat_i`` is
    ``(d_i + a_i0) B_i`` for ``j = i`` and ``-a_ji B_i`` otherwise; ``Qbar_i`` puts the slot
    weights of ``r_i`` on the blocks of ``sorted({i} | N_i)``."""
    g, n, N = net.graph, net.n_states, net.n_agents
    M = np.kron(g.pinned_laplacian, np.eye(n))
    Ae = M @ scipy.linalg.block_diag(*net.A) @ np.linalg.inv(M)
    Bhat, Qbar = [], []
    for i in range(N):
        b = np.zeros((N * n, net.n_inputs))
        for j in range(N):
            coeff = g.in_degree[i] + g.pinning[i] if j == i else -g.adjacency[j, i]
            b[j * n:(j + 1) * n] = coeff * net.B[i]
        Bhat.append(b)
        Q = np.zeros((N * n, N * n))
        for slot, k in enumerate(g.neighbourhood(i)):
            Q[k * n:(k + 1) * n, k * n:(k + 1) * n] = net.state_weights[i, slot]
        Qbar.append(Q)
    return Ae, Bhat, Qbar


# ----------------------------------------------------------------------------- closed forms
def test_scalar_leader_follower_in_closed_form():
    """Scalar agents, agent 1 pinned alone, agent 2 hears agent 1 (a two-level graph), with
    different a_i, b_i. By hand: e_1 = a_10 x_1, e_1' = a_1 e_1 + a_10 b_1 u_1, an LQR problem;
    e_2 = a_21 (x_2 - x_1), e_2' = a_2 e_2 + a_21 (a_2 - a_1) / a_10 e_1 + a_21 b_2 u_2 - a_21 b_1 u_1.
    With u_1 = -k_1 e_1 agent 2 solves a 2 x 2 Riccati equation whose entries come one by one:
    p22 from the e_2 corner (a scalar LQR), p12 from a linear equation, p11 from another."""
    a1, b1, a2, b2, a10, a21 = 0.5, 1.0, -1.0, 2.0, 2.0, 1.5
    q1, q2, q21, r1, r2 = 1.0, 3.0, 0.5, 1.0, 0.5
    res = nash_equilibrium([[[a1]], [[a2]]], [[[b1]], [[b2]]], [[0, 0], [a21, 0]], [a10, 0],
                           [q1, q2], {1: {0: q21}}, [r1, r2])
    beta1 = a10 * b1
    alpha = -math.sqrt(a1**2 + beta1**2 * q1 / r1)  # agent 1's closed loop
    p1 = r1 * (a1 + math.sqrt(a1**2 + beta1**2 * q1 / r1)) / beta1**2
    k1 = beta1 * p1 / r1
    beta2 = a21 * b2
    gamma2 = math.sqrt(a2**2 + beta2**2 * q2 / r2)  # -(agent 2's own closed loop)
    c = a21 * (a2 - a1) / a10 + a21 * b1 * k1  # e_1 -> e_2 under u_1 = -k_1 e_1
    p22 = r2 * (a2 + gamma2) / beta2**2
    p12 = c * p22 / (gamma2 - alpha)
    p11 = (beta2**2 * p12**2 / r2 - 2 * c * p12 - a21 * q21) / (2 * alpha)
    # Closed forms against scipy's Lyapunov solves after 20-odd iterations: rounding only.
    np.testing.assert_allclose(res.P[0], [[p1, 0], [0, 0]], rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.P[1], [[p11, p12], [p12, p22]], rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.K[0], [[k1, 0]], rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.K[1], [[beta2 * p12 / r2, beta2 * p22 / r2]], rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.sort(res.eigenvalues.real), [-gamma2, alpha], rtol=0, atol=1e-10)
    assert res.scheme == "policy_iteration" and res.residual < 1e-10
    assert res.support(0) == [0] and res.support(1) == [0, 1]


def test_two_level_graph_equals_the_riccati_answers():
    """docs/method.md#known-answers: agents 1, 2 pinned alone, agent 3 hears both, agent 4 hears
    agent 1 (the paper's unstable linearised agent, n = 2). Each Nash value on E_i is
    known_answer_weights' Riccati answer, and lies inside E_i."""
    adjacency = [[0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0], [2, 0, 0, 0]]
    res = nash_equilibrium(PAPER_A, PAPER_B, adjacency, [1, 0.5, 0, 0],
                           [np.eye(2), 2 * np.eye(2), np.eye(2), np.diag([1.0, 0.2])],
                           {2: {0: 0.5, 1: 0.3}, 3: {0: 0.1}}, [1.0, 2.0, 1.0, 0.5])
    assert res.residual < 1e-10, res.residuals
    for i in range(4):
        projection = res.projection(i)
        assert projection.residual < 1e-12, (i, projection.missing[:3])
        np.testing.assert_allclose(projection.weights, known_answer_weights(res.network, i),
                                   rtol=1e-10, atol=1e-10)
        assert res.support(i) == res.network.graph.neighbourhood(i)


def test_paper_pair_is_a_nash_equilibrium():
    """The paper's network linearised at the origin: every policy is the best response to the
    others (Riccati, residual < 1e-10), the loop is Hurwitz, and agent 1's value has the e_1-e_3
    cross term that sigma_1 omits (docs/nash.md reports the numbers)."""
    res = paper_network()
    assert res.scheme == "policy_iteration" and not res.failures
    assert res.residual < 1e-10 and res.value_residuals.max() < 1e-10
    assert res.max_real_part < -0.5
    # The pair 1 <-> 3 alone is the same game: agents 2, 4, 5 neither reach it nor are reached by
    # its costs, so its values and gains on (e_1, e_3) are the five-agent ones.
    pair = nash_equilibrium(PAPER_A, PAPER_B, [[0, 1], [1, 0]], [1, 0], 1.0,
                            {0: {1: 0.5}, 1: {0: 0.5}}, 1.0)
    idx = np.r_[0:2, 4:6]
    for i, k in ((0, 0), (1, 2)):
        np.testing.assert_allclose(pair.P[i], res.P[k][np.ix_(idx, idx)], rtol=0, atol=1e-9)
        np.testing.assert_allclose(pair.K[i], res.K[k][:, idx], rtol=0, atol=1e-9)
    assert pair.residual < 1e-10
    # sigma_1 (no cross terms over (e_1, e_3)) cannot hold agent 1's value: its largest missing
    # coefficient is on e_12 e_32.
    sigma_1 = res.projection(0, cross_terms=False)
    assert sigma_1.missing[0][0] == "e1_2 e3_2" and sigma_1.residual > 0.5
    assert res.projection(0).residual < 1e-12  # the full basis holds it
    # Agent 4's value depends on e_3 through e_1's dynamics (docs/method.md#gauge's finding).
    assert res.support(3) == [0, 2, 3]
    assert res.projection(3).residual > 0.5
    # Agent 2, pinned alone, is the single-agent benchmark: weights W* = [0.5, 1, 0] of the
    # nonlinear problem are also its linearisation's LQR answer.
    np.testing.assert_allclose(res.projection(1).weights, [0.5, 1.0, 0.0], rtol=0, atol=1e-10)


# ----------------------------------------------------------------------------- on e, independently
HETERO_CYCLE = dict(
    A=[PAPER_A, [[0.0, 1.0], [-1.0, -0.5]], [[0.2, 1.0], [0.0, -1.0]]],
    B=[PAPER_B, [[0.0], [1.0]], [[1.0], [0.5]]],
    adjacency=[[0, 0, 1], [1.5, 0, 0], [0, 0.7, 0]],
    pinning=[1.0, 0, 0],
    Q_own=[np.eye(2), np.diag([2.0, 0.5]), np.eye(2)],
    Q_neighbour={0: {2: 0.5}, 1: {0: np.diag([0.3, 0.1])}, 2: {1: 0.5}},
    R=[1.0, 0.5, 2.0],
)


@pytest.mark.parametrize("scheme", ["policy_iteration", "best_responses"])
def test_heterogeneous_cycle_solves_each_agents_riccati_on_e(scheme):
    """A 3-cycle of three different agents: each K_i is the stabilising Riccati solution of agent
    i's LQR problem (M Abar M^-1 - sum_{j != i} Bhat_j K_j, Bhat_i, Qbar_i, R_i) built on e from
    the block formulas, and both schemes reach the same equilibrium."""
    net = graphical_game(**HETERO_CYCLE)
    res = solve_nash(net, schemes=(scheme,))
    assert res.scheme == scheme and res.residual < 1e-10
    Ae, Bhat, Qbar = error_state_game(net)
    np.testing.assert_allclose(net.upsilon() @ net.input_matrix(1), Bhat[1], rtol=0, atol=1e-14)
    Acl = Ae - sum(Bhat[j] @ res.K[j] for j in range(3))
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(Acl)), np.sort_complex(res.eigenvalues),
                               rtol=0, atol=1e-9)
    for i in range(3):
        A_minus = Acl + Bhat[i] @ res.K[i]
        P = scipy.linalg.solve_continuous_are(A_minus, Bhat[i], Qbar[i], net.R[i])
        np.testing.assert_allclose(res.P[i], P, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res.K[i], np.linalg.solve(net.R[i], Bhat[i].T @ P), rtol=1e-9,
                                   atol=1e-9)
    other = solve_nash(net, schemes=({"policy_iteration": "best_responses"}.get(scheme, "policy_iteration"),))
    np.testing.assert_allclose(other.K, res.K, rtol=0, atol=1e-9)


def test_cooperative_start_is_the_zhang_lewis_das_regulator():
    """Identical agents: on e the start's loop is I kron A - c (L + G) kron B K, so its eigenvalues
    are those of A - c lambda_k B K (docs/nash.md), with c = 1.05 / (2 min Re lambda_k)."""
    net = graphical_game(PAPER_A, PAPER_B, FIVE, FIVE_PINNING, 1.0, FIVE_Q, 1.0)
    K, c = cooperative_start(net)
    lam = np.linalg.eigvals(net.graph.pinned_laplacian)
    assert c == pytest.approx(1.05 / (2 * lam.real.min()), rel=1e-12)
    P = scipy.linalg.solve_continuous_are(PAPER_A, PAPER_B, np.eye(2), np.eye(1))
    Klqr = PAPER_B.T @ P
    np.testing.assert_allclose(K[0, :, :2], c * Klqr, rtol=0, atol=1e-12)
    assert np.abs(K[0, :, 2:]).max() == 0
    Ae, Bhat, _ = error_state_game(net)
    Acl = Ae - sum(Bhat[j] @ K[j] for j in range(5))
    np.testing.assert_allclose(Acl, np.kron(np.eye(5), PAPER_A)
                               - c * np.kron(net.graph.pinned_laplacian, PAPER_B @ Klqr), rtol=0, atol=1e-12)
    # LQR's gain margin: Re(c lambda_k) >= 1/2 keeps every A - c lambda_k B K Hurwitz.
    assert all(np.linalg.eigvals(PAPER_A - c * l * PAPER_B @ Klqr).real.max() < 0 for l in lam)
    assert solve_nash(net).coupling == c


def test_a_start_below_the_gain_bound_is_refused():
    """The pair 1 <-> 3 with c = 0.4 / (2 min Re lambda): agent 3 (unpinned, lambda = 0.38) gets
    too little gain for the unstable agent; the oracle says so instead of iterating."""
    net = graphical_game(PAPER_A, PAPER_B, [[0, 1], [1, 0]], [1, 0], 1.0, {0: {1: 0.5}, 1: {0: 0.5}}, 1.0)
    with pytest.raises(NashError, match="cooperative regulator's closed loop is not Hurwitz.*start="):
        solve_nash(net, margin=0.4)
    with pytest.raises(NashError, match="given start's closed loop is not Hurwitz"):
        solve_nash(net, start=np.zeros((2, 1, 4)))
    with pytest.raises(NashError, match="shape"):
        solve_nash(net, start=np.zeros((2, 4)))


# ----------------------------------------------------------------------------- bad input
# Three scalar agents on a dense graph, found by a random search: from the cooperative start
# policy iteration oscillates with growing gains and best responses cycle (gain change ~121 per
# sweep after 50 sweeps; still at 1000).
NO_CONVERGENCE = dict(
    A=[[[0.305]], [[1.472]], [[0.584]]], B=[[[-0.14]], [[1.177]], [[-1.544]]],
    adjacency=[[0, 0, 1.027], [2.924, 0, 2.708], [2.425, 2.406, 0]], pinning=[0.341, 0, 0],
    Q_own=[1.651, 0.987, 0.357], Q_neighbour={0: {2: 2.526}, 1: {0: 5.294, 2: 4.815},
                                              2: {0: 9.868, 1: 6.195}},
    R=[1.869, 0.167, 0.212])


# Agent 1 pinned alone, agents 2 <-> 3 a cycle (found by a random search): policy iteration's
# first improvement destabilises the loop (largest real part +0.46); best responses converge.
FALLBACK = dict(
    A=[[[1.616]], [[-1.257]], [[-1.080]]], B=[[[0.966]], [[-1.682]], [[0.721]]],
    adjacency=[[0, 0, 0], [0, 0, 1.514], [2.920, 2.480, 0]], pinning=[0.253, 0, 0],
    Q_own=[1.302, 0.117, 0.639], Q_neighbour={1: {2: 7.065}, 2: {0: 1.630, 1: 4.193}},
    R=[1.847, 2.661, 2.367])


def test_policy_iteration_that_loses_stability_falls_back_to_best_responses():
    res = nash_equilibrium(**FALLBACK)
    assert res.scheme == "best_responses"
    assert len(res.failures) == 1 and "policy iteration lost stability at iteration 1" in res.failures[0]
    assert res.residual < 1e-10 and res.max_real_part < 0
    with pytest.raises(NashError, match=r"policy iteration lost stability at iteration 1 \(largest "
                                        r"real part \+0\.46"):
        nash_equilibrium(**FALLBACK, schemes=("policy_iteration",))


def test_no_convergence_is_one_clear_error():
    with pytest.raises(NashError, match="policy iteration did not converge in 50.*best responses "
                                        "did not converge in 50"):
        nash_equilibrium(**NO_CONVERGENCE, max_iter=50)


def test_a_graph_without_spanning_tree_is_refused():
    with pytest.raises(GraphError, match=r"agents \[2\].*not"):
        nash_equilibrium(PAPER_A, PAPER_B, [[0, 0], [0, 0]], [1, 0], 1.0, None, 1.0)


@pytest.mark.parametrize("change, match", [
    (dict(Q_neighbour={0: {1: 1.0}}), "not an in-neighbour"),
    (dict(R=0.0), "R of agent 1 must be positive definite"),
    (dict(Q_own=-1.0), "Q_own of agent 1 must be positive semidefinite"),
    (dict(B=np.zeros((3, 1))), "B: expected"),
    (dict(A=[PAPER_A]), "A: expected one 2 x 2 matrix, or a list of 2"),
    (dict(B=[PAPER_B, np.zeros((2, 1))]), "agent 2's own LQR problem: .A, B. is not stabilisable.*start="),
])
def test_bad_matrices_are_named(change, match):
    args = dict(A=PAPER_A, B=PAPER_B, adjacency=[[0, 0], [1, 0]], pinning=[1, 0], Q_own=1.0,
                Q_neighbour=None, R=1.0)
    with pytest.raises(NashError, match=match):
        nash_equilibrium(**{**args, **change})


def fake_loop(dynamics, N=2, n=2):
    """What linearised_network reads of a ClosedLoop."""
    graph = Graph([[0, 0], [1, 0]], [1, 0])
    weights = torch.zeros(N, graph.max_neighbourhood, n, n, dtype=torch.float64)
    weights[:, 0] = torch.eye(n)
    weights[1, 1] = torch.eye(n)
    return SimpleNamespace(n_agents=N, n_states=n, dynamics=dynamics, graph=graph,
                           state_weights=weights, input_weights=torch.ones(N, 1, 1, dtype=torch.float64))


def test_linearisation_of_the_paper_agent():
    net = linearised_network(fake_loop(PaperAgent()))
    np.testing.assert_allclose(net.A, [PAPER_A, PAPER_A], rtol=0, atol=1e-15)
    np.testing.assert_allclose(net.B, [PAPER_B, PAPER_B], rtol=0, atol=1e-15)
    res = nash_of_loop(fake_loop(PaperAgent()))
    assert res.residual < 1e-10


class NumpyDrift(PaperAgent):
    """A model autograd cannot differentiate (its drift leaves torch)."""

    def drift(self, x):
        return torch.as_tensor(np.sin(x.numpy()))


class Kink(PaperAgent):
    """A model without a derivative at the origin: f(x) = sqrt(|x|) - ..."""

    def drift(self, x):
        return torch.sqrt(x.abs())


@pytest.mark.parametrize("model, match", [(NumpyDrift(), "no linearisation at the origin by autograd"),
                                          (Kink(), "not finite")])
def test_nonlinear_agents_without_a_linearisation_are_refused(model, match):
    with pytest.raises(NashError, match=match):
        nash_of_loop(fake_loop(model))


def test_nonlinear_agents_need_linearise():
    with pytest.raises(NashError, match="linear agents.*linearise=True"):
        nash_of_loop(SimpleNamespace(dynamics=PaperAgent()), linearise=False)


# ----------------------------------------------------------------------------- support, projection
def test_block_support():
    n = 2
    P = np.zeros((8, 8))
    P[0:2, 0:2] = np.eye(2)
    P[0, 5] = P[5, 0] = 1e-3  # agent 1 - agent 3 cross block only: both ends are in
    assert block_support(P, n) == [0, 2]
    assert block_support(P, n, tol=1e-2) == [0]
    K = np.zeros((1, 8))
    K[0, 6] = 1.0
    assert block_support(K, n, rows=False) == [3]
    assert block_support(np.zeros((8, 8)), n) == []


def test_projection_of_a_value_inside_the_basis_is_exact():
    """A value built from a basis' weights (QuadraticBasis.coefficients) over agents (1, 3) of a
    four-agent error projects back onto those weights with zero residual, and W' sigma(E)
    equals e' P e at random errors."""
    n, agents = 2, [0, 2]
    basis = QuadraticBasis(2, n, cross_terms=True)
    w = np.random.default_rng(0).normal(size=basis.n_basis)
    P_E = np.einsum("m,mde->de", w, basis.coefficients.numpy())
    idx = np.r_[0:2, 4:6]
    P = np.zeros((8, 8))
    P[np.ix_(idx, idx)] = P_E
    proj = project_value(P, agents, n, basis)
    np.testing.assert_allclose(proj.weights, w, rtol=0, atol=1e-14)
    assert proj.residual == 0 and proj.missing == []
    e = torch.randn(5, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    value = basis(e[:, idx]).numpy() @ proj.weights
    np.testing.assert_allclose(value, np.einsum("bk,kl,bl->b", e.numpy(), P, e.numpy()), rtol=1e-12)
    # A polynomial basis of degree 3 holds it too, with zero cubic weights.
    poly = project_value(P, agents, n, PolynomialBasis(2, n, degree=3))
    np.testing.assert_allclose(poly.weights[:basis.n_basis], w, rtol=0, atol=1e-14)
    assert poly.residual == 0 and np.all(poly.weights[basis.n_basis:] == 0)


def test_projection_residual_of_a_value_outside_the_basis():
    """e' P e = e11^2 + 2 e21^2 + e11 e21 + 3 e11 e31 (coefficients 1, 2, 1, 3: P's off-diagonal
    entries are halves). Over (e_1, e_2) the basis misses e11 e31: residual 3 / sqrt(15); without
    cross terms it also misses e11 e21: sqrt(10) / sqrt(15)."""
    n = 1
    P = np.array([[1.0, 0.5, 1.5], [0.5, 2.0, 0.0], [1.5, 0.0, 0.0]])
    full = project_value(P, [0, 1], n)
    np.testing.assert_allclose(full.weights, [1.0, 2.0, 1.0], rtol=0, atol=1e-15)
    assert full.residual == pytest.approx(3 / math.sqrt(15), rel=1e-14)
    assert full.missing == [("e1_1 e3_1", 3.0)]
    own = project_value(P, [0, 1], n, cross_terms=False)
    assert own.residual == pytest.approx(math.sqrt(10 / 15), rel=1e-14)
    assert [name for name, _ in own.missing] == ["e1_1 e3_1", "e1_1 e2_1"]
    with pytest.raises(NashError, match="2 blocks of 1 states; the projection is onto 3"):
        project_value(P, [0, 1, 2], n, QuadraticBasis(2, 1))


SEVEN = [[0, 0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 1, 0, 0],
         [0, 0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 1, 1, 0]]  # configs/seven_agents.yaml


def test_values_lie_on_the_upstream_agents():
    """From the cooperative start every value and policy reads only the errors of agents with a
    path to the agent (docs/nash.md#support); on the paper's and the seven-agent networks the value
    needs all of them, beyond the neighbourhood for agent 4 (five) and agents 4-7 (seven)."""
    seven = nash_equilibrium(PAPER_A, PAPER_B, SEVEN, [1, 0, 0, 0, 1, 1, 0], 1.0,
                             {1: {0: 0.5}, 2: {0: 0.5, 1: 0.5}, 3: {2: 0.5, 4: 0.5}, 4: {3: 0.5},
                              5: {1: 0.1}, 6: {4: 0.1, 5: 0.1}}, 1.0)
    assert seven.residual < 1e-10
    hetero, fallback = solve_nash(graphical_game(**HETERO_CYCLE)), nash_equilibrium(**FALLBACK)
    for res in (paper_network(), seven, hetero, fallback):
        for i in range(res.network.n_agents):
            up = upstream_agents(res.network.graph, i)
            assert set(res.support(i)) <= set(up) and set(res.policy_support(i)) <= set(up)
    for res in (paper_network(), seven):
        assert [res.support(i) == upstream_agents(res.network.graph, i)
                for i in range(res.network.n_agents)] == [True] * res.network.n_agents
    assert upstream_agents(seven.network.graph, 6) == list(range(7))
    assert upstream_agents(seven.network.graph, 5) == [0, 1, 5]


def test_nash_of_an_aci_loop_is_the_matrix_games():
    """A linear aci experiment (edge weights 2 and 0.5, so the a_ij Q_ij convention shows): the
    loop's oracle, linearised by autograd or read as linear, equals the plain-matrix one."""
    A, Bm = [[0.0, 1.0], [-1.0, -0.5]], [[0.0], [1.0]]
    adjacency, pinning = [[0, 0, 2], [1, 0, 0], [0, 0.5, 0]], [1, 0, 0]
    cfg = from_dict({
        "graph": {"adjacency": adjacency, "pinning": pinning},
        "dynamics": {"kind": "linear", "A": A, "B": Bm},
        "identifier": {"kind": "exact"},
        "probe": {"amplitude": 0.0},
        "solver": {"method": "rk4", "step_size": 0.05, "duration": 1.0, "record_every": 0.5, "chunk": 1.0,
                   "startup_duration": 0.0},
        "agent_defaults": {"basis": {"kind": "quadratic", "cross_terms": True}},
        "agents": {1: {"x0": [1.0, 0.0], "Q": 1.0, "R": 1.0, "Q_neighbours": {3: 0.5}},
                   2: {"x0": [0.0, 1.0], "Q": 2.0, "R": 0.5, "Q_neighbours": {1: 0.3}},
                   3: {"x0": [1.0, 1.0], "Q": 1.0, "R": 2.0, "Q_neighbours": {2: 0.7}}},
    })
    ex = build(cfg)
    plain = nash_equilibrium(A, Bm, adjacency, pinning, [1.0, 2.0, 1.0],
                             {0: {2: 0.5}, 1: {0: 0.3}, 2: {1: 0.7}}, [1.0, 0.5, 2.0])
    for res in (nash_of_loop(ex), nash_of_loop(ex.loop, linearise=False)):
        np.testing.assert_allclose(res.P, plain.P, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.K, plain.K, rtol=0, atol=1e-12)
    assert plain.residual < 1e-10
