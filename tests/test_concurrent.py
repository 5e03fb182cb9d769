"""The concurrent identifier of SPEC 9.4: regressors, ICL stack entries, the stack's replacement
rule, convergence of theta_hat, resume, and its config. float64, fixed seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import ROOT
from test_resume import assert_same_trajectory, stop_after

from aci.api import run
from aci.checkpoint import CHECKPOINT, Checkpoint
from aci.config import ConfigError, load_config
from aci.dynamics import ControlAffine, LinearAgent, PaperAgent
from aci.experiment import build
from aci.identifier import ConcurrentIdentifier
from aci.solver import run_simulation
from aci.trajectory import Trajectory
from aci.validate import validate

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
CONCURRENT = ["identifier.kind=concurrent"]
# A cheap loop for the ICL checks: the critic slowed (eta_c / nu = 40 /s) so that RK4 at
# h = 1e-2 is well inside its stability region and in its asymptotic (fourth-order) regime.
CHEAP = [*CONCURRENT, "agents.1.critic.eta_c=0.2", "solver.record_every=0.01"]


def theta_star(loop):
    return loop.dynamics.true_parameters().to(torch.float64)


# ------------------------------------------------------------------ regressors
@pytest.mark.parametrize("dynamics", [
    PaperAgent(),
    LinearAgent([[0.3, -1.2, 0.5], [2.0, 0.1, -0.7], [0.0, 1.5, -2.2]], [[1.0], [0.0], [0.5]]),
    LinearAgent(torch.randn(4, 2, 2, generator=torch.Generator().manual_seed(1),
                            dtype=torch.float64), torch.ones(2, 1)),  # per-agent A
])
def test_regressor_times_true_parameters_is_the_drift(dynamics):
    gen = torch.Generator().manual_seed(0)
    x = 3 * torch.randn(7, 4, dynamics.n_states, generator=gen, dtype=torch.float64)
    Y = dynamics.regressor(x)
    assert Y.shape == (7, 4, dynamics.n_states, dynamics.n_parameters)
    theta = dynamics.true_parameters()
    model = (Y @ theta[..., None])[..., 0]
    # the same products and sums as the drift, term for term: equal to rounding
    torch.testing.assert_close(model, dynamics.drift(x), rtol=0, atol=1e-14)


def test_a_model_without_regressor_says_so():
    class Plain(ControlAffine):
        n_states, n_inputs = 1, 1

        def drift(self, x):
            return -x

    with pytest.raises(NotImplementedError, match="Plain offers no regressor"):
        Plain().regressor(torch.zeros(1, 1, 1))
    with pytest.raises(NotImplementedError, match="Plain offers no regressor"):
        ConcurrentIdentifier(Plain(), 1)


# ------------------------------------------------------------------ ICL entries
def _run(overrides, duration, step):
    cfg = load_config(SINGLE, [*overrides, f"solver.step_size={step}", f"solver.duration={duration}"])
    exp = build(cfg)
    res = run_simulation(exp.loop, exp.initial_state, duration=duration, method="rk4",
                         step_size=step, record_every=0.01, chunk=duration)
    return exp.loop, res


def test_icl_entries_hold_theta_star_and_converge_at_fourth_order():
    """``dint - Yint theta*`` integrates ``f(x) - Y(x) theta* = 0`` at every Runge-Kutta stage,
    so each entry holds the identity to rounding, whatever the step. The entries themselves
    (the integrals over the computed trajectory) converge at RK4's fourth order: halving the
    step divides the difference of successive entries by ~16."""
    entries = []
    # Two windows of 0.1 s from x(0) = [3, -1]. The ratios of successive differences, measured:
    # 38 at (5e-3, 2.5e-3, 1.25e-3), 14.1 at (2.5e-3, 1.25e-3, 6.25e-4): asymptotic from there.
    for step in (2.5e-3, 1.25e-3, 6.25e-4):
        loop, res = _run([*CHEAP, "identifier.window=0.1", "identifier.stack_size=4"], 0.2, step)
        p = loop.layout.unpack(res.states[-1])
        assert float(p["stack_count"][0, 0]) == 2
        Yint, dint = p["stack_regressor"][0, 0, :2], p["stack_data"][0, 0, :2]  # (2, n, p), (2, n)
        residual = (dint - Yint @ theta_star(loop)).abs().max()
        assert float(residual) < 1e-14 * max(1.0, float(dint.abs().max())) * 100
        assert float(Yint.flatten(-2).abs().amax(-1).min()) > 1e-2  # no entry is trivial
        entries.append(torch.cat([Yint.flatten(), dint.flatten()]))
    coarse = (entries[0] - entries[1]).abs().max()
    fine = (entries[1] - entries[2]).abs().max()
    assert 12 < float(coarse / fine) < 20, float(coarse / fine)


def test_filled_count_and_window_restarts():
    """Windows of 0.05 s, a stack of 3: after window w the count is min(w, 3); the slots past
    the count stay empty; the accumulators restart at every window end."""
    loop, res = _run([*CHEAP, "identifier.window=0.05", "identifier.stack_size=3"], 0.25, 1e-2)
    for w in range(6):
        p = loop.layout.unpack(res.states[5 * w])  # records every 0.01 s
        count = min(w, 3)
        assert float(p["stack_count"][0, 0]) == count
        assert bool((p["stack_regressor"][0, 0, count:] == 0).all())
        assert bool((p["stack_regressor"][0, 0, :count].abs().sum(dim=(-1, -2)) > 0).all())
        assert bool((p["icl_regressor"] == 0).all()) and bool((p["icl_input"] == 0).all())
        assert torch.equal(p["icl_start"], p["x"])
    mid = loop.layout.unpack(res.states[2])
    assert bool((mid["icl_regressor"] != 0).any())


# ------------------------------------------------------------------ the stack's rule
def _brute_force(Ys, ds, count, Ynew, dnew, sizes):
    """The replacement rule, entry by entry, in NumPy."""
    Ys, ds, count = Ys.copy(), ds.copy(), count.copy()
    outcomes = []
    for b in range(Ys.shape[0]):
        for i in range(Ys.shape[1]):
            M = sizes[i]
            c = int(count[b, i])
            if c < M:
                Ys[b, i, c], ds[b, i, c] = Ynew[b, i], dnew[b, i]
                count[b, i] += 1
                outcomes.append("fill")
                continue
            info = lambda stack: sum(Y.T @ Y for Y in stack)  # noqa: E731
            now = np.linalg.eigvalsh(info(Ys[b, i, :M]))[0]
            best, best_value = None, -math.inf
            for j in range(M):
                trial = Ys[b, i, :M].copy()
                trial[j] = Ynew[b, i]
                value = np.linalg.eigvalsh(info(trial))[0]
                if value > best_value:
                    best, best_value = j, value
            if best_value > now:
                Ys[b, i, best], ds[b, i, best] = Ynew[b, i], dnew[b, i]
                outcomes.append("replace")
            else:
                outcomes.append("drop")
    return Ys, ds, count, outcomes


def test_stack_replacement_rule_matches_a_brute_force_loop():
    sizes = (5, 3)
    ident = ConcurrentIdentifier(PaperAgent(), 2, stack_size=sizes)
    rng = np.random.default_rng(3)
    B, M, n, p = 40, 5, 2, 4
    Ys = rng.normal(size=(B, 2, M, n, p))
    Ys[:, 1, 3:] = 0  # agent 2 holds 3 slots
    count = rng.integers(3, 6, size=(B, 2)).astype(float)
    count[:, 1] = np.minimum(count[:, 1], 3)
    count[:8] = [[2, 1]]  # some stacks still filling
    for b in range(B):
        for i in range(2):
            Ys[b, i, int(count[b, i]):] = 0
    ds = rng.normal(size=(B, 2, M, n)) * (Ys.sum(-1) != 0)
    scale = np.where(np.arange(B) % 2 == 0, 2.0, 1e-3)[:, None, None, None]  # big and tiny
    Ynew, dnew = scale * rng.normal(size=(B, 2, n, p)), rng.normal(size=(B, 2, n))
    want = _brute_force(Ys, ds, count, Ynew, dnew, sizes)
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    got = ident.offer(t(Ys), t(ds), t(count), t(Ynew), t(dnew))
    for g, w in zip(got, want[:3], strict=True):
        np.testing.assert_array_equal(g.numpy(), w)
    assert {"fill", "replace", "drop"} <= set(want[3])  # every branch of the rule is exercised


def test_only_filled_entries_enter_the_parameter_law():
    ident = ConcurrentIdentifier(PaperAgent(), 1, stack_size=4)
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(1, 1, 2, generator=gen, dtype=torch.float64)
    state = ident.initial_state(x + 0.1)
    state["theta_hat"] = torch.randn(1, 1, 4, generator=gen, dtype=torch.float64)
    state["stack_regressor"][..., :2, :, :] = torch.randn(1, 1, 2, 2, 4, generator=gen,
                                                          dtype=torch.float64)
    state["stack_data"][..., :2, :] = torch.randn(1, 1, 2, 2, generator=gen, dtype=torch.float64)
    state["stack_count"][:] = 2
    u = torch.zeros(1, 1, 1, dtype=torch.float64)
    clean = ident.derivatives(x, u, u, state)[1]["theta_hat"]
    state["stack_regressor"][..., 2:, :, :] = 7.0  # stale data past the count
    state["stack_data"][..., 2:, :] = -3.0
    assert torch.equal(ident.derivatives(x, u, u, state)[1]["theta_hat"], clean)


def test_authors_parameter_law_matches_spec_9_4():
    """``parameter_update: authors`` against a NumPy evaluation of SPEC 9.4's authors' variant:
    no ``Gamma_theta Y' xtilde`` term (xtilde is nonzero here, so a leftover term would show),
    the stack's sum over its 3 filled entries divided by 3 (not M = 5), the entries read as window
    means ``Yint / Delta``, ``dint / Delta`` (Delta = 0.2): equal to rounding. An empty stack gives
    ``theta' = 0``."""
    delta = 0.2
    ident = ConcurrentIdentifier(PaperAgent(), 1, stack_size=5, window=delta, gamma_theta=20.0,
                                 k_theta=30.0, parameter_update="authors")
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(1, 1, 2, generator=gen, dtype=torch.float64)
    state = ident.initial_state(x + 0.3)  # xtilde = -0.3
    u = torch.zeros(1, 1, 1, dtype=torch.float64)
    assert not ident.derivatives(x, u, u, state)[1]["theta_hat"].any()
    state["theta_hat"] = torch.randn(1, 1, 4, generator=gen, dtype=torch.float64)
    state["stack_regressor"][...] = torch.randn(1, 1, 5, 2, 4, generator=gen, dtype=torch.float64)
    state["stack_data"][...] = torch.randn(1, 1, 5, 2, generator=gen, dtype=torch.float64)
    state["stack_count"][:] = 3
    got = ident.derivatives(x, u, u, state)[1]["theta_hat"][0, 0].numpy()
    Ys, ds = state["stack_regressor"][0, 0, :3].numpy(), state["stack_data"][0, 0, :3].numpy()
    theta = state["theta_hat"][0, 0].numpy()
    want = 30.0 * 20.0 * sum((Y / delta).T @ (d / delta - (Y / delta) @ theta) for Y, d in zip(Ys, ds, strict=True)) / 3
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13 * np.abs(want).max())


# ------------------------------------------------------------------ convergence
def test_concurrent_term_alone_converges_exponentially_with_exact_data():
    """Stack entries with exact derivatives ``d_j = Y_j theta*`` and ``xtilde = 0``: the law is
    ``theta' = -c S (theta - theta*)``, ``c = gamma_theta k_theta / M``, ``S = sum Y_j' Y_j``,
    whose solution is ``expm(-c S t) (theta(0) - theta*)``, decaying at least as
    ``exp(-c lambda_min(S) t)``. RK4 on it with ``c lambda_max(S) h <= 0.5`` (the fast mode,
    which dies out, well inside the stability region; the slow mode at ``c lambda_min h ~ 0.01``,
    error ~ 1e-12 relative)."""
    dyn = PaperAgent()
    ident = ConcurrentIdentifier(dyn, 1, stack_size=6, initial_parameters=[1.0, 0, 0, 2.0])
    gen = torch.Generator().manual_seed(8)
    xs = torch.randn(6, 2, generator=gen, dtype=torch.float64)
    Ys = dyn.regressor(xs)  # (6, 2, 4)
    theta_true = dyn.true_parameters()
    x = torch.tensor([[[0.3, -0.2]]], dtype=torch.float64)
    state = ident.initial_state(x)
    state["stack_regressor"][0, 0] = Ys
    state["stack_data"][0, 0] = Ys @ theta_true
    state["stack_count"][:] = 6
    u = torch.zeros(1, 1, 1, dtype=torch.float64)

    def rate(theta):
        return ident.derivatives(x, u, u, dict(state, theta_hat=theta, xhat=x))[1]["theta_hat"]

    S = torch.einsum("jdp,jdq->pq", Ys, Ys)
    c = 20.0 * 30.0 / 6
    low, high = (float(v) for v in torch.linalg.eigvalsh(S)[[0, -1]])
    T = 10 / (c * low)
    n_steps = math.ceil(T * c * high / 0.5)
    theta, h = state["theta_hat"].clone(), T / n_steps
    for _ in range(n_steps):
        k1 = rate(theta)
        k2 = rate(theta + h / 2 * k1)
        k3 = rate(theta + h / 2 * k2)
        k4 = rate(theta + h * k3)
        theta = theta + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    exact = theta_true + torch.linalg.matrix_exp(-c * S * T) @ (state["theta_hat"][0, 0] - theta_true)
    torch.testing.assert_close(theta[0, 0], exact, rtol=0, atol=1e-10)
    error0 = (state["theta_hat"][0, 0] - theta_true).norm()
    bound = error0 * math.exp(-c * low * T)  # exp(-10)
    assert float((theta[0, 0] - theta_true).norm()) <= float(bound) * (1 + 1e-6)


def test_theta_hat_converges_on_the_single_agent_with_the_probe():
    """configs/single_agent.yaml with the concurrent identifier, the probe on, RK4 1e-3 and the
    authors' gains (k = 10, Gamma = 20 I, k_theta = 30, M = 30, windows of 0.1 s): the error
    max |theta_hat - theta*| is 0.20 at 1 s and 1.4e-3 at 2 s (measured)."""
    loop, res = _run(CONCURRENT, 2.0, 1e-3)
    err = lambda k: float((loop.layout.unpack(res.states[k])["theta_hat"][0, 0]  # noqa: E731
                           - theta_star(loop)).abs().max())
    assert err(100) > 0.05  # at 1 s: still learning (the test is not trivially passed)
    assert err(200) < 0.01
    assert float(loop.layout.unpack(res.states[-1])["stack_count"][0, 0]) == 20


def test_least_squares_solves_the_stack():
    """``least_squares``: with exact data ``d_j = Y_j theta*`` the solution is ``theta*`` to
    rounding over ``lambda_min`` even for a nearly singular stack (entries on a line ``x2 = 3 x1``
    plus 1e-3 off it: cond(S) ~ 1e8, so rounding ~ 1e-16 * 1e8; a ridge of 1e-12 trace(S) / p
    towards theta(0), tried first, was 9e-4 off here), it equals numpy's lstsq on noisy data,
    and an empty stack, or a direction no entry excites, leaves ``theta`` where it is."""
    dyn = PaperAgent()
    gen = torch.Generator().manual_seed(3)
    s = torch.randn(8, 1, generator=gen, dtype=torch.float64)
    xs = torch.cat([s, 3 * s + 1e-3 * torch.randn(8, 1, generator=gen, dtype=torch.float64)], -1)
    Ys = dyn.regressor(xs)[None, None]  # (1, 1, 8, 2, 4)
    theta_true = dyn.true_parameters()
    theta0 = torch.tensor([[[5.0, -5.0, 5.0, -5.0]]], dtype=torch.float64)
    S = ConcurrentIdentifier.stack_information(Ys)[0, 0]
    assert float(torch.linalg.cond(S)) > 1e7  # the stack is nearly singular
    solved = ConcurrentIdentifier.least_squares(Ys, Ys @ theta_true, theta0)
    torch.testing.assert_close(solved[0, 0], theta_true, rtol=0, atol=1e-6)
    random = dyn.regressor(torch.randn(8, 2, generator=gen, dtype=torch.float64))[None, None]
    noisy = random @ theta_true + 0.01 * torch.randn(1, 1, 8, 2, generator=gen, dtype=torch.float64)
    lstsq = np.linalg.lstsq(random[0, 0].reshape(16, 4).numpy(), noisy[0, 0].reshape(16).numpy(),
                            rcond=None)[0]
    torch.testing.assert_close(ConcurrentIdentifier.least_squares(random, noisy, theta0)[0, 0],
                               torch.from_numpy(lstsq), rtol=0, atol=1e-9)
    empty = torch.zeros_like(Ys)
    assert torch.equal(ConcurrentIdentifier.least_squares(empty, empty[..., 0], theta0), theta0)
    # x2 = 0 everywhere: the second and fourth parameters multiply x2, so nothing pins them
    flat = dyn.regressor(torch.cat([s, torch.zeros_like(s)], -1))[None, None]
    partial = ConcurrentIdentifier.least_squares(flat, flat @ theta_true, theta0)[0, 0]
    torch.testing.assert_close(partial[[0, 2]], theta_true[[0, 2]], rtol=0, atol=1e-12)
    assert partial[[1, 3]].tolist() == theta0[0, 0, [1, 3]].tolist()


@pytest.mark.parametrize("update", ["gradient", "least_squares"])
def test_least_squares_update_identifies_theta_at_the_first_window_ends(update):
    """The single agent without a probe, RK4 1e-3, windows of 0.1 s: the ICL identity holds at
    every stage (the test above), so after two windows (4 equations, 4 unknowns) the stack's
    least-squares solution is ``theta*`` to rounding over ``lambda_min`` (measured 4e-14 at 0.2 s)
    and ``theta_hat`` holds between window ends. The authors' flow (``gradient``) is still far
    off then (0.38 at 0.3 s), which is what the option is for."""
    loop, res = _run([*CONCURRENT, "probe.amplitude=0",
                      f"identifier.parameter_update={update}"], 0.3, 1e-3)
    theta = torch.stack([loop.layout.unpack(y)["theta_hat"][0, 0] for y in res.states])
    error = (theta - theta_star(loop)).abs().amax(-1)
    if update == "least_squares":
        assert float(error[20]) < 1e-9 and float(error[30]) < 1e-9
        assert torch.equal(theta[21], theta[29])  # held between the window ends at 0.2 and 0.3 s
        assert float(error[10]) > 0.1  # one window (2 equations) cannot pin 4 parameters
    else:
        assert float(error[30]) > 0.05


# ------------------------------------------------------------------ resume
@pytest.mark.parametrize("update", ["gradient", "least_squares", "authors"])
def test_interrupted_and_resumed_equals_uninterrupted_with_the_concurrent_identifier(tmp_path,
                                                                                    update):
    """Windows of 0.02 s and a stack of 3: the stack fills and then replaces within the 0.12 s;
    the interruption at 0.05 s falls inside a window, so the accumulators are mid-way. The
    authors' law reads the entries as window means, whose rate at x(0) = [3, -1] with k_theta = 30
    is about k_theta gamma_theta lambda_max(Y' Y) ~ 600 * 69 = 4e4 1/s, beyond RK4 at 1 ms: it
    runs with k_theta = 0.3 here."""
    slow = ["identifier.k_theta=0.3"] if update == "authors" else []
    cfg = load_config(SINGLE, [*CONCURRENT, *slow, "identifier.window=0.02", "identifier.stack_size=3",
                               f"identifier.parameter_update={update}",
                               "solver.duration=0.12", "solver.step_size=1e-3",
                               "solver.chunk=0.02", "solver.checkpoint_every=1",
                               "solver.compile=false"])
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(cfg, whole, quiet=True, figures=False)
    summary = run(cfg, part, quiet=True, figures=False, stop=stop_after(5)).summary
    assert summary["status"] == "interrupted"
    assert Checkpoint.load(part / CHECKPOINT).record_index == 5
    summary = run(cfg, part, quiet=True, figures=False, resume=True).summary
    assert summary["status"] == "complete"
    assert_same_trajectory(whole, part)


# ------------------------------------------------------------------ config
@pytest.mark.parametrize("override, field", [
    ("identifier.gain=0", "identifier.gain"),
    ("identifier.gamma_theta=-1", "identifier.gamma_theta"),
    ("identifier.k_theta=.inf", "identifier.k_theta"),
    ("identifier.stack_size=0", "identifier.stack_size"),
    ("identifier.stack_size=2.5", "identifier.stack_size"),
    ("identifier.window=0.0015", "identifier.window"),
    ("identifier.window=0", "identifier.window"),
    ("identifier.initial_parameters=[1, 2, 3]", "identifier.initial_parameters"),
    ("identifier.initial_parameters=[[1, 2], [3, 4]]", "identifier.initial_parameters"),
    ("identifier.initial_parameters=abc", "identifier.initial_parameters"),
    ("identifier.parameter_update=newton", "identifier.parameter_update"),
])
def test_config_errors_name_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        validate(load_config(SINGLE, [*CONCURRENT, "solver.step_size=1e-3", override]))


def test_config_builds_the_concurrent_identifier():
    cfg = load_config(SINGLE, [*CONCURRENT, "identifier.initial_parameters=[-1, 1, 0, 0]",
                               "identifier.stack_size=7", "identifier.window=0.05"])
    exp = build(cfg)
    ident = exp.loop.identifier
    assert isinstance(ident, ConcurrentIdentifier)
    assert ident.stack_sizes == (7,) and ident.window == (0.05,)
    p = exp.loop.layout.unpack(exp.initial_state)
    assert p["theta_hat"].tolist() == [[[-1.0, 1.0, 0.0, 0.0]]]
    assert [e.name for e in exp.loop.events()] == ["gain_reset", "concurrent_stack"]
    linear = load_config(SINGLE, [*CONCURRENT, "dynamics.kind=linear",
                                  "dynamics.A=[[0, 1], [-1, -1]]", "dynamics.B=[[0], [1]]",
                                  "identifier.initial_parameters=[0, 1, -1, -1]"])
    validate(linear)
    with pytest.raises(ConfigError, match="expected a scalar or 4 numbers"):
        validate(load_config(SINGLE, [*CONCURRENT, "dynamics.kind=linear",
                                      "dynamics.A=[[0, 1], [-1, -1]]", "dynamics.B=[[0], [1]]",
                                      "identifier.initial_parameters=[0, 1, -1]"]))


def test_drift_models_off_the_trajectory():
    """``drift_model(X, state)`` (B, P, N, n): the true drift, ``Y(X) theta_hat`` and the DNN's
    network part, each against its formula evaluated point by point."""
    from aci.identifier import DynamicNeuralIdentifier, ExactIdentifier

    dyn = PaperAgent()
    gen = torch.Generator().manual_seed(11)
    B, P, N = 2, 5, 3
    X = torch.randn(B, P, N, 2, generator=gen, dtype=torch.float64)
    x0 = torch.randn(B, N, 2, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(ExactIdentifier(dyn).drift_model(X, {}), dyn.drift(X),
                               rtol=0, atol=0)
    ident = ConcurrentIdentifier(dyn, N)
    state = ident.initial_state(x0)
    state["theta_hat"] = torch.randn(B, N, 4, generator=gen, dtype=torch.float64)
    dnn = DynamicNeuralIdentifier(dyn, N)
    dnn_state = dnn.initial_state(x0, gen)
    got, got_dnn = ident.drift_model(X, state), dnn.drift_model(X, dnn_state)
    assert got.shape == got_dnn.shape == (B, P, N, 2)
    for b, k, i in np.ndindex(B, P, N):
        x = X[b, k, i]
        torch.testing.assert_close(got[b, k, i], dyn.regressor(x) @ state["theta_hat"][b, i])
        W, V = dnn_state["identifier_W"][b, i], dnn_state["identifier_V"][b, i]
        s = torch.cat([torch.sigmoid(V.T @ x), torch.ones(1, dtype=torch.float64)])
        torch.testing.assert_close(got_dnn[b, k, i], W.T @ s)
    with_theta_star = dict(state, theta_hat=dyn.true_parameters().expand(B, N, 4))
    torch.testing.assert_close(ident.drift_model(X, with_theta_star), dyn.drift(X),
                               rtol=0, atol=1e-14)


@pytest.mark.slow
def test_compiled_stack_event_equals_eager():
    """With windows of 0.01 s and a stack of 3 the stack fills and replaces within 0.1 s; the
    compiled steps (``rk4_fused``, many per call) between the stack updates, which run eagerly
    between calls, give the eager numbers bit for bit."""
    from aci.solver import Integrator

    cfg = load_config(SINGLE, [*CONCURRENT, "identifier.window=0.01", "identifier.stack_size=3",
                               "solver.step_size=1e-3"])
    exp = build(cfg)
    out = [Integrator(exp.loop, method="rk4_fused", step_size=1e-3, compile=c)(
        exp.initial_state, 0.0, 0.1) for c in (False, True)]
    assert float(exp.loop.layout.unpack(out[1])["stack_count"][0, 0]) == 3
    assert torch.equal(out[0], out[1])


# ------------------------------------------------------------------ run directory
def test_theta_hat_and_its_error_are_in_the_summary_and_the_trajectory(tmp_path):
    """SPEC 9.4's ``theta_hat`` reaches ``summary.json`` (per agent, its final value and
    ``||theta_hat - theta*||``) and ``trajectory.npz`` (every record), read back from the state
    the checkpoint holds; without the concurrent identifier neither field exists."""
    cfg = load_config(SINGLE, [*CONCURRENT, "identifier.window=0.02", "identifier.stack_size=3",
                               "identifier.parameter_update=least_squares",
                               "solver.duration=0.1", "solver.step_size=1e-3",
                               "solver.compile=false", "log.tensorboard=false"])
    summary = run(cfg, tmp_path / "run", quiet=True, figures=False).summary
    traj = Trajectory.load(tmp_path / "run" / "trajectory.npz")
    loop = build(cfg).loop
    final = loop.layout.unpack(Checkpoint.load(tmp_path / "run" / CHECKPOINT).state)["theta_hat"]
    truth = theta_star(loop).numpy()
    assert traj.theta_hat.shape == (len(traj), 1, 1, 4)
    np.testing.assert_array_equal(traj.theta_hat[-1, 0], final[0].numpy())
    np.testing.assert_array_equal(traj.parameter_error,
                                  np.linalg.norm(traj.theta_hat - truth, axis=-1))
    (agent,) = summary["agents"]
    assert agent["theta_hat"] == final[0, 0].tolist()
    assert agent["parameter_error"] == float(np.linalg.norm(final[0, 0].numpy() - truth))
    # theta_hat(0) = 0; the least-squares windows identify theta* (to rounding) by 0.1 s
    assert traj.parameter_error[0, 0, 0] == pytest.approx(float(np.linalg.norm(truth)), rel=1e-12)
    assert agent["parameter_error"] < 1e-6

    exact = run(load_config(SINGLE, ["solver.duration=0.02", "solver.compile=false",
                                     "log.tensorboard=false"]),
                tmp_path / "exact", quiet=True, figures=False).summary
    assert "theta_hat" not in exact["agents"][0] and "parameter_error" not in exact["agents"][0]
    with np.load(tmp_path / "exact" / "trajectory.npz") as data:
        assert "theta_hat" not in data.files and "parameter_error" not in data.files
