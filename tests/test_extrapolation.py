"""Bellman-error extrapolation (SPEC 9): known answers, the shared code path, locality, config."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from conftest import ROOT, rk4_config

from aci.config import ConfigError, from_dict, load_config
from aci.experiment import build

SINGLE = str(ROOT / "configs" / "single_agent_extrapolation.yaml")
W_STAR = torch.tensor([0.5, 1.0, 0.0], dtype=torch.float64)


def _single(overrides=()):
    return build(load_config(SINGLE, ["solver.compile=false", *overrides]))


def test_policy_evaluation_at_the_optimum_returns_the_optimum():
    """Alone, with the exact drift and the optimal policy Wa = W*, the Bellman error of W* is
    zero at every point (SPEC 7), so the least-squares fit at 25 random points is W*. Without
    the ridge (whose bias is ~ ridge * cond(A) |W|, 1e-8 here) it is W* to rounding (1e-11: the
    normal equations square the condition number, ~1e2, of the 25 x 3 regressor)."""
    ex = _single(["extrapolation.ridge=0"])
    parts = ex.loop.layout.unpack(ex.initial_state)
    parts["actor_weights"] = W_STAR.expand_as(parts["actor_weights"]).clone()
    W = ex.loop.evaluate_at_points(parts)
    assert (W[0, 0] - W_STAR).abs().max() < 1e-11, W


def test_policy_evaluation_of_a_linear_policy_matches_the_lyapunov_solution():
    """A linear agent x' = A x + B u with a linear policy u = -K x: the value of the policy is
    x' P x with (A - BK)' P + P (A - BK) + Q + K' R K = 0 (scipy). The fit at the points equals
    P's entries in aci's basis order [x1^2, x2^2, x1 x2] = [P11, P22, 2 P12] (to rounding:
    1e-11, no ridge)."""
    from scipy.linalg import solve_continuous_lyapunov

    A = np.array([[0.0, 1.0], [-1.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    raw = {"graph": {"adjacency": [[0]], "pinning": [1]},
           "dynamics": {"kind": "linear", "A": A.tolist(), "B": B.tolist()},
           "identifier": {"kind": "exact"}, "probe": {"amplitude": 0.0},
           "solver": {"method": "split_rk4", "step_size": 1e-3, "duration": 0.1},
           "extrapolation": {"enabled": True, "n_points": 10, "box": 2.0, "ridge": 0.0},
           "agents": {1: {"x0": [1.0, -1.0], "basis": {"kind": "quadratic", "cross_terms": False},
                          "actor": {"initial_weights": [0.7, 1.3, 0.4]}}}}
    ex = build(rk4_config(raw))
    parts = ex.loop.layout.unpack(ex.initial_state)
    wa = np.array([0.7, 1.3, 0.4])
    # u = -1/2 R^-1 B' dV/dx with V = wa . [x1^2, x2^2, x1 x2]: dV/dx = [[2 wa0, wa2], [wa2, 2 wa1]] x
    K = 0.5 * B.T @ np.array([[2 * wa[0], wa[2]], [wa[2], 2 * wa[1]]])
    Acl = A - B @ K
    P = solve_continuous_lyapunov(Acl.T, -(np.eye(2) + K.T @ K))
    W = ex.loop.evaluate_at_points(parts)[0, 0].numpy()
    np.testing.assert_allclose(W, [P[0, 0], P[1, 1], 2 * P[0, 1]], atol=1e-11)


def test_point_terms_at_the_state_equal_the_trajectory_terms():
    """The points use the trajectory's code: with the offsets at zero (X = x) and the exact
    identifier, omega, r and delta at every point equal those on the trajectory, to rounding."""
    ex = build(load_config(str(ROOT / "configs" / "five_agents.yaml"),
                           ["solver.compile=false", "identifier.kind=exact", "probe.amplitude=0",
                            "extrapolation.enabled=true", "extrapolation.update=flow",
                            "solver.method=rk4_fused", "extrapolation.n_points=3"]))
    loop = ex.loop
    parts = loop.layout.unpack(ex.initial_state)
    parts["extrapolation_offsets"] = torch.zeros_like(parts["extrapolation_offsets"])
    pts = loop.point_terms(parts)
    ev = loop.evaluate_parts(torch.tensor(0.0), parts)
    for k in range(3):
        torch.testing.assert_close(pts.regressor[:, k], ev.regressor, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(pts.instantaneous_cost[:, k], ev.instantaneous_cost,
                                   rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(pts.bellman_error[:, k], ev.bellman_error, rtol=1e-13,
                                   atol=1e-13)


def test_draws_are_keyed():
    """The draws depend on (seed, scenario, index) alone: the same key gives the same numbers,
    another scenario or index other numbers."""
    ex = _single()
    ext = ex.loop.extrapolation
    a, b = ext.draw(0, 3), ext.draw(0, 3)
    assert torch.equal(a, b)
    assert not torch.equal(a, ext.draw(1, 3)) and not torch.equal(a, ext.draw(0, 4))
    assert a.abs().max() <= 1 and a.shape == (1, ext.n_points, 2)


def test_redraws_are_keyed_and_resumable():
    """The redraw event at t gives row b the draw keyed (scenario b, index t / redraw_every), as
    the first draw gives it (scenario b, index 0); it reads only (state, t), so a run resumed from
    a checkpoint at any step redraws the same points; and a batch built at once (rows keyed by
    their index) equals the scenarios built one by one (the experiment's way)."""
    ex = _single(["scenarios.count=3", "scenarios.initial_state=uniform"])
    loop, ext = ex.loop, ex.loop.extrapolation
    offsets = loop.layout.unpack(ex.initial_state)["extrapolation_offsets"]
    for b in range(3):
        assert torch.equal(offsets[b], ext.draw(b, 0))
    x0 = loop.layout.unpack(ex.initial_state)["x"]
    at_once = loop.layout.unpack(loop.initial_state(
        x0, critic_weights=torch.ones(1, 3, dtype=torch.float64),
        actor_weights=torch.ones(1, 3, dtype=torch.float64)))["extrapolation_offsets"]
    assert torch.equal(at_once, offsets)
    t = 0.7  # redraw index 7
    y, _ = loop.redraw_points(ex.initial_state, t=t)
    again, _ = loop.redraw_points(ex.initial_state.clone(), t=t)
    assert torch.equal(y, again)
    redrawn = loop.layout.unpack(y)["extrapolation_offsets"]
    for b in range(3):
        assert torch.equal(redrawn[b], ext.draw(b, 7))
        assert not torch.equal(redrawn[b], offsets[b])
    assert torch.equal(ext.redraw(offsets[1:], 7, first_scenario=1), redrawn[1:])


def test_grid_points_are_the_authors_grid():
    """``grid`` with 25 points and box 2 on the single agent is the 5 x 5 grid on [-2, 2]^2,
    the same in every scenario and never redrawn; a count that is no g^(N n) is refused."""
    ex = _single(["extrapolation.points=grid", "extrapolation.box=2", "scenarios.count=2",
                  "scenarios.initial_state=uniform"])
    loop = ex.loop
    parts = loop.layout.unpack(ex.initial_state)
    X = loop.extrapolation.points(parts["x"], parts["extrapolation_offsets"])  # (B, P, N, n)
    nodes = np.linspace(-2, 2, 5)
    expected = np.array([[a, b] for a in nodes for b in nodes])
    for b in range(2):
        np.testing.assert_array_equal(X[b, :, 0].numpy(), expected)
    off = parts["extrapolation_offsets"]
    assert torch.equal(loop.extrapolation.redraw(off, 3), off)
    with pytest.raises(ConfigError, match="n_points = g\\^2"):
        _single(["extrapolation.points=grid", "extrapolation.n_points=24"])


def _upstream(graph, i, hops):
    """Agents within ``hops`` hops upstream of ``i`` (``i`` included)."""
    out, frontier = {i}, {i}
    for _ in range(hops):
        frontier = {j for k in frontier for j in graph.in_neighbours(k)} - out
        out |= frontier
    return out


def _chain_or_tree(kind, n, rng):
    A = np.zeros((n, n))
    for i in range(1, n):
        parent = i - 1 if kind == "chain" else int(rng.integers(0, i))
        A[i, parent] = float(rng.uniform(0.5, 1.5))
    pin = np.zeros(n)
    pin[0] = 1.0
    return A, pin


@pytest.mark.parametrize("kind, n, seed", [("chain", 6, 0), ("tree", 7, 1), ("tree", 8, 2)])
@pytest.mark.parametrize("update", ["evaluation", "flow"])
def test_extrapolated_updates_are_local(kind, n, seed, update):
    """Agent i's extrapolated update (the least-squares critic of the evaluation update, or
    Wc', gamma', Wa' of the flow update) depends on x only over H_4(i) and on the identifier's
    and actor's weights only over H_2(i) (SPEC 9.1), and on something inside both. DNN
    identifiers, around_state points; autograd through the whole computation."""
    rng = np.random.default_rng(seed)
    A, pin = _chain_or_tree(kind, n, rng)
    agents = {i + 1: {"x0": rng.uniform(-1, 1, 2).tolist(),
                      "Q_neighbours": {int(j) + 1: 0.3 for j in np.flatnonzero(A[i])}}
              for i in range(n)}
    method = "split_rk4" if update == "evaluation" else "rk4_fused"
    cfg = rk4_config({"graph": {"adjacency": A.tolist(), "pinning": pin.tolist()}, "seed": seed,
                     "solver": {"method": method}, "probe": {"amplitude": 0.0},
                     "extrapolation": {"enabled": True, "update": update, "n_points": 4},
                     # the points' terms are scaled by eta_c2: nonzero, or the test sees none
                     "agent_defaults": {"critic": {"eta_c2": 0.5}} if update == "flow" else {},
                     "agents": agents})
    ex = build(cfg)
    loop, graph = ex.loop, ex.graph
    lay = loop.layout
    parts = lay.unpack(ex.initial_state)
    mask = loop.critic.mask
    parts["critic_weights"] = (torch.rand(parts["critic_weights"].shape) + 0.1) * mask
    parts["actor_weights"] = (torch.rand(parts["actor_weights"].shape) + 0.1) * mask
    y0 = lay.pack(parts)

    def update_of(y):
        p = lay.unpack(y)
        if update == "evaluation":
            return loop.evaluate_at_points(p)  # (1, N, M)
        ev = loop.evaluate_parts(torch.tensor(0.3), p)
        d = ev.derivatives
        return torch.cat([d["critic_weights"], d["critic_gain"].flatten(2), d["actor_weights"]],
                         dim=2)

    J = torch.autograd.functional.jacobian(update_of, y0)[0, :, :, 0]  # (N, Q, D)
    by_agent = {}
    for name in ("x", "identifier_W", "identifier_V", "actor_weights"):
        sl = lay.slices[name]
        block = J[:, :, sl].reshape(n, J.shape[1], n, -1)
        by_agent[name] = block.abs().sum(dim=(1, 3))  # (i, j)
    for i in range(n):
        h4, h2 = _upstream(graph, i, 4), _upstream(graph, i, 2)
        outside4 = [j for j in range(n) if j not in h4]
        outside2 = [j for j in range(n) if j not in h2]
        assert torch.all(by_agent["x"][i, outside4] == 0), (i, outside4)
        for name in ("identifier_W", "identifier_V", "actor_weights"):
            assert torch.all(by_agent[name][i, outside2] == 0), (name, i, outside2)
        assert by_agent["x"][i, sorted(h4)].sum() > 0
    # deep enough that H_4 is not everything and H_2 != H_4 for some agent
    assert any(len(_upstream(graph, i, 4)) < n for i in range(n)) or kind != "chain"
    assert any(_upstream(graph, i, 4) != _upstream(graph, i, 2) for i in range(n))


@pytest.mark.parametrize("change, fragment", [
    ({"extrapolation": {"points": "fixed", "n_points": 2}}, "can never satisfy the rank condition"),
    ({"extrapolation": {"box": -1.0}}, "extrapolation.box"),
    ({"extrapolation": {"points": "sphere"}}, "extrapolation.points"),
    ({"extrapolation": {"points": "grid", "n_points": 27}}, "n_points = g^2"),
    ({"extrapolation": {"update": "flow"}, "solver": {"method": "rk4_fused"},
      "agents": {1: {"critic": {"gain_law": "bounded_forgetting"}}}}, "now called 'scaled_forgetting'"),
    ({"extrapolation": {"update": "flow"}, "solver": {"method": "rk4_fused"},
      "agents": {1: {"critic": {"gain_law": "authors_2016", "reset_floor": 1.0}}}},
     "needs no reset"),
    ({"extrapolation": {"redraw_every": 0.0105}}, "whole multiple of solver.step_size"),
    ({"agents": {1: {"critic": {"eta_c2": 1.0}}}}, "only used by extrapolation's flow update"),
    ({"extrapolation": {"update": "flow"}, "agents": {1: {"critic": {"eta_c2": -1.0}}}},
     "critic.eta_c2"),
    ({"extrapolation": {"update": "flow"}, "agents": {1: {"critic": {"beta": -1.0}}}},
     "critic.beta"),
    ({"extrapolation": {"update": "flow"}}, "split_rk4 integrates one rank-one critic term"),
])
def test_bad_extrapolation_settings_are_rejected(change, fragment):
    import yaml

    raw = yaml.safe_load(open(SINGLE))

    def merge(a, b):
        for k, v in b.items():
            a[k] = merge(a.get(k, {}), v) if isinstance(v, dict) else v
        return a

    merge(raw, change)
    with pytest.raises(ConfigError) as info:
        from_dict(raw)
    assert fragment in str(info.value), str(info.value)


def test_gamma0_enters_the_rank_condition_of_the_evaluation_update():
    """With ``update: evaluation`` gamma does not flow, so it stays gamma(0), but the logged rank
    condition lambda_min((1/P) sum_k omega omega' / rho) holds it through rho = 1 + nu omega'
    gamma omega; configs/five_agents_extrapolation.yaml must not call gamma(0) unused (issue 30)."""
    path = ROOT / "configs" / "five_agents_extrapolation.yaml"
    ranks = {}
    for gain in (5000.0, 20.0):
        ex = build(load_config(path, ["solver.compile=false",
                                      f"agent_defaults.critic.initial_gain={gain}"]))
        assert "critic_gain" not in ex.loop.layout  # gamma does not flow: the state holds none
        diag = ex.loop.extrapolation_diagnostics(ex.initial_state)
        ranks[gain] = diag["rank_condition"]
        assert torch.equal(diag["gain_norm"], torch.full_like(diag["gain_norm"], gain))
    # rho grows with gamma(0): a larger gain gives a smaller rank condition, for every agent
    assert (ranks[5000.0] < 0.5 * ranks[20.0]).all(), ranks
    assert not re.search(r"gamma\(0\)[^\n]*not used", path.read_text())


def test_the_evaluation_update_carries_no_gain_and_its_diagnostics_are_gamma0s():
    """Under ``update: evaluation`` the state has no ``critic_gain`` (at M = 10 an agent's gain
    is 100 of its numbers); the logged ``rho``, rank condition and ``||gamma||`` computed from
    ``gamma(0) = c I`` in closed form equal those of the gain built as a matrix (to rounding:
    ``c ||omega||^2`` against ``omega' (c I) omega``), and the recorded trace is ``gamma(0)``'s.
    The flow update keeps the gain in the state."""
    from aci.extrapolation import Extrapolation
    from aci.linalg import spectral_norm
    from aci.trajectory import Trajectory

    path = ROOT / "configs" / "five_agents_extrapolation.yaml"
    ex = build(load_config(path, ["solver.compile=false", "scenarios.count=2"]))
    loop, y = ex.loop, ex.initial_state
    assert "critic_gain" not in loop.layout and not loop.carries_gain
    flow = build(load_config(path, ["solver.compile=false", "extrapolation.update=flow",
                                    "solver.method=rk4_fused"]))
    M = loop.n_basis
    assert flow.loop.carries_gain and flow.loop.layout.size - loop.layout.size == 5 * M * M
    diag = loop.extrapolation_diagnostics(y)
    p = loop.layout.unpack(y)
    gain = loop.critic_gain(p)  # gamma(0), (B, N, M, M)
    assert torch.equal(gain, loop.critic.initial_gain_matrix(2))
    pts = loop.point_terms(p)
    rho = 1 + loop.critic.nu * torch.einsum("bpnm,bnml,bpnl->bpn", pts.regressor, gain, pts.regressor)
    expected = Extrapolation.rank_condition(pts.regressor, rho, loop.critic.mask)
    # lambda_min is found to eps ||A|| absolutely, ||A|| <= trace A = (1/P) sum_k ||omega^k||^2 / rho^k
    trace = (pts.regressor.pow(2).sum(-1) / rho).mean(1).max()
    torch.testing.assert_close(diag["rank_condition"], expected, rtol=0, atol=1e-12 * float(trace))
    torch.testing.assert_close(diag["gain_norm"], spectral_norm(gain), rtol=1e-12, atol=0)
    traj = Trajectory.from_states(loop, torch.zeros(1, dtype=y.dtype), y[None])
    trace = torch.diagonal(gain, dim1=-2, dim2=-1).sum(-1).numpy()
    np.testing.assert_array_equal(traj.critic_gain_trace[0], trace)
    smallest = loop.smallest_gain_eigenvalue(p)
    torch.testing.assert_close(smallest, loop.critic.smallest_gain_eigenvalue(gain), rtol=1e-12, atol=0)


def test_model_based_curves_are_logged(tmp_path):
    """A short run with extrapolation and the concurrent identifier writes the rank condition,
    the points' Bellman error, ||gamma||, the stack's lambda_min and the parameter error per
    agent; the parameter error starts at max |theta*| = 1 (theta_hat(0) = 0) and falls, and the
    rank condition goes from 0 to positive as the model is learnt."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from aci.api import run

    cfg = load_config(SINGLE, ["solver.compile=false", "identifier.kind=concurrent",
                               "solver.duration=0.3", "solver.chunk=0.1"])
    run(cfg, tmp_path, quiet=True, figures=False)
    acc = EventAccumulator(str(tmp_path), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for group in ("extrapolation/rank_condition", "extrapolation/bellman_error_rms",
                  "critic/gain_norm", "identifier/stack_min_eigenvalue",
                  "identifier/parameter_error"):
        assert f"{group}/agent_1" in tags, group
    error = [e.value for e in acc.Scalars("identifier/parameter_error/agent_1")]
    assert error[0] == pytest.approx(1.0) and error[-1] < 0.5 * error[0]
    # With theta_hat = 0 the model's F_hat = g u has no x1-component, so the x1^2 feature's
    # regressor vanishes at every point: the rank condition is 0 at first and holds once the
    # model has been learnt (a positive semi-definite matrix: never below rounding).
    rank = [e.value for e in acc.Scalars("extrapolation/rank_condition/agent_1")]
    assert min(rank) > -1e-9 and rank[0] < 1e-9 < rank[-1], rank


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["exact", "concurrent"])
def test_single_agent_learns_without_a_probe(kind):
    """configs/single_agent_extrapolation.yaml (no probe, Wc(0) = Wa(0) = 1): max |Wc - W*| <
    0.01 at t = 10 s with the true drift and with the concurrent model; the concurrent model's
    theta_hat is then within 0.01 of theta* too (seen: 5e-10 and 6e-4 in Wc)."""
    from aci.solver import run_simulation

    ex = _single([f"identifier.kind={kind}"])
    s = ex.config.solver
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=10.0, method=s.method,
                                step_size=s.step_size, record_every=0.1, compile=True)
    p = ex.loop.layout.unpack(result.states[-1])
    assert (p["critic_weights"][0, 0] - W_STAR).abs().max() < 0.01
    if kind == "concurrent":
        theta = torch.tensor([-1.0, 1.0, -0.5, -0.5], dtype=torch.float64)
        assert (p["theta_hat"][0, 0] - theta).abs().max() < 0.01


@pytest.mark.parametrize("threshold, moves", [(0.0, True), (1e9, False)])
def test_critic_waits_for_an_identified_model(threshold, moves):
    """With the concurrent model the critic is evaluated only once the agent's stack is full
    (2 windows of 0.1 s here) and its lambda_min reaches identifier.ready_eigenvalue: at 0 it
    moves after 0.2 s, at an unreachable 1e9 never. While it waits the agent keeps its policy:
    the critic is set to the actor's weights (which differ from the critic's initial ones here),
    so the actor stands still. (Before, the critic held its initial weights and the actor moved
    towards them: at 0.2 s Wa was 0.30 away from Wa(0), max abs.)"""
    from aci.solver import run_simulation

    start = [0.6, 1.2, 0.1]
    ex = _single(["identifier.kind=concurrent", "identifier.stack_size=2",
                  f"identifier.ready_eigenvalue={threshold}",
                  f"agents.1.actor.initial_weights={start}"])
    with torch.no_grad():
        result = run_simulation(ex.loop, ex.initial_state, duration=0.5, method="split_rk4",
                                step_size=1e-3, record_every=0.1)
    parts = [ex.loop.layout.unpack(y) for y in result.states]
    W = torch.stack([p["critic_weights"][0, 0] for p in parts])
    Wa = torch.stack([p["actor_weights"][0, 0] for p in parts])
    start = torch.tensor(start, dtype=W.dtype)
    assert all(torch.equal(W[k], start) for k in range(3))  # waiting: critic = policy
    assert torch.equal(Wa[2], start)  # the policy stood still for the 0.2 s wait
    assert (not torch.equal(W[-1], start)) == moves
    assert (not torch.equal(Wa[-1], start)) == moves


def _gain_law_reference(law, W, G, omega, delta, pw, pd, *, eta_c, eta_c2, nu, lam, beta, gamma_bar):
    """SPEC 9.3 (with its Correction) for one agent, in NumPy: Wc' and gamma' of ``law``.

    W (M,), G (M, M), omega (M,), delta scalar, pw (P, M), pd (P,)."""
    P = len(pd)
    rho = 1 + nu * omega @ G @ omega
    rho_k = 1 + nu * np.einsum("pm,ml,pl->p", pw, G, pw)
    w_dot = -G @ (eta_c * omega * delta / rho + eta_c2 / P * (pw * (pd / rho_k)[:, None]).sum(0))
    own = np.outer(omega, omega)
    pts = [np.outer(w, w) for w in pw]
    if law == "seed":
        return w_dot, eta_c * lam * G - G @ (eta_c * own / rho
                                             + eta_c2 / P * sum(a / r for a, r in zip(pts, rho_k, strict=True))) @ G
    if law == "scaled_forgetting":
        g_dot = beta * G - G @ (eta_c * own / rho**2
                                + eta_c2 / P * sum(a / r**2 for a, r in zip(pts, rho_k, strict=True))) @ G
    elif law == "authors_2016":
        g_dot = beta * G - G @ (own / rho**2) @ G
    else:  # authors_2018
        g_dot = beta * G - G @ (own / rho**2) @ G - sum(G @ (a / r**2) @ G for a, r in zip(pts, rho_k, strict=True)) / P
    return w_dot, g_dot if np.linalg.norm(G, 2) <= gamma_bar else np.zeros_like(G)


def test_every_gain_law_matches_an_independent_evaluation_of_spec_9_3():
    """One evaluation of Wc' and gamma' under each gain law, per agent (one law each on the
    five-agent network, padded features included), against a NumPy evaluation of SPEC 9.3's
    formulas: equal to rounding (1e-12 relative). The second scenario's gains lie above
    gamma_bar: every law but the seed's freezes them there."""
    from aci.critic import Critic

    ex = build(load_config(str(ROOT / "configs" / "five_agents.yaml"), ["solver.compile=false"]))
    basis = ex.loop.critic.basis
    laws = ["seed", "scaled_forgetting", "authors_2016", "authors_2018", "authors_2016"]
    gains = dict(eta_c=0.7, eta_c2=0.5, nu=0.005, forgetting=0.1, beta=3.0, gamma_bar=400.0)
    critic = Critic(basis, gain_law=laws, initial_gain=100.0, **gains)
    rng = np.random.default_rng(0)
    mask = critic.mask.numpy()  # (N, M)
    B, P, (N, M) = 2, 7, mask.shape
    omega = rng.normal(size=(B, N, M)) * mask
    pw = rng.normal(size=(B, P, N, M)) * mask
    delta, pd = rng.normal(size=(B, N)), rng.normal(size=(B, P, N))
    W = rng.normal(size=(B, N, M)) * mask
    A = rng.normal(size=(B, N, M, M))
    G = (A @ A.transpose(0, 1, 3, 2) + 50 * np.eye(M)) * mask[..., :, None] * mask[..., None, :]
    G[1] *= 20  # above gamma_bar = 400
    w_dot, g_dot, _, _ = critic.extrapolated_derivatives(*(torch.as_tensor(a) for a in (W, G, omega, delta, pw, pd)))
    for b in range(B):
        for i, law in enumerate(laws):
            ref_w, ref_g = _gain_law_reference(
                law, W[b, i], G[b, i], omega[b, i], delta[b, i], pw[b, :, i], pd[b, :, i],
                eta_c=0.7, eta_c2=0.5, nu=0.005, lam=0.1, beta=3.0, gamma_bar=400.0)
            np.testing.assert_allclose(w_dot[b, i].numpy(), ref_w, rtol=1e-12, atol=1e-12 * np.abs(ref_w).max())
            np.testing.assert_allclose(g_dot[b, i].numpy(), ref_g, rtol=1e-12,
                                       atol=1e-12 * max(np.abs(ref_g).max(), 1.0))
            assert (b == 1 and law != "seed") == (not ref_g.any()), (b, law)


AUTHORS = str(ROOT / "configs" / "single_agent_authors.yaml")


def _authors_error(duration, overrides=()):
    """||Wc(t) - W*|| at t = duration in the authors' single-agent setting (SPEC 9.3)."""
    ex = build(load_config(AUTHORS, ["solver.compile=false", *overrides]))
    r = ex.simulate(duration=duration, record_every=duration, chunk=duration)
    assert torch.isnan(r.diverged_at).all(), r.divergence
    wc = ex.loop.layout.unpack(r.states[-1])["critic_weights"][0, 0]
    return float(torch.linalg.vector_norm(wc - W_STAR))


def test_authors_single_agent_setting_reaches_the_optimum_by_2_s():
    """SPEC 9.3's claim, in aci: the authors' gains, x(0) = [-1, -1], the exact model, their 2016
    gain law, extrapolation at the 5 x 5 grid on [-2, 2]^2: ||Wc(2 s) - W*|| <= 1e-3 (measured
    1.5e-4, the same to 3 digits at 1 ms). RK4 at 5 ms to keep the test fast: the stiffest rate is
    about eta_c2 / nu = 100 1/s, so h lambda = 0.5, inside RK4's stability region (2.78). (On the
    grid scaled_forgetting passes too, 7.9e-5; the random points below tell the laws apart.)"""
    assert _authors_error(2.0, ["solver.step_size=5e-3"]) <= 1e-3


@pytest.mark.slow
def test_authors_single_agent_setting_reaches_the_optimum_at_random_points_by_3_s():
    """The same with 25 fixed random points in the box [-2, 2]^2: within 1e-3 by 3 s (measured
    7.7e-5; scaled_forgetting, with its eta factors, ends 0.45 away on these points)."""
    assert _authors_error(3.0, ["solver.step_size=5e-3", "extrapolation.points=fixed"]) <= 1e-3


def test_every_registered_point_set_keeps_the_contract():
    """Each file of aci/points registered in POINT_SETS (docs/architecture.md#add-a-point-set):
    a PointSet whose offsets are (P, N, n) in [-1, 1], the same for the same key, and whose
    ``redraws``/``follows_state`` drive the Extrapolation as the point sets did by name."""
    from aci.extrapolation import POINT_SETS, Extrapolation, point_set_class
    from aci.points import PointSet

    assert set(POINT_SETS) >= {"fixed", "around_state", "grid"}
    for name in POINT_SETS:
        cls = point_set_class(name)
        assert issubclass(cls, PointSet), name
        n_points = 16 if name == "grid" else 7  # grid: 2^4 nodes for N n = 4 components
        ps = cls(n_points, 2, 2, seed=3)
        xi = ps.offsets(1, 5)
        assert xi.shape == (n_points, 2, 2) and np.abs(xi).max() <= 1.0, name
        assert np.array_equal(xi, ps.offsets(1, 5)), name
        ext = Extrapolation(2, 2, n_points=n_points, box=0.5, points=name, seed=3)
        x = torch.ones(1, 2, 2, dtype=torch.float64)
        offsets = ext.draws(1, 0)
        X = ext.points(x, offsets)
        assert torch.allclose(X - (x[:, None] if cls.follows_state else 0), 0.5 * offsets.transpose(1, 2))
        assert (ext.redraw(offsets, 1) is offsets) == (not cls.redraws), name
    assert point_set_class("around_state").redraws and point_set_class("around_state").follows_state
    assert not point_set_class("fixed").redraws and not point_set_class("grid").follows_state


def test_the_points_taken_in_blocks_give_the_same_least_squares(monkeypatch):
    """Beyond ``POINT_BLOCK`` agents times points the evaluation sums the normal
    equations of blocks of points; the critic weights equal those of all points at once to
    rounding (the sums over the points in another order; the five-agent fit is well conditioned)."""
    import aci.closed_loop as closed_loop

    path = ROOT / "configs" / "five_agents_extrapolation.yaml"
    ex = build(load_config(path, ["solver.compile=false", "scenarios.count=2"]))
    parts = ex.loop.layout.unpack(ex.initial_state)
    whole = ex.loop.evaluate_at_points(parts)
    monkeypatch.setattr(closed_loop, "POINT_BLOCK", 60)  # blocks of 12 points: 12, 12, 12, 12, 2
    blocked = ex.loop.evaluate_at_points(parts)
    assert not torch.equal(blocked, whole)
    torch.testing.assert_close(blocked, whole, rtol=1e-10, atol=1e-12 * float(whole.abs().max()))
