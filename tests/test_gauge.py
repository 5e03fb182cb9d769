"""The optimality gauge (SPEC 10) against known answers: the single agent's optimum (SPEC 5), the
Lyapunov/Riccati oracle on linear networks, step halving, and the CLI's errors.

The shooting checks are marked slow (``pytest -m slow tests/test_gauge.py``): each is an L-BFGS
optimisation through eager RK4 (15-20 gradient evaluations of a few hundred steps, ~20-40 s of
CPU each); the default suite keeps the cheap ones (CLI, validation, instability, the policy path).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import ROOT, rk4_config
from test_oracle import CHAIN, CYCLE, linear_config, random_weights

from aci.config import load_config
from aci.experiment import build
from aci.gauge import FrozenNetwork, GaugeSettings, ShootingGrid, _json_safe, format_table, gauge, main
from aci.oracle import LinearNetwork

# The single agent's closed loop at W* decays at rate ~1 (tail fraction ~1e-13 at 12 s); RK4 at
# 0.05 s puts J within 1.5e-5 of V* (seen), and pieces of 0.1 s over 6 s leave J^BR 1e-4 to
# 2.3e-4 above V* (seen).
SINGLE_GRID = ShootingGrid(horizon=12.0, step=0.05, control_horizon=6.0, control_step=0.1)
W_STAR = [0.5, 1.0, 0.0]
X0 = [[3.0, -1.0], [-1.0, -1.0], [1.0, 2.0]]


@pytest.fixture(scope="module")
def single_agent():
    """One gauge call, six scenarios: three x(0) frozen at W* + 0.3, the same three at W*."""
    ex = build(load_config(ROOT / "configs" / "single_agent.yaml"))
    x0 = torch.tensor(X0 * 2)[:, None, :]
    w_star = torch.tensor(W_STAR)
    W = torch.stack([w_star + 0.3] * 3 + [w_star] * 3)[:, None, :]
    report = gauge(ex.loop, x0, W, W, GaugeSettings(SINGLE_GRID, max_iterations=40,
                                                    compile=False))
    v_star = 0.5 * x0[:, 0, 0] ** 2 + x0[:, 0, 1] ** 2  # SPEC 5
    return report, v_star.numpy()


@pytest.mark.slow
def test_single_agent_best_response_is_the_optimum(single_agent):
    """Alone, the best response to nobody is the optimum: J^BR = V*(x0) within 0.2%."""
    report, v_star = single_agent
    for s in range(3):
        a = report["scenarios"][s]["agents"][0]
        assert a["stabilised"]
        assert a["gap"] > 1e-3 * a["J"]  # W* + 0.3 is measurably worse
        # J^BR >= J* = V* up to the integration error (<= 5e-5 relative, test below).
        assert a["J_BR"] > v_star[s] * (1 - 5e-5)
        assert abs(a["J_BR"] - v_star[s]) < 2e-3 * v_star[s], (a["J_BR"], v_star[s])


@pytest.mark.slow
def test_single_agent_at_the_optimum_has_no_gap(single_agent):
    report, v_star = single_agent
    for s in range(3, 6):
        a = report["scenarios"][s]["agents"][0]
        assert a["relative_gap"] < 1e-4
        # The frozen W* policy's cost is V*(x0). RK4 at 0.05 s: seen 1.5e-5 relative from
        # [3, -1] (8.5e-7 at 0.025 s: the 16x of a fourth-order method), 3e-6 from the others.
        assert abs(a["J"] - v_star[s]) < 5e-5 * v_star[s]


@pytest.mark.slow
def test_tail_is_reported_and_small(single_agent):
    report, _ = single_agent
    for sc in report["scenarios"]:
        assert sc["tail_below_tolerance"] and sc["max_tail_fraction"] < 1e-6
        assert sc["linearised_max_real_part"] < 0


@pytest.mark.slow
def test_hjb_residual_vanishes_only_at_the_optimum(single_agent):
    """SPEC 7: at W* with the true drift the HJB residual is zero at every state (rounding)."""
    report, _ = single_agent
    for s in range(3):
        assert report["scenarios"][s]["agents"][0]["hjb_residual_rms"] > 0.1
    for s in range(3, 6):
        a = report["scenarios"][s]["agents"][0]
        assert a["hjb_residual_max"] < 1e-12 * max(1.0, a["hjb_cost_rms"])
    assert report["settings"]["cloud"]["scale"] == 0.5


# ----------------------------------------------------------------------------- linear networks
A_DAMPED = [[0.0, 1.0], [-1.0, -2.0]]  # eigenvalues -1, -1: short tails
LINEAR_GRID = ShootingGrid(horizon=16.0, step=0.05, control_horizon=6.0, control_step=0.1)


# Seeds of frozen weights (scale 0.6) whose loops are stable: max Re -0.67 (chain), -0.46 (cycle;
# its seed 0 has +0.06).
SEEDS = {"chain": 0, "cycle": 2}
# The halving check's grid: pieces of 0.04 s. At 0.1 s the chain's J^BR moved by 2.1e-4 of J when
# halved (the piecewise-constant correction's error is O(dt_v^2)); at 0.04 s that predicts 3e-5.
HALVING_GRID = ShootingGrid(horizon=16.0, step=0.04, control_horizon=6.0, control_step=0.04)


def linear_gauge(graph, grid, *, seed=0, scale=0.6):
    ex = build(linear_config(*graph, A=A_DAMPED))
    W = random_weights(ex, scale=scale, seed=seed)
    x0 = ex.loop.layout.unpack(ex.initial_state)["x"]
    return gauge(ex.loop, x0, W[None], W[None], GaugeSettings(grid, max_iterations=60,
                                                              compile=False))


@pytest.fixture(scope="module")
def linear_reports():
    return {name: linear_gauge(graph, LINEAR_GRID, seed=SEEDS[name]) for name, graph in
            (("chain", CHAIN), ("cycle", CYCLE))}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["chain", "cycle"])
def test_shooting_matches_the_oracle(linear_reports, name):
    """Frozen non-optimal linear policies: shooting's J and gap against Lyapunov/Riccati."""
    sc = linear_reports[name]["scenarios"][0]
    assert sc["stabilised"]
    for a in sc["agents"]:
        o = a["oracle"]
        assert o["stabilisable"] and o["detectable"]
        # RK4 at 0.05 s (fourth order; the fastest closed-loop modes ~3 /s) and a tail of 5e-8
        # of J: seen 2e-7 to 1.7e-6 relative on the chain. 1e-5 is 6x that.
        assert abs(a["J"] - o["J"]) < 1e-5 * o["J"]
        assert o["gap"] > 1e-3 * o["J"]  # the frozen policies are not best responses
        # The shooting's gap is a lower bound of the exact one, and close to it.
        assert a["gap"] <= o["gap"] + 1e-6 * o["J"]
        assert abs(a["gap"] - o["gap"]) < 1e-2 * o["J"], (a["gap"], o["gap"])


@pytest.mark.slow
def test_halving_the_grids_changes_little():
    """Half the RK4 step and half the control step: J^BR moves by less than 1e-4 of J."""
    coarse = linear_gauge(CHAIN, HALVING_GRID)["scenarios"][0]["agents"]
    fine = linear_gauge(CHAIN, HALVING_GRID.halved())["scenarios"][0]["agents"]
    for a, b in zip(coarse, fine, strict=True):
        assert abs(a["J_BR"] - b["J_BR"]) < 1e-4 * a["J"], (a["J_BR"], b["J_BR"])


def test_an_unstable_frozen_loop_has_infinite_cost():
    """The cycle at these weights has a linearised eigenvalue at +0.012 (tests/test_oracle.py)."""
    ex = build(linear_config(*CYCLE))
    W = random_weights(ex, scale=0.3, seed=0)
    net = LinearNetwork.from_loop(ex.loop)
    K = net.feedback_gains(list(ex.loop.critic.basis.bases), W.numpy())
    assert np.linalg.eigvals(net.closed_loop(K)).real.max() > 0
    x0 = ex.loop.layout.unpack(ex.initial_state)["x"]
    sc = gauge(ex.loop, x0, W[None], W[None], GaugeSettings(
        ShootingGrid(4.0, 0.1, 2.0, 0.2), compile=False))["scenarios"][0]
    assert not sc["stabilised"] and sc["eps_nash"] == math.inf
    assert all(a["J"] == math.inf and not a["stabilised"] for a in sc["agents"])


def test_linear_policy_path_equals_policy_terms():
    """The five-agent network's quadratic policies through G x equal ClosedLoop.policy_terms."""
    ex = build(load_config(ROOT / "configs" / "five_agents.yaml", ["solver.compile=false"]))
    W = ex.loop.layout.unpack(ex.initial_state)["actor_weights"]
    W = W + 0.1 * torch.randn(W.shape, generator=torch.Generator().manual_seed(0))
    W = W * ex.loop.critic.mask
    frozen = FrozenNetwork(ex.loop, W, [0, 0], [-1, 2])
    assert frozen.linear
    x = 2 * torch.randn(2, 5, 2, generator=torch.Generator().manual_seed(1))
    direct = frozen.gradient_term(x)
    linear = torch.einsum("bjdk,bk->bjd", frozen.gradient_matrix, x.flatten(1))
    torch.testing.assert_close(linear, direct, rtol=0, atol=1e-12)


NONLINEAR_BASES = {
    "mlp-extended": ["agents.4.basis.kind=mlp", "agents.4.basis.hidden=[8]", "agents.4.basis.support=extended",
                     "agents.4.actor.initial_weights=0.5"],
    "polynomial": ["agents.4.basis.kind=polynomial", "agents.4.basis.degree=4", "agents.4.actor.initial_weights=lqr"],
    # every agent nonlinear: the closed-form path for all of them, no agent through G x
    "polynomial-everywhere": [f"agents.{k}.{field}" for k in range(1, 6) for field in (
        "basis.kind=polynomial", "basis.degree=4", "actor.initial_weights=lqr")],
}
NONLINEAR_AGENTS = {"mlp-extended": [3], "polynomial": [3], "polynomial-everywhere": [0, 1, 2, 3, 4]}


def _mixed_network(overrides):
    """The extrapolation network with the nonlinear bases of ``overrides`` (agent 4's, or every
    agent's), at perturbed initial weights."""
    ex = build(load_config(ROOT / "configs" / "five_agents_extrapolation.yaml", ["solver.compile=false", *overrides]))
    W = ex.loop.layout.unpack(ex.initial_state)["actor_weights"]
    W = (W + 0.3 * torch.randn(W.shape, generator=torch.Generator().manual_seed(0))) * ex.loop.critic.mask
    return ex, W, FrozenNetwork(ex.loop, W, [0, 0], [-1, 3])


@pytest.mark.parametrize("name", NONLINEAR_BASES)
def test_mixed_policy_path_equals_policy_terms(name):
    """Nonlinear agents (agent 4, or all five): G x for the others, each nonlinear agent's own
    basis's closed-form gradient, equal to ClosedLoop.policy_terms of the whole network; and so
    are the costs J of a short rollout, and the linearisation at the origin that gives the tail."""
    from aci.shooting import Shooter, linearised_tail

    ex, W, frozen = _mixed_network(NONLINEAR_BASES[name])
    assert not frozen.linear and frozen.mixed and frozen.nonlinear_agents == NONLINEAR_AGENTS[name]
    x = 2 * torch.randn(2, 5, 2, generator=torch.Generator().manual_seed(1))
    direct = frozen.gradient_term(x)
    # The same derivative by two routes (forward-mode jacobian, closed form): rounding only.
    torch.testing.assert_close(frozen.policy_gradient(x), direct, rtol=0, atol=1e-12 * float(direct.abs().max()))
    grid = ShootingGrid(0.05, 0.0025, 0.025, 0.005)
    # a third of the config's x(0): the perturbed quartic policy is steep at |e| ~ 4
    x0 = ex.loop.layout.unpack(ex.initial_state)["x"].expand(2, -1, -1) / 3
    J_mixed, x_mixed, _ = Shooter(frozen, grid).rollout(x0)
    A_mixed = linearised_tail(frozen, 1)[0]
    frozen.mixed = False  # every agent through policy_terms
    J_terms, x_terms, _ = Shooter(frozen, grid).rollout(x0)
    A_terms = linearised_tail(frozen, 1)[0]
    assert torch.isfinite(J_terms).all() and J_terms.min() > 0
    torch.testing.assert_close(J_mixed, J_terms, rtol=1e-12, atol=0)
    torch.testing.assert_close(x_mixed, x_terms, rtol=1e-12, atol=1e-14)
    assert abs(A_terms).max() > 0.1
    np.testing.assert_allclose(A_mixed, A_terms, rtol=0, atol=1e-12 * abs(A_terms).max())


@pytest.mark.slow
@pytest.mark.parametrize("name, scale", [("mlp-extended", 1.0), ("polynomial-everywhere", 1 / 3)])
def test_compiled_mixed_path_equals_eager_policy_terms(name, scale):
    """The compiled mixed piece (forward and backward) against eager policy_terms: J and its
    gradient with respect to the correction, to rounding (~1 min of CPU for agent 4's MLP, ~4
    for five quartic bases, mostly the compile)."""
    from aci.shooting import Shooter

    ex, W, frozen = _mixed_network(NONLINEAR_BASES[name])
    grid = ShootingGrid(0.05, 0.0025, 0.025, 0.005)
    x0 = ex.loop.layout.unpack(ex.initial_state)["x"].expand(2, -1, -1) * scale
    out = []
    for compiled in (True, False):
        frozen.mixed = compiled
        v = torch.zeros(2, grid.n_pieces, 1, dtype=torch.float64, requires_grad=True)
        J, _, _ = Shooter(frozen, grid, compile=compiled).rollout(x0, v)
        J[1, 3].backward()
        out.append((J.detach(), v.grad))
    torch.testing.assert_close(out[0][0], out[1][0], rtol=1e-12, atol=0)
    assert out[1][1].abs().max() > 1e-5  # dJ/dv ~ 6e-4 here (pieces of 5 ms)
    torch.testing.assert_close(out[0][1], out[1][1], rtol=0, atol=1e-12 * float(out[1][1].abs().max()))


def test_grid_validation():
    with pytest.raises(ValueError, match="does not divide the horizon"):
        ShootingGrid(horizon=10.0, step=0.03)
    with pytest.raises(ValueError, match="does not divide the control step"):
        ShootingGrid(horizon=10.0, step=0.04, control_step=0.1)
    with pytest.raises(ValueError, match="exceeds the horizon"):
        ShootingGrid(horizon=5.0, control_horizon=6.0)


# ----------------------------------------------------------------------------- CLI
def tiny_run(tmp_path):
    """A finished two-second run of a linear single agent."""
    from aci.api import run

    cfg = rk4_config({
        "graph": {"adjacency": [[0]], "pinning": [1]},
        "dynamics": {"kind": "linear", "A": A_DAMPED, "B": [[0.0], [1.0]]},
        "identifier": {"kind": "exact"},
        "probe": {"amplitude": 1.0, "off_after": 1.0},
        "solver": {"method": "rk4", "step_size": 0.05, "duration": 2.0, "record_every": 0.5,
                   "chunk": 1.0},
        "log": {"tensorboard": False},
        "agents": {1: {"x0": [1.0, -1.0], "basis": {"kind": "quadratic", "cross_terms": False},
                       "critic": {"eta_c": 5.0, "nu": 1.0, "initial_gain": 20.0},
                       "actor": {"eta_a": 1.0}}},
    })
    out = tmp_path / "run"
    run(cfg, out, quiet=True, figures=False)
    return out


def test_cli_gauges_a_run(tmp_path, capsys):
    out = tiny_run(tmp_path)
    rc = main([str(out), "--horizon", "8", "--step", "0.1", "--control-horizon", "4",
               "--control-step", "0.2", "--max-iterations", "20", "--no-compile"])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((out / "gauge.json").read_text())
    a = report["scenarios"][0]["agents"][0]
    assert a["J"] >= a["J_BR"] and a["oracle"]["J_BR"] <= a["J_BR"] + 1e-6
    assert report["scenarios"][0]["step_check"]["ok"]  # RK4 at 0.1 s on a loop at rate ~1
    assert (out / "gauge.png").is_file()
    assert list(out.glob("events.out.tfevents.*.gauge"))
    captured = capsys.readouterr()
    assert "eps-Nash" in captured.out
    # progress on stderr: the phases, then one line per evaluation of the best responses, whose
    # count the report keeps
    lines = captured.err.splitlines()
    assert lines[0].startswith("aci.gauge: the learnt policies' costs: 1 scenario(s) x 1 agents, 80 RK4 steps")
    assert lines[1].startswith("aci.gauge: best responses: L-BFGS on 1 (scenario, agent) pairs")
    evaluations = [line for line in lines if line.startswith("aci.gauge: best responses: evaluation")]
    assert len(evaluations) == report["optimiser"]["evaluations"] > 0


def _cli_error(args, capsys):
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err
    return err


def test_cli_errors(tmp_path, capsys):
    assert "not a directory" in _cli_error([tmp_path / "nowhere"], capsys)
    (tmp_path / "config.yaml").write_text((ROOT / "configs" / "single_agent.yaml").read_text())
    assert "no finished run" in _cli_error([tmp_path], capsys)
    (tmp_path / "trajectory.npz").write_bytes(b"")
    (tmp_path / "summary.json").write_text(json.dumps({"status": "interrupted"}))
    assert "not finished" in _cli_error([tmp_path], capsys)
    (tmp_path / "summary.json").write_text(json.dumps(
        {"status": "diverged", "divergence": ["scenario 0: |x| > 1e6 at t = 3.2 s"]}))
    err = _cli_error([tmp_path], capsys)
    assert "diverged" in err and "gauges nothing" in err and "t = 3.2 s" in err
    assert not (tmp_path / "gauge.json").exists()
    assert "does not divide" in _cli_error([tmp_path, "--step", "0.03"], capsys)
    assert "does not divide" in _cli_error([tmp_path, "--control-step", "0.15"], capsys)


def test_a_step_too_coarse_for_the_policies_is_flagged():
    """A linear agent frozen at a stiff policy (u = -40 x2: a closed-loop mode at about -40 /s).
    RK4 at 0.05 s (lambda h = -2, inside its stability region but far from accurate) gives a
    finite J that moves by far more than 1e-4 when the step is halved (measured 2.0); at
    0.005 s (lambda h = -0.2) by 3.4e-5. The report carries the check and the table warns."""
    from aci.gauge import STEP_TOLERANCE, Shooter, step_halving_change

    ex = build(rk4_config({
        "graph": {"adjacency": [[0]], "pinning": [1]},
        "dynamics": {"kind": "linear", "A": A_DAMPED, "B": [[0.0], [1.0]]},
        "identifier": {"kind": "exact"}, "probe": {"amplitude": 0.0},
        "agents": {1: {"x0": [1.0, -1.0], "basis": {"kind": "quadratic", "cross_terms": False}}},
    }))
    x0 = torch.tensor([[[1.0, -1.0]]])
    W = torch.tensor([[[0.5, 40.0, 0.0]]])  # [e1^2, e2^2, e1 e2]
    frozen = FrozenNetwork(ex.loop, W, [0], [-1])
    change = {}
    for step in (0.05, 0.005):
        grid = ShootingGrid(horizon=2.0, step=step, control_horizon=0.2, control_step=0.1)
        with torch.no_grad():
            J = Shooter(frozen, grid).rollout(x0)[0].numpy()
        change[step] = float(step_halving_change(frozen, x0, grid, J).max())
    assert change[0.05] > 1e-2 and change[0.005] < STEP_TOLERANCE, change
    report = {"scenarios": [{"scenario": 0, "stabilised": True, "eps_nash": 0.0, "gap_sum": 0.0,
                             "max_tail_fraction": 0.0, "agents": [],
                             "step_check": {"max_relative_change_of_J_at_half_step": change[0.05],
                                            "tolerance": STEP_TOLERANCE, "ok": False}}]}
    assert "WARNING: halving the RK4 step changes J by up to 2" in format_table(report)


@pytest.mark.slow
def test_a_partly_failed_run_reports_each_agent_whose_cost_is_finite():
    """SPEC section 8: under the paper's all-ones weights the pair 1 <-> 3 is unstable (+3.1) and
    agent 4 follows agent 1, while agents 2 and 5 reach the origin. Agent 2 (pinned, no
    neighbours) is then the single agent of configs/single_agent.yaml at W = 1 from [3, -1]:
    the same J (to rounding, the same RK4 of the same equations). eps-Nash is infinite at every
    level, the agents that fail are named, and the step check ignores their infinite J. ~50 s on
    2 busy cores (eager shooting)."""
    ones = [f"agents.{i}.{part}.initial_weights=1" for i in range(1, 6) for part in ("critic", "actor")]
    ex = build(load_config(ROOT / "configs" / "five_agents.yaml", ["solver.compile=false", *ones]))
    x0 = ex.loop.layout.unpack(ex.initial_state)["x"]
    W = ex.loop.layout.unpack(ex.initial_state)["actor_weights"]
    grid = ShootingGrid(8.0, 0.05, 2.0, 0.2)
    settings = GaugeSettings(grid, max_iterations=3, cloud_points=20, compile=False)
    report = gauge(ex.loop, x0, W, W, settings)
    sc = report["scenarios"][0]
    assert sc["failing_agents"] == [1, 3, 4] and report["failing_agents"] == {"0": [1, 3, 4]}
    assert sc["eps_nash"] == math.inf and report["eps_nash"] == math.inf
    assert math.isfinite(sc["eps_nash_finite_agents"]) and sc["step_check"]["ok"]
    by_agent = {a["agent"]: a for a in sc["agents"]}
    for i in (1, 3, 4):
        assert by_agent[i]["J"] == math.inf and not by_agent[i]["stabilised"]
    for i in (2, 5):
        assert by_agent[i]["stabilised"] and math.isfinite(by_agent[i]["J"])
        assert 0 <= by_agent[i]["gap"] < by_agent[i]["J"]
    assert by_agent[5]["closure"] == [2, 5]

    single = build(load_config(ROOT / "configs" / "single_agent.yaml", ["solver.compile=false"]))
    alone = gauge(single.loop, x0[:, 1:2], torch.ones(1, 1, 3, dtype=torch.float64),
                  torch.ones(1, 1, 3, dtype=torch.float64), settings)["scenarios"][0]["agents"][0]
    assert abs(by_agent[2]["J"] - alone["J"]) < 1e-12 * alone["J"], (by_agent[2]["J"], alone["J"])

    table = format_table(report)
    assert "agents 1, 3, 4 do not stabilise their own costs (J = inf)" in table
    assert "over agents 2, 5, whose J is finite" in table and "halving" not in table
    safe = _json_safe({k: v for k, v in report.items() if k != "_arrays"})
    assert safe["eps_nash"] == safe["scenarios"][0]["eps_nash"] == "inf"  # gauge.json: consistent


def test_the_figure_labels_t_v_apart_from_the_probe_off_line(tmp_path, monkeypatch):
    """The dotted grey line at T_v had no label and looked like the runs' probe-off line."""
    import aci.gauge as gauge_module
    from aci.figures import PROBE_STYLE

    out = tiny_run(tmp_path)
    made = []
    draw = gauge_module.plot_gauge
    monkeypatch.setattr(gauge_module, "plot_gauge", lambda *args: made.append(draw(*args)) or made[-1])
    grid = ShootingGrid(horizon=8.0, step=0.1, control_horizon=4.0, control_step=0.2)
    gauge_module.gauge_run(out, GaugeSettings(grid=grid, max_iterations=20, compile=False),
                           tensorboard=False)
    trajectories = made[0].axes[1]
    (line,) = [ln for ln in trajectories.get_lines() if set(ln.get_xdata()) == {4.0}]
    assert line.get_label() == "$T_v$ = 4 s (correction ends)"
    assert line.get_label() in [t.get_text() for t in trajectories.get_legend().get_texts()]
    assert (line.get_color(), line.get_linestyle()) != (PROBE_STYLE["color"], PROBE_STYLE["ls"])
