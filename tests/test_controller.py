"""The learnt controller as an object (issue 31): aci.Controller's policy and value against the
closed loop's own computation, save and load, and the gauge from the object.

The controller calls the closed loop's code on the same weights, so its policy must equal the
control of :meth:`ClosedLoop.evaluate` to rounding (1e-12 asked; equal bits seen), and a saved and
loaded one must give the same bits.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import ROOT
from test_gauge import tiny_run

import aci
from aci.checkpoint import CHECKPOINT, Checkpoint
from aci.controller import Controller, ControllerError
from aci.gauge import GaugeSettings, ShootingGrid, gauge_run, main

FIVE = ROOT / "configs" / "five_agents.yaml"
SHORT = {"solver.duration": 0.05, "solver.compile": False, "log.tensorboard": False,
         "solver.startup_duration": 0.0}


@pytest.fixture(scope="module")
def five(tmp_path_factory):
    """0.05 s of the five-agent network (the heterogeneous bases of sizes 6, 3, 10, 10, 10)."""
    return aci.run(FIVE, tmp_path_factory.mktemp("five") / "run", overrides=SHORT, figures=False)


def random_states(controller, count=100, seed=0):
    return np.random.default_rng(seed).uniform(-3, 3, (count, controller.n_agents,
                                                       controller.n_states))


def test_policy_and_value_equal_the_closed_loops_at_100_random_states(five):
    controller = Controller.from_run(five.run_dir)
    x = random_states(controller)
    # the closed loop at its final state with x replaced: the control it applies (no probe)
    loop = controller.loop
    final = Checkpoint.load(five.run_dir / CHECKPOINT).state
    parts = loop.layout.unpack(final.expand(len(x), -1).clone())
    parts["x"] = torch.as_tensor(x)
    # at t = 1000 s the probe is off: x' of the closed loop is f(x) + g(x) u(x)
    ev = loop.evaluate(torch.tensor(1000.0), loop.layout.pack(parts))
    assert torch.equal(ev.applied_input, ev.policy)
    u = controller.policy(x)
    assert isinstance(u, np.ndarray) and u.shape == (100, 5, 1)
    assert np.abs(u - ev.policy.numpy()).max() < 1e-12
    V = controller.value(x)
    V_loop = (ev.features * parts["critic_weights"]).sum(-1).numpy()
    assert V.shape == (100, 5) and np.abs(V - V_loop).max() < 1e-12
    # the weights are the run's last: the closed loop's weights moved, so this is not the start
    assert not np.allclose(controller.actor_weights.numpy(), five.trajectory.actor_weights[0, 0])
    # torch in, torch out; one state (N, n) is the batch's row; a batch of any leading shape
    u_torch = controller.policy(torch.as_tensor(x))
    assert torch.is_tensor(u_torch) and np.array_equal(u_torch.numpy(), u)
    np.testing.assert_array_equal(controller.policy(x[3]), u[3])
    np.testing.assert_array_equal(controller(x.reshape(10, 10, 5, 2)), u.reshape(10, 10, 5, 1))
    assert np.abs(controller.rate(x) - ev.derivatives["x"].numpy()).max() < 1e-12


def test_a_saved_and_loaded_controller_gives_the_same_values(five, tmp_path):
    controller = five.controller
    other = Controller.from_run(five.run_dir)
    x = random_states(controller, seed=1)
    np.testing.assert_array_equal(controller.policy(x), other.policy(x))
    controller.save(tmp_path / "five.pt")
    loaded = Controller.load(tmp_path / "five.pt")
    np.testing.assert_array_equal(loaded.policy(x), controller.policy(x))
    np.testing.assert_array_equal(loaded.value(x), controller.value(x))
    assert loaded.source == controller.source and loaded.config == controller.config
    assert "5 agents" in repr(loaded)


def test_the_gauge_gives_the_same_J_from_the_object_as_from_the_run(tmp_path, capsys):
    out = tiny_run(tmp_path)
    settings = GaugeSettings(ShootingGrid(4.0, 0.2, 2.0, 0.4), max_iterations=1, compile=False,
                             cloud_points=20)
    from_dir = gauge_run(out, settings, figure=False, tensorboard=False)
    controller = Controller.from_run(out)
    from_object = gauge_run(controller, settings)
    J = [a["J"] for a in from_dir["scenarios"][0]["agents"]]
    assert [a["J"] for a in from_object["scenarios"][0]["agents"]] == J
    assert np.isfinite(J).all() and J[0] > 0
    # the CLI on a saved controller: its report beside the file, the same J
    controller.save(tmp_path / "tiny.pt")
    assert main([str(tmp_path / "tiny.pt"), "--horizon", "4", "--step", "0.2", "--control-horizon",
                 "2", "--control-step", "0.4", "--max-iterations", "1", "--cloud-points", "20",
                 "--no-compile", "--no-figure"]) == 0
    assert "tiny.pt.gauge.json" in capsys.readouterr().out
    report = json.loads((tmp_path / "tiny.pt.gauge.json").read_text())
    assert [a["J"] for a in report["scenarios"][0]["agents"]] == J


def test_errors_name_what_is_wrong(five, tmp_path):
    with pytest.raises(ControllerError, match="not a run directory"):
        Controller.from_run(tmp_path / "nowhere")
    (tmp_path / "half").mkdir()
    with pytest.raises(ControllerError, match="missing config.yaml, summary.json, trajectory.npz"):
        Controller.from_run(tmp_path / "half")
    with pytest.raises(ControllerError, match="scenarios 0..0"):
        Controller.from_run(five.run_dir, scenario=1)
    with pytest.raises(ControllerError, match=r"\(5, 2\)"):
        five.controller.policy(np.zeros((5, 3)))
    with pytest.raises(ControllerError, match="no controller file"):
        Controller.load(tmp_path / "none.pt")
    torch.save({"format": 99}, tmp_path / "other.pt")
    with pytest.raises(ControllerError, match="not a controller file"):
        Controller.load(tmp_path / "other.pt")
    summary = json.loads((five.run_dir / "summary.json").read_text())
    diverged = tmp_path / "diverged"
    diverged.mkdir()
    for name in ("config.yaml", "trajectory.npz"):
        (diverged / name).write_bytes((five.run_dir / name).read_bytes())
    (diverged / "summary.json").write_text(json.dumps(
        {**summary, "status": "diverged", "divergence": ["scenario 0: |x| > 1e6 at t = 0.04 s"]}))
    with pytest.raises(ControllerError, match="diverged .*t = 0.04 s"):
        Controller.from_run(diverged)
    (diverged / "summary.json").write_text(json.dumps(
        {**summary, "scenarios": {"per_scenario": [{"diverged": True}]}}))
    with pytest.raises(ControllerError, match="scenario 0 of the run in .* diverged"):
        Controller.from_run(diverged)


def test_a_simulation_of_ones_own_follows_the_gauges_frozen_loop(five):
    """scipy's solve_ivp on ``controller.rate`` (tolerance 1e-10) against the gauge's own RK4
    of the frozen network (step 0.01 s; they differ by 7.6e-8, RK4's error, seen): the same
    policy."""
    from scipy.integrate import solve_ivp

    from aci.shooting import FrozenNetwork, Shooter

    controller = five.controller
    shape = (controller.n_agents, controller.n_states)
    sol = solve_ivp(lambda t, y: controller.rate(y.reshape(shape)).ravel(), (0.0, 1.0),
                    controller.x0.numpy().ravel(), t_eval=np.linspace(0, 1, 11), rtol=1e-10,
                    atol=1e-12, method="DOP853")
    loop, x0, actor, _ = controller.gauge_inputs()
    grid = ShootingGrid(horizon=1.0, step=0.01, control_horizon=1.0, control_step=0.1)
    with torch.no_grad():
        *_, states = Shooter(FrozenNetwork(loop, actor, [0], [-1]), grid).rollout(x0, record=True)
    mine = sol.y.T.reshape(11, *shape)
    assert np.abs(mine - states[:, 0].numpy()).max() < 1e-6
    assert np.abs(mine[-1] - mine[0]).max() > 0.1  # it moved
