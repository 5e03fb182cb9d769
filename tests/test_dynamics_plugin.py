"""Dynamics plug-in (issue 16): user models, per-agent models, load-time checks, regressors.

Known answers: hand-written right-hand sides of each model (the paper's agent, a linear one and
the user pendulum of tests/user_dynamics.py), central finite differences for the linearisation
that ``initial_weights: lqr`` uses, and the regressors' ``Y(x) theta* = f(x)`` (SPEC 9.4).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from conftest import rk4_config
from user_dynamics import Pendulum

from aci.config import ConfigError, from_dict
from aci.dynamics import DYNAMICS, LinearAgent, PaperAgent, linearisation
from aci.experiment import build, network_dynamics

A_LIN = [[0.0, 1.0], [-2.0, -0.5]]
B_LIN = [[0.0], [1.5]]


def paper_rhs(x, u):
    """SPEC section 5, written out."""
    c = np.cos(2 * x[0]) + 2
    return np.array([-x[0] + x[1], -0.5 * x[0] - 0.5 * x[1] * (1 - c**2) + c * u[0]])


def linear_rhs(x, u):
    return np.asarray(A_LIN) @ x + np.asarray(B_LIN) @ u


def pendulum_rhs(x, u, length=1.0, mass=1.0, damping=0.1, gravity=9.81):
    inertia = mass * length**2
    return np.array([x[1], -gravity / length * np.sin(x[0]) - damping / inertia * x[1]
                     + u[0] / inertia])


def chain(network_model, agent_models):
    """Agents 1 -> 2 -> 3 (agent 1 pinned), the exact identifier, no probe."""
    agents = {i + 1: {"x0": [0.3 * (i + 1), -0.2], "Q_neighbours": {i: 0.5} if i else {}}
              for i in range(3)}
    for i, model in agent_models.items():
        agents[i]["dynamics"] = model
    return {"graph": {"adjacency": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "pinning": [1, 0, 0]},
            "dynamics": network_model, "identifier": {"kind": "exact"},
            "probe": {"amplitude": 0.0}, "solver": {"compile": False},
            "agent_defaults": {"actor": {"initial_weights": 0.7}}, "agents": agents}


MIXED = chain({"kind": "paper"}, {2: {"kind": "linear", "A": A_LIN, "B": B_LIN}})
"""The paper's agent at 1 and 3, a linear one at 2: two groups, not in agent order."""
USER = chain({"kind": "user_dynamics:Pendulum", "options": {"length": 1.0}},
             {2: {"options": {"length": 2.0, "damping": 0.3}}, 3: {"kind": "paper"}})
"""The user pendulum from a file at 1 and (other parameters) 2, the paper's agent at 3."""
RHS = {"MIXED": [paper_rhs, linear_rhs, paper_rhs],
       "USER": [pendulum_rhs, lambda x, u: pendulum_rhs(x, u, length=2.0, damping=0.3), paper_rhs]}


@pytest.mark.parametrize("name", ["MIXED", "USER"])
def test_the_network_model_matches_the_hand_written_right_hand_sides(name, rng):
    cfg = rk4_config({"MIXED": MIXED, "USER": USER}[name])
    model = network_dynamics(cfg)
    x = torch.as_tensor(rng.normal(size=(4, 3, 2)))
    u = torch.as_tensor(rng.normal(size=(4, 3, 1)))
    with torch.no_grad():
        xdot = model(x, u).numpy()
    for b in range(4):
        for i, rhs in enumerate(RHS[name]):
            np.testing.assert_allclose(xdot[b, i], rhs(x[b, i].numpy(), u[b, i].numpy()),
                                       rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("name", ["MIXED", "USER"])
def test_the_closed_loop_drives_each_agent_by_its_own_model(name):
    """x' of the built loop = each agent's hand-written f_i + g_i u_i under the loop's policy."""
    ex = build(rk4_config({"MIXED": MIXED, "USER": USER}[name]))
    loop, y = ex.loop, ex.initial_state
    parts = loop.layout.unpack(y)
    with torch.no_grad():
        xdot = loop.layout.unpack(loop(torch.tensor(0.0), y))["x"][0].numpy()
        u = loop.policy_terms(loop.ops.upsilon(parts["x"]), parts["x"], parts["actor_weights"])[-1]
    assert float(u.abs().min()) > 1e-3  # the input term is exercised
    for i, rhs in enumerate(RHS[name]):
        np.testing.assert_allclose(xdot[i], rhs(parts["x"][0, i].numpy(), u[0, i].numpy()),
                                   rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("name", ["MIXED", "USER"])
def test_linearisation_against_finite_differences(name):
    """A_i = df_i/dx(0), B_i = g_i(0) by autograd against central differences of the written
    right-hand side; step 1e-6: truncation ~1e-12 |f'''|, rounding ~1e-16 / 1e-6 = 1e-10."""
    cfg = rk4_config({"MIXED": MIXED, "USER": USER}[name])
    model = network_dynamics(cfg)
    members = getattr(model, "models", [model])
    groups = getattr(model, "groups", [[0, 1, 2]])
    h = 1e-6
    for member, agents in zip(members, groups, strict=True):
        A, B = linearisation(member)
        for i in agents:
            rhs = RHS[name][i]
            A_fd = np.column_stack([(rhs(h * e, [0.0]) - rhs(-h * e, [0.0])) / (2 * h)
                                    for e in np.eye(2)])
            B_fd = ((rhs(np.zeros(2), [h]) - rhs(np.zeros(2), [-h])) / (2 * h))[:, None]
            np.testing.assert_allclose(A.numpy(), A_fd, atol=1e-8)
            np.testing.assert_allclose(B.numpy(), B_fd, atol=1e-8)


def test_regressors_reproduce_the_drift(rng):
    """SPEC 9.4: Y(x) theta* = f(x) for the paper's agent (theta* = [-1, 1, -0.5, -0.5]), for
    linear agents (Y = kron(I_n, x'), theta = vec(A) row-major) and for the user pendulum."""
    x = torch.as_tensor(rng.normal(size=(5, 3, 2)))
    paper = PaperAgent()
    assert paper.theta.tolist() == [-1.0, 1.0, -0.5, -0.5]
    A = torch.as_tensor(rng.normal(size=(3, 3)))
    x3 = torch.as_tensor(rng.normal(size=(5, 4, 3)))
    linear = LinearAgent(A, torch.ones(3, 1))
    assert torch.equal(linear.theta, A.reshape(9))
    pendulum = Pendulum(length=2.0, damping=0.3)
    for model, states in ((paper, x), (linear, x3), (pendulum, x)):
        Y = model.regressor(states)
        assert Y.shape == (*states.shape, model.theta.shape[-1])
        torch.testing.assert_close(Y @ model.theta, model.drift(states), rtol=1e-14, atol=1e-14)
    # kron(I_n, x') written out for one state
    torch.testing.assert_close(linear.regressor(x3[0, 0]), torch.kron(torch.eye(3), x3[0, 0][None]))


def test_the_grouped_regressor_puts_each_agent_in_place(rng):
    cfg = rk4_config(chain({"kind": "paper"},
                          {2: {"kind": "linear", "A": A_LIN, "B": B_LIN}}))  # p = 4 for both
    model = network_dynamics(cfg)
    x = torch.as_tensor(rng.normal(size=(2, 3, 2)))
    theta = model.theta  # (N, p)
    assert theta[1].tolist() == [0.0, 1.0, -2.0, -0.5] and theta[0].tolist() == [-1, 1, -0.5, -0.5]
    drift = (model.regressor(x) @ theta[..., None])[..., 0]
    torch.testing.assert_close(drift, model.drift(x), rtol=1e-14, atol=1e-14)


def test_a_class_added_to_the_registry_loads(monkeypatch):
    """Issue 16: a class added to aci.dynamics.DYNAMICS used to end in 'dynamics.A: missing'."""
    monkeypatch.setitem(DYNAMICS, "pendulum", Pendulum)
    cfg = rk4_config(chain({"kind": "pendulum", "options": {"length": 0.5}}, {}))
    model = network_dynamics(cfg)
    assert isinstance(model, Pendulum) and model.length == 0.5


def error_of(raw) -> str:
    with pytest.raises(ConfigError) as info:
        from_dict(raw)
    return str(info.value)


@pytest.mark.parametrize("network, agents, fragment", [
    ({"kind": "no_such_module:Model"}, {}, "dynamics.kind: cannot import module 'no_such_module'"),
    ({"kind": "user_dynamics:Missing"}, {}, "has no attribute 'Missing'"),
    ({"kind": "user_dynamics:NotControlAffine"}, {}, "not a subclass of aci.dynamics.ControlAffine"),
    ({"kind": "user_dynamics:WrongShape"}, {}, "drift(x) for x of shape (3, 2, 2) must have shape"),
    ({"kind": "user_dynamics:Offset"}, {}, "is not zero; the leader sits at the origin"),
    ({"kind": "user_dynamics:Pendulum", "options": {"length": -1}}, {}, "dynamics.options: "
     "Pendulum(**{'length': -1}) failed: ValueError"),
    ({"kind": "user_dynamics:Pendulum", "options": {"lenght": 1}}, {}, "unexpected keyword"),
    ({"kind": "paper"}, {3: {"kind": "user_dynamics:ThreeStates"}},
     "agents.3.dynamics: 'user_dynamics:ThreeStates' has n = 3 states"),
    ({"kind": "paper"}, {2: {"kind": "linear", "A": A_LIN}}, "agents.2.dynamics.B: missing"),
    ({"kind": "pendulum"}, {}, "dynamics.kind: unknown 'pendulum'; valid: paper, linear"),
])
def test_bad_models_are_one_clear_config_error(network, agents, fragment):
    msg = error_of(chain(network, agents))
    assert fragment in msg
    assert len(msg.splitlines()) == 1, msg


def concurrent(network):
    """``network`` with the concurrent identifier, its parameters solved from the stack."""
    return dict(copy.deepcopy(network), identifier={"kind": "concurrent",
                                                      "parameter_update": "least_squares"})


PENDULUMS = chain({"kind": "user_dynamics:Pendulum", "options": {"length": 1.0}},
                  {2: {"options": {"length": 2.0, "damping": 0.3}}})
"""Three user pendulums, two parameter sets: one regressor size p = 3."""


def test_the_concurrent_identifier_learns_a_user_model():
    """A user class with ``regressor`` and ``theta`` is accepted by the concurrent identifier
    (the config check evaluates the regressor), and ``theta_hat`` ends at each agent's own
    ``theta*``: after three windows of 0.1 s (split RK4 1e-3, no probe) the least-squares solution of
    the stack, whose ICL entries hold their identity to rounding (measured 1.5e-14)."""
    from aci.solver import run_simulation

    cfg = rk4_config(concurrent(PENDULUMS))
    exp = build(cfg)
    with torch.no_grad():
        result = run_simulation(exp.loop, exp.initial_state, duration=0.3, method="split_rk4",
                                step_size=1e-3, record_every=0.1)
    theta = exp.loop.layout.unpack(result.states[-1])["theta_hat"][0]  # (N, 3)
    truth = exp.loop.dynamics.true_parameters()  # (N, 3)
    assert truth.shape == (3, 3) and not torch.equal(truth[0], truth[1])
    torch.testing.assert_close(theta, truth.to(theta), rtol=0, atol=1e-9)


@pytest.mark.parametrize("network, fragment", [
    (chain({"kind": "user_dynamics:Damped"}, {}), "Damped offers no regressor"),
    (chain({"kind": "user_dynamics:TransposedRegressor"}, {}),
     "regressor(x) for x of shape (3, 2, 2) must have shape (3, 2, 2, p)"),
    (chain({"kind": "user_dynamics:WrongParameters"}, {}),
     "regressor(x) @ theta differs from drift(x)"),
    (USER, "one regressor size p for the network, got p = 3 (dynamics), p = 4 (agents.3.dynamics)"),
])
def test_a_model_the_concurrent_identifier_cannot_use_is_one_clear_error(network, fragment):
    msg = error_of(concurrent(network))
    assert fragment in msg, msg
    assert len(msg.splitlines()) == 1, msg


def test_bad_models_exit_2_without_traceback(tmp_path, capsys):
    import yaml

    from aci.train import main

    for network, agents in (({"kind": "user_dynamics:NotControlAffine"}, {}),
                            ({"kind": "no_such_module:Model"}, {}),
                            ({"kind": "paper"}, {3: {"kind": "user_dynamics:ThreeStates"}})):
        path = tmp_path / "c.yaml"
        path.write_text(yaml.safe_dump(copy.deepcopy(chain(network, agents))))
        assert main(["--config", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and "dynamics" in err
        assert not (tmp_path / "run").exists()


def test_the_van_der_pol_model_added_by_its_file_and_one_registry_line():
    # docs/architecture.md#add-a-dynamics-model: aci/models/van_der_pol.py and one line of DYNAMICS
    from conftest import ROOT

    from aci.config import load_raw
    from aci.dynamics import build_dynamics, check_dynamics, check_regressor
    from aci.validate import validate

    raw = load_raw(ROOT / "configs" / "single_agent.yaml")
    raw["dynamics"] = {"kind": "van_der_pol", "options": {"mu": 0.5}}
    cfg = from_dict(raw)
    model = build_dynamics(cfg.dynamics)
    assert check_dynamics(model, "van_der_pol") == (2, 1)
    assert check_regressor(model, "van_der_pol") == 3  # Y(x) theta* is its drift, checked there
    x = torch.tensor([[[2.0, 3.0]]], dtype=torch.float64)
    # x2' = mu (1 - x1^2) x2 - x1 = 0.5 (1 - 4) 3 - 2 = -6.5
    assert model.drift(x).tolist() == [[[3.0, -6.5]]]
    assert model.input_gain(x).tolist() == [[[[0.0], [1.0]]]]
    validate(cfg)
    raw["dynamics"]["options"]["mu"] = -1.0
    with pytest.raises(ConfigError, match=r"^dynamics\.options: VanDerPol\(\*\*\{'mu': -1\.0\}\) failed: "
                                          r"ValueError: mu must be a number >= 0"):
        from_dict(raw)
