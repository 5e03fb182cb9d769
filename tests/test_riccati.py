"""Known answer of docs/method.md#known-answers: a linear agent pinned alone learns the Riccati solution."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from conftest import rk4_config

from aci.experiment import build
from aci.solver import simulate

B_MATRIX = [[0.0], [1.0]]
SYSTEMS = {
    # Stable: the zero policy (all weights 0) is admissible.
    "stable": ([[0.0, 1.0], [-1.0, -0.5]], 0.0),
    # Unstable (eigenvalues 0.78, -1.28) but stabilizable; the initial actor [1, 1, 4] gives
    # u = -2 x1 - x2, an admissible policy (closed-loop poles -0.75 +/- 0.66i).
    "unstable": ([[0.0, 1.0], [1.0, -0.5]], [1.0, 1.0, 4.0]),
}


def riccati_weights(A):
    P = scipy.linalg.solve_continuous_are(np.array(A), np.array(B_MATRIX), np.eye(2), np.eye(1))
    return np.array([P[0, 0], P[1, 1], 2 * P[0, 1]])  # V = x' P x in [x1^2, x2^2, x1 x2]


def config(A, initial_weights, *, method="rk4", step_size=5e-2, duration=12.0):
    # The critic's rate along omega is at most eta_c / nu = 10 /s and the plant's and probe's
    # time scales are ~1 s, so dt = 5e-2 is well inside RK4's stability limit (|h lambda| <= 0.5).
    # Forgetting 0.2 keeps gamma from collapsing, so learning goes on at a steady pace; a small
    # gamma(0) = 20 I keeps the critic from over-fitting the first, poorly exciting data (with
    # gamma(0) = 100 I and eta_a = 5 the unstable system from x0 = [-2, 0.5] learns the other,
    # anti-stabilizing solution of the Riccati equation and diverges). The probe stays on.
    return rk4_config({
        "graph": {"adjacency": [[0]], "pinning": [1]},
        "dynamics": {"kind": "linear", "A": A, "B": B_MATRIX},
        "identifier": {"kind": "exact"},
        "probe": {"amplitude": 1.0, "off_after": 1e9},
        "solver": {"method": method, "step_size": step_size, "duration": duration,
                   "record_every": 1.0, "chunk": duration},
        "agents": {1: {
            "x0": [1.0, -1.0], "Q": 1.0, "R": 1.0,
            "basis": {"kind": "quadratic", "cross_terms": False},
            "critic": {"eta_c": 10.0, "nu": 1.0, "forgetting": 0.2, "initial_gain": 20.0,
                       "initial_weights": initial_weights},
            "actor": {"eta_a": 2.0, "initial_weights": initial_weights},
        }},
    })


def final_weights(cfg, batch_x0=None):
    ex = build(cfg, batch_x0=batch_x0)
    s = cfg.solver
    _, ys = simulate(ex.loop, ex.initial_state, duration=s.duration, method=s.method,
                     step_size=s.step_size, record_every=s.record_every, chunk=s.chunk)
    p = ex.loop.layout.unpack(ys[-1])
    assert torch.all(torch.isfinite(ys))
    return p["critic_weights"][:, 0].numpy(), p["actor_weights"][:, 0].numpy()


@pytest.mark.parametrize("system", list(SYSTEMS))
def test_critic_converges_to_riccati_solution(system):
    A, w0 = SYSTEMS[system]
    w_star = riccati_weights(A)
    # Three initial states in one batch (they cost about the same as one).
    x0 = np.array([[[1.0, -1.0]], [[-2.0, 0.5]], [[0.5, 2.0]]])
    wc, wa = final_weights(config(A, w0), batch_x0=x0)
    start = np.broadcast_to(np.asarray(w0, dtype=float), 3)
    assert np.abs(start - w_star).max() > 0.5  # there is something to learn
    # Seen: at most 1.3e-5 (critic) and 3.2e-5 (actor) off at 12 s, 1e-3 at 10 s, decaying
    # roughly like exp(-1.5 t); halving the step changes the weights by far less (test below), so
    # what is left is the learning transient. 1e-3 keeps a 30x margin and is 500x below the
    # initial error.
    np.testing.assert_allclose(wc, np.broadcast_to(w_star, wc.shape), rtol=0, atol=1e-3)
    np.testing.assert_allclose(wa, np.broadcast_to(w_star, wa.shape), rtol=0, atol=1e-3)


def test_halving_the_step_changes_nothing():
    """docs/method.md#numerics: results must not change materially when the step is halved."""
    A, w0 = SYSTEMS["unstable"]
    # 5 s: the fast part of learning, where the weights move most (and discretization matters).
    coarse = final_weights(config(A, w0, step_size=5e-2, duration=5.0))
    fine = final_weights(config(A, w0, step_size=2.5e-2, duration=5.0))
    # Seen 8.4e-6 between the two (RK4, error ~ h^4; the probe is the fastest forcing). 1e-4 is
    # 12x that, 10x below the Riccati test's tolerance (so the step cannot explain what that test
    # measures), and 100x below a first-order slip (a stage at the wrong time: ~ h |W'| ~ 1e-2).
    for a, b in zip(coarse, fine, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_split_scheme_agrees_with_rk4():
    """The split scheme (exact critic flow + RK4) solves the same ODE: same weights at 5 s."""
    A, w0 = SYSTEMS["unstable"]
    rk4 = final_weights(config(A, w0, method="rk4", step_size=5e-2, duration=5.0))
    split = final_weights(config(A, w0, method="split_rk4", step_size=5e-2, duration=5.0))
    # split_rk4 is second order (Strang): seen 2.6e-5 against RK4 at the same step; 1e-3 is 40x
    # that and 1000x below the distance the weights travel in these 5 s (~3).
    for a, b in zip(rk4, split, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-3)


def test_follower_learns_the_stacked_riccati_solution():
    """docs/method.md#known-answers: an agent that hears only a pinned agent solves an LQR problem on (e1, e2).

    Agent 1 is pinned alone; agent 2 hears agent 1 (a_21 = 1, not pinned, and agent 1 does not
    hear agent 2, so L_sigma_2 has no neighbour term). Once agent 1 plays its LQR policy
    u1 = -K1 e1, the stacked errors z = (e1, e2) obey z' = [[A - B K1, 0], [B K1, A]] z + [0; B] u2
    (e2' = Upsilon_2(F) = F2 - F1), and agent 2's cost is e2'Q22 e2 + u2'R u2 + a21 e1'Q21 e1.
    """
    A = np.array(SYSTEMS["stable"][0])
    Bm = np.array(B_MATRIX)
    P1 = scipy.linalg.solve_continuous_are(A, Bm, np.eye(2), np.eye(1))
    K1 = Bm.T @ P1
    q21 = 0.5
    Az = np.block([[A - Bm @ K1, np.zeros((2, 2))], [Bm @ K1, A]])
    Bz = np.vstack([np.zeros((2, 1)), Bm])
    Pz = scipy.linalg.solve_continuous_are(Az, Bz, np.diag([q21, q21, 1.0, 1.0]), np.eye(1))
    from aci.basis import QuadraticBasis

    pairs = QuadraticBasis.monomials(2, 2, cross_terms=True)
    w2_star = np.array([Pz[p, q] if p == q else 2 * Pz[p, q] for p, q in pairs])
    w1_star = riccati_weights(A.tolist())
    cfg = rk4_config({
        "graph": {"adjacency": [[0, 0], [1, 0]], "pinning": [1, 0]},
        "dynamics": {"kind": "linear", "A": A.tolist(), "B": B_MATRIX},
        "identifier": {"kind": "exact"},
        "probe": {"amplitude": 1.0, "off_after": 1e9, "shift": 1.0},
        "solver": {"method": "rk4", "step_size": 5e-2, "duration": 20.0, "record_every": 1.0,
                   "chunk": 20.0},
        "agent_defaults": {"critic": {"eta_c": 10.0, "nu": 1.0, "forgetting": 0.2,
                                      "initial_gain": 20.0},
                           "actor": {"eta_a": 2.0}},
        "agents": {
            # Agent 1 starts at its answer so that agent 2 learns against a fixed neighbour.
            1: {"x0": [1.0, -1.0], "critic": {"initial_weights": w1_star.tolist()},
                "actor": {"initial_weights": w1_star.tolist()}},
            2: {"x0": [-1.0, 0.5], "Q_neighbours": {1: q21},
                "critic": {"initial_weights": 0.0}, "actor": {"initial_weights": 0.0}},
        },
    })
    ex = build(cfg)
    s = cfg.solver
    _, ys = simulate(ex.loop, ex.initial_state, duration=s.duration, method=s.method,
                     step_size=s.step_size, record_every=s.record_every, chunk=s.chunk)
    p = ex.loop.layout.unpack(ys[-1])
    w1 = p["critic_weights"][0, 0, :3].numpy()
    w2 = p["critic_weights"][0, 1].numpy()
    assert np.abs(w2_star).max() > 0.1  # there is something to learn
    # Agent 1 stays at its fixed point (its Bellman error is zero there): only rounding moves it.
    np.testing.assert_allclose(w1, w1_star, rtol=0, atol=1e-6)
    # Seen 1.4e-3 at 20 s and still decaying (the stacked problem has 10 weights and a weaker
    # regressor than the single agent's 3). 5e-3 is a third of a percent of the largest weight
    # (1.54) and far below the distance travelled from the initial zeros.
    np.testing.assert_allclose(w2, w2_star, rtol=0, atol=5e-3), (w2 - w2_star)
