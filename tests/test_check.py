"""The checked start (issue 16): ``initial_weights: lqr``, the block shorthand, ``aci.check``.

Known answers: the paper's agent alone has the LQR value V* = 0.5 x1^2 + x2^2 of SPEC section 5
(its linearisation's Riccati solution is the same P = diag(0.5, 1)); a scalar linear agent has
P = r (a + sqrt(a^2 + c^2 b^2 q / r)) / (c b)^2 with c = d_i + a_i0; the linearised eigenvalues
of the five-agent start are those of tests/test_network.py (SPEC section 8: +3.1 for the all-ones
weights, -0.47 for the configured ones).
"""

from __future__ import annotations

import copy
import math
import re

import numpy as np
import pytest
import torch
import yaml
from conftest import ROOT, rk4_config
from test_network import _linearised_eigenvalues

from aci.admissible import agent_initial_weights, fitted_value_weights, value_weights
from aci.basis import QuadraticBasis, build_basis
from aci.check import main as check_main
from aci.config import ConfigError, from_dict, load_config, load_raw
from aci.graph import Graph

FIVE = str(ROOT / "configs" / "five_agents.yaml")
SEVEN = str(ROOT / "configs" / "seven_agents.yaml")
ALL_ONES = [f"agents.{i}.{part}.initial_weights=1" for i in range(1, 6) for part in ("critic", "actor")]


def largest_real_part(text: str) -> float:
    return float(re.search(r"largest real part ([+-][0-9.e+-]+)", text).group(1))


def test_lqr_of_the_paper_agent_alone_is_the_known_optimum():
    cfg = load_config(ROOT / "configs" / "single_agent.yaml",
                      ["agents.1.critic.initial_weights=lqr", "agents.1.actor.initial_weights=lqr"])
    graph = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    for part in ("critic", "actor"):
        w = agent_initial_weights(cfg, graph, 0, part)
        assert w.source == "lqr"
        np.testing.assert_allclose(w.weights, [0.5, 1.0, 0.0], atol=1e-10)  # SPEC section 5


def scalar_network(a=1.0, b=1.0, pin=2.0, edge=1.5, q=(1.0, 3.0), r=(1.0, 0.5)):
    """Agent 1 pinned with a_10 = pin; agent 2 hears agent 1 with a_21 = edge; x' = a x + b u."""
    return {"graph": {"adjacency": [[0, 0], [edge, 0]], "pinning": [pin, 0]},
            "dynamics": {"kind": "linear", "A": [[a]], "B": [[b]]}, "identifier": {"kind": "exact"},
            "agent_defaults": {"critic": {"initial_weights": "lqr"},
                               "actor": {"initial_weights": "lqr"}},
            "agents": {1: {"x0": [1.0], "Q": q[0], "R": r[0]},
                       2: {"x0": [-1.0], "Q": q[1], "R": r[1], "Q_neighbours": {1: 0.5}}}}


def test_lqr_of_a_scalar_agent_matches_the_closed_form():
    a, b = 1.0, 1.0
    cfg = rk4_config(scalar_network(a=a, b=b))
    graph = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    for i, (c, q, r) in enumerate([(2.0, 1.0, 1.0), (1.5, 3.0, 0.5)]):  # c = d_i + a_i0
        cb = c * b
        P = r * (a + math.sqrt(a * a + cb * cb * q / r)) / cb**2
        w = agent_initial_weights(cfg, graph, i, "critic").weights
        # basis [e_own^2] for agent 1, [e1^2, e2^2, e1 e2] for agent 2: only e_i^2 is weighted
        expected = [P] if i == 0 else [0.0, P, 0.0]
        np.testing.assert_allclose(w, expected, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("agent", [1, 3, 4])
def test_lqr_weights_reproduce_the_lqr_value(agent, rng):
    """sigma_i(E)' W = e_i' P_i e_i at random E: the own block's cross term carries 2 P_12."""
    cfg = load_config(FIVE, ["agent_defaults.critic.initial_weights=lqr",
                             *[f"agents.{i}.critic.initial_weights=lqr" for i in (1, 3, 4)]])
    graph = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    i = agent - 1
    w = agent_initial_weights(cfg, graph, i, "critic")
    hood = graph.neighbourhood(i)
    slot = hood.index(i)
    P = w.lqr.P
    assert abs(P[0, 1]) > 1e-3 or agent != 1  # agent 1 (c = 2) has a cross term to get right
    basis = build_basis(cfg.agents[i].basis, len(hood), 2)
    E = torch.as_tensor(rng.normal(size=(50, 2 * len(hood))))
    e = E[:, 2 * slot:2 * slot + 2].numpy()
    with torch.no_grad():
        value = (basis(E) @ torch.as_tensor(w.weights)).numpy()
    np.testing.assert_allclose(value, np.einsum("bi,ij,bj->b", e, P, e), rtol=1e-12, atol=1e-12)


def test_the_least_squares_fit_recovers_a_representable_value():
    """The fit used for non-quadratic bases, on a basis that contains the value: exact."""
    P = np.array([[0.7, 0.2], [0.2, 0.4]])
    pairs = QuadraticBasis.monomials(2, 2, True)
    basis = QuadraticBasis(2, 2)
    w, error = fitted_value_weights(basis, P, slot=1, n=2, n_blocks=2)
    np.testing.assert_allclose(w, value_weights(P, pairs, 1, 2, len(pairs)), atol=1e-10)
    assert error < 1e-12


def test_lqr_with_an_mlp_basis_is_a_bounded_fit():
    raw = copy.deepcopy(load_raw(ROOT / "configs" / "single_agent.yaml"))
    raw["agents"][1]["basis"] = {"kind": "mlp", "hidden": [16], "activation": "softplus"}
    raw["agents"][1]["critic"]["initial_weights"] = "lqr"
    raw["agents"][1]["actor"] = {**raw["agents"][1].get("actor", {}), "initial_weights": "lqr",
                                 "bound": 100.0}
    cfg = from_dict(raw)
    graph = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    w = agent_initial_weights(cfg, graph, 0, "actor")
    assert w.source == "lqr" and np.linalg.norm(w.weights) <= 50.0
    assert 0 < w.fit_error < 1  # a fit, not exact; reported by aci.check when > 5%


def test_the_block_shorthand_is_the_configured_own_block_start():
    listed = load_config(FIVE)
    short = load_config(FIVE, [f"agents.{i}.{part}.initial_weights={{own: [0.5, 1, 0]}}"
                               for i in (1, 3, 4) for part in ("critic", "actor")])
    g = Graph(listed.graph.adjacency, listed.graph.pinning)
    for i in range(5):
        for part in ("critic", "actor"):
            np.testing.assert_array_equal(agent_initial_weights(short, g, i, part).weights,
                                          agent_initial_weights(listed, g, i, part).weights)


@pytest.mark.parametrize("value, fragment", [
    ("{own: [1, 2]}", "agents.3.critic.initial_weights.own: the basis has 3 functions"),
    ("{mine: [1, 2, 3]}", "the block shorthand is {own: [...], other: 0}"),
    ("lqrr", "expected a number, a list of 10 weights, lqr, cooperative, nash or {own: [...]}"),
])
def test_bad_initial_weights(value, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(FIVE, [f"agents.3.critic.initial_weights={value}"])
    assert fragment in str(info.value)


NOT_STABILISABLE = {"graph": {"adjacency": [[0]], "pinning": [1]},
                    # the unstable mode x1' = x1 is not reached by u
                    "dynamics": {"kind": "linear", "A": [[1.0, 0.0], [0.0, -1.0]], "B": [[0.0], [1.0]]},
                    "agents": {1: {"x0": [1.0, 1.0], "critic": {"initial_weights": "lqr"}}}}


def test_lqr_of_a_non_stabilisable_linearisation_is_one_clear_error(tmp_path, capsys):
    with pytest.raises(ConfigError) as info:
        from_dict(NOT_STABILISABLE)
    msg = str(info.value)
    assert msg.startswith("agents.1.critic.initial_weights: lqr: the linearisation at the origin is "
                          "not stabilisable") and len(msg.splitlines()) == 1
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(NOT_STABILISABLE))
    from aci.train import main as train_main

    for main, args in ((check_main, [str(path)]), (train_main, ["--config", str(path), "--quiet",
                                                                "--out", str(tmp_path / "run")])):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "not stabilisable" in err and "Traceback" not in err


def test_check_reports_the_paper_start_as_inadmissible(capsys):
    """SPEC section 8: all weights 1 give the linearised eigenvalue +3.1; exit non-zero."""
    assert check_main([FIVE, *sum((["--set", s] for s in ALL_ONES), [])]) == 1
    out = capsys.readouterr().out
    assert "NOT admissible" in out
    reference = _linearised_eigenvalues(ALL_ONES).real.max()
    assert abs(largest_real_part(out) - reference) < 1e-3 and abs(reference - 3.1) < 0.05


def test_check_reports_the_configured_start_as_test_network_does(capsys):
    assert check_main([FIVE]) == 0
    out = capsys.readouterr().out
    assert "locally admissible (a linearised test" in out
    # printed to 4 significant digits
    assert abs(largest_real_part(out) - _linearised_eigenvalues([]).real.max()) < 1e-3
    assert "two-hop set [1, 3, 4]" in out  # agent 4 hears 1, which hears 3
    assert "    9  e1_1 e4_2" in out  # agent 4's ninth weight


def test_the_seven_agent_config_needs_only_x0_and_neighbour_costs(capsys):
    raw = load_raw(SEVEN)
    assert all(set(a) <= {"x0", "Q_neighbours"} for a in raw["agents"].values())
    assert raw["agent_defaults"]["critic"]["initial_weights"] == "lqr"
    assert check_main([SEVEN]) == 0
    out = capsys.readouterr().out
    assert largest_real_part(out) < 0 and "a deviation from the paper" in out
    # Unpinning agent 5 leaves the pair 4 <-> 5 on per-agent LQR feedback alone: not admissible.
    assert check_main([SEVEN, "--set", "graph.pinning=[1, 0, 0, 0, 0, 1, 0]"]) == 1
    assert largest_real_part(capsys.readouterr().out) > 0


def test_check_warns_of_a_probe_that_outlasts_the_run(capsys):
    check_main([FIVE, "--set", "solver.duration=5"])
    assert "warning: the probe stays on for the whole run" in capsys.readouterr().out


def test_check_on_an_invalid_config_exits_2_listing_every_error(capsys):
    assert check_main([FIVE, "--set", "solver.step_size=-1", "--set", "agents.2.x0=[1]"]) == 2
    err = capsys.readouterr().err
    assert "2 errors" in err and "solver.step_size" in err and "agents.2.x0" in err
    assert "Traceback" not in err


EXTRAPOLATION_CONFIGS = [str(ROOT / "configs" / f"{name}.yaml")
                         for name in ("five_agents_extrapolation", "single_agent_extrapolation")]


@pytest.mark.parametrize("config", EXTRAPOLATION_CONFIGS)
def test_check_does_not_ask_for_a_probe_when_the_points_excite_the_critics(config, capsys):
    """SPEC section 9: with extrapolation the points replace the probe."""
    check_main([config])
    out = capsys.readouterr().out
    assert "probe.amplitude is 0" not in out and "no warnings" in out
    # its critic weights are set by the first evaluation, so the report says so
    assert "replaced by the first evaluation at the points at t = 0" in out
    check_main([config, "--set", "extrapolation.enabled=false"])
    assert "warning: probe.amplitude is 0" in capsys.readouterr().out


def test_check_warns_of_a_critic_too_stiff_for_the_explicit_method(capsys):
    """The guide's divergence example (docs/guide.md#divergence): RK4 at 1e-3 on the five-agent
    config. SPEC section 8: the critic's rate reaches eta_c / nu, 20 / 5e-4 = 4e4 /s for agent 1,
    and RK4's real stability interval is 2.785, so the largest step that holds is 6.96e-5."""
    check_main([FIVE, "--set", "solver.method=rk4", "--set", "solver.step_size=1e-3"])
    out = capsys.readouterr().out
    assert "no warnings" not in out
    assert ("warning: agent 1: the critic's rate can reach eta_c / nu = 4e+04 /s" in out
            and "h lambda = 40 lies outside rk4's stability interval (2.7853)" in out
            and "solver.step_size <= 6.96e-05" in out)
    assert "agent 2: the critic's rate can reach eta_c / nu = 4000 /s" in out  # h lambda = 4
    # at RK4's accurate step (SPEC section 8: 5e-5) no agent is beyond the interval (h lambda = 2)
    check_main([FIVE, "--set", "solver.method=rk4", "--set", "solver.step_size=5e-5"])
    assert "critic's rate" not in capsys.readouterr().out
    # 2 / 4e-4 = 5000 /s at 5e-4: h lambda = 2.5 holds for RK4 (2.785), not for Euler (2)
    single = [str(ROOT / "configs" / "single_agent.yaml"), "--set", "agents.1.critic.nu=4e-4"]
    check_main(single)
    assert "critic's rate" not in capsys.readouterr().out
    check_main([*single, "--set", "solver.method=euler"])
    out = capsys.readouterr().out
    assert "rate can reach eta_c / nu = 5000 /s" in out and "euler's stability interval (2)" in out
    # split_rk4 integrates the critic exactly: no bound
    check_main([FIVE, "--set", "solver.step_size=1e-3"])
    assert "critic's rate" not in capsys.readouterr().out


@pytest.mark.parametrize("name", ["five_agents", "seven_agents", "single_agent"])
def test_the_shipped_configs_check_without_warnings(name, capsys):
    assert check_main([str(ROOT / "configs" / f"{name}.yaml")]) == 0
    assert "no warnings" in capsys.readouterr().out


def test_check_reports_initial_weights_the_config_does_not_set_as_the_default(tmp_path, capsys):
    raw = load_raw(ROOT / "configs" / "single_agent.yaml")
    del raw["agents"][1]["critic"]["initial_weights"]
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(raw))
    check_main([str(path)])
    assert "initial weights critic: default (1 each), actor: given" in capsys.readouterr().out
    # set in agent_defaults: given
    check_main([str(path), "--set", "agent_defaults.critic.initial_weights=1"])
    assert "initial weights critic: given, actor: given" in capsys.readouterr().out
