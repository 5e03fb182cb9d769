# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     name: python3
# ---

# %% [markdown]
# # Your first network
#
# The code of docs/tutorial.md, cell by cell (tests/test_docs.py checks that the two agree and
# runs this file briefly). Run it with `python examples/first_network.py`, or open it as a
# notebook with `jupytext --to notebook examples/first_network.py`. It needs no other file.

# %%
import os
from pathlib import Path

import torch

import aci
from aci.dynamics import ControlAffine

# 30 s of simulated time; the test suite sets these to run it in seconds
DURATION = float(os.environ.get("ACI_TUTORIAL_DURATION", "30"))
OUT = Path(os.environ.get("ACI_TUTORIAL_OUT", "runs/first_network"))

# %%
class Pendulum(ControlAffine):
    """A damped pendulum driven by a torque: x = [angle, angular velocity], u = torque.

    f(x) = [x2, -(g / l) sin(x1) - c x2], g(x) = [0, 1]'. The regressor, for identifiers that
    estimate parameters: f(x) = Y(x) theta, Y = [[x2, 0, 0], [0, sin(x1), x2]],
    theta = [1, -g / l, -c].
    """

    n_states = 2
    n_inputs = 1

    def __init__(self, *, gravity_over_length=9.81, damping=0.1):
        super().__init__()
        if gravity_over_length <= 0 or damping < 0:
            raise ValueError(f"need gravity_over_length > 0 and damping >= 0, got "
                             f"{gravity_over_length}, {damping}")
        self.register_buffer("theta", torch.tensor([1.0, -gravity_over_length, -damping],
                                                   dtype=torch.float64))

    def drift(self, x):  # (..., N, 2) -> (..., N, 2)
        angle, velocity = x[..., 0], x[..., 1]
        return torch.stack([velocity, self.theta[1] * torch.sin(angle) + self.theta[2] * velocity],
                           dim=-1)

    def input_gain(self, x):  # (..., N, 2) -> (..., N, 2, 1)
        column = torch.tensor([0.0, 1.0], dtype=x.dtype, device=x.device)
        return column.expand(*x.shape[:-1], 2)[..., None]

    def regressor(self, x):  # (..., N, 2) -> (..., N, 2, 3)
        angle, velocity = x[..., 0], x[..., 1]
        zero = torch.zeros_like(angle)
        return torch.stack([torch.stack([velocity, zero, zero], dim=-1),
                            torch.stack([zero, torch.sin(angle), velocity], dim=-1)], dim=-2)


# %%
config = {
    "name": "first_network",
    # a_ij = 1 when agent i hears agent j; only agent 1 hears the leader (pinning a_10 = 1)
    "graph": {"adjacency": [[0, 0, 0, 0, 0, 0],
                            [1, 0, 0, 0, 0, 0],
                            [0, 1, 0, 0, 0, 0],
                            [0, 0, 1, 0, 1, 0],
                            [0, 0, 0, 1, 0, 0],
                            [0, 0, 0, 0, 1, 0]],
              "pinning": [1, 0, 0, 0, 0, 0]},
    # the class above; "__main__" is this script (or the notebook)
    "dynamics": {"kind": "__main__:Pendulum", "options": {"damping": 0.5}},
    "identifier": {"kind": "dnn"},
    "probe": {"amplitude": 0.3, "off_after": DURATION / 2, "shift": 1.0},
    "solver": {"duration": DURATION, "chunk": min(1.0, DURATION)},
    "agent_defaults": {
        "basis": {"kind": "quadratic", "cross_terms": True},
        "critic": {"eta_c": 2.0, "nu": 0.005, "initial_gain": 20.0, "reset_floor": 5.0,
                   "initial_weights": "cooperative"},
        "actor": {"eta_a": 0.1, "bound": 100.0, "initial_weights": "cooperative"},
    },
    "agents": {1: {"x0": [1.0, 1.0]},
               2: {"x0": [-1.0, 0.5], "Q_neighbours": {1: 0.5}},
               3: {"x0": [0.5, -1.0], "Q_neighbours": {2: 0.5}},
               4: {"x0": [1.0, -0.5], "Q_neighbours": {3: 0.5, 5: 0.5}},
               5: {"x0": [-0.5, -1.0], "Q_neighbours": {4: 0.5}},
               6: {"x0": [1.0, 0.5], "Q_neighbours": {5: 0.5}}},
}

# %%
from aci.check import report  # noqa: E402

cfg = aci.from_dict(config)  # every error at once, as aci.ConfigError
assert report(cfg), "the initial policies do not stabilise the network linearised at the origin"

# %%
result = aci.run(cfg, OUT, overwrite=True)
print(result.status, "| consensus per agent:", result.consensus())
print("wall time", round(result.summary["wall_time_s"], 1), "s")
for agent in result.summary["agents"]:
    print(f"agent {agent['agent']}: ||x_i(T)|| = {agent['final_state_norm']:.2e}, "
          f"Wc = {[round(w, 3) for w in agent['critic_weights']]}")

# %%
from aci.gauge import GaugeSettings, format_table, gauge_run  # noqa: E402
from aci.shooting import ShootingGrid  # noqa: E402

QUICK = DURATION < 10  # the test suite's run of seconds: a coarse gauge too
# the default grid: costs over 20 s, RK4 at 2.5 ms, the correction in 5 ms pieces up to T_v = 10 s
grid = ShootingGrid(horizon=1.0, step=0.025, control_horizon=0.5, control_step=0.05) if QUICK else ShootingGrid()
gauged = gauge_run(OUT, GaugeSettings(grid=grid, max_iterations=5 if QUICK else 100, compile=not QUICK))
print(format_table(gauged))
print("eps-Nash:", gauged["scenarios"][0]["eps_nash"])
