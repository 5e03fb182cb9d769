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
# # A network of your own, in Python
#
# Three agents in a chain, leader -> 1 -> 2 -> 3: agents 1 and 2 are the paper's two-state agent
# (docs/method.md#agent), agent 3 a damped linear oscillator with the same n = 2 and m = 1. The config
# is plain Python data, the same structure as a YAML file. Every agent starts from
# `initial_weights: lqr` (its LQR value at the origin, a deviation from the paper's all-ones
# start), so no agent needs weights of its own. Open it as a notebook with
# `jupytext --to notebook examples/network_in_python.py`, or run it as a script.
#
# `ACI_EXAMPLE_DURATION` (seconds, default 20) and `ACI_EXAMPLE_OUT` (the run directory) let the
# test suite run it briefly.

# %%
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # a file, not a window; remove in a notebook
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import aci  # noqa: E402

duration = float(os.environ.get("ACI_EXAMPLE_DURATION", "20"))
out_dir = Path(os.environ.get("ACI_EXAMPLE_OUT", "runs/network_in_python"))

# %% [markdown]
# ## The config
# `graph.adjacency[i][j] = a_ij > 0` when agent i hears agent j; `pinning` holds `a_i0`.
# Agent 3's own `dynamics` block overrides the network's model for it.

# %%
config = {
    "name": "network_in_python",
    "graph": {"adjacency": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "pinning": [1, 0, 0]},
    "dynamics": {"kind": "paper"},
    "probe": {"amplitude": 0.3, "off_after": 0.5 * duration, "shift": 1.0},
    "solver": {"method": "split_rk4", "step_size": 5e-4, "startup_duration": 0.0, "duration": duration,
               "record_every": 0.01, "chunk": min(1.0, duration)},
    "log": {"every": 1},
    "agent_defaults": {
        "critic": {"eta_c": 2.0, "nu": 0.005, "initial_gain": 20.0, "reset_floor": 5.0,
                   "initial_weights": "lqr"},
        "actor": {"eta_a": 0.1, "bound": 100.0, "initial_weights": "lqr"},
    },
    "agents": {
        1: {"x0": [1.0, -1.0]},
        2: {"x0": [-1.5, 0.5], "Q_neighbours": {1: 0.5}},
        3: {"x0": [2.0, 1.0], "Q_neighbours": {2: 0.5},
            "dynamics": {"kind": "linear", "A": [[0.0, 1.0], [-1.0, -0.5]], "B": [[0.0], [1.0]]}},
    },
}

# %% [markdown]
# ## Check the start, then run
# `aci.check.report` prints what `python -m aci.check` prints: the weight layout and whether
# the initial policies stabilise the network linearised at the origin.

# %%
from aci.check import report  # noqa: E402

cfg = aci.from_dict(config)
assert report(cfg), "the initial policies do not stabilise the linearised network"
result = aci.run(cfg, out_dir, overwrite=True)  # the example may run again
print(result.status, "consensus per agent:", result.consensus())

# %% [markdown]
# ## Plot from the result
# `result.trajectory` holds every record, time first: `x` is (T, scenarios, agents, n).

# %%
traj = result.trajectory
fig, (ax_x, ax_w) = plt.subplots(1, 2, figsize=(10, 3.5))
for i in range(cfg.n_agents):
    ax_x.semilogy(traj.times, np.linalg.norm(traj.x[:, 0, i], axis=-1), label=f"agent {i + 1}")
ax_x.set(xlabel="t (s)", ylabel="||x_i||", title="states")
ax_x.legend()
ax_w.plot(traj.times, traj.critic_weights_of(0))
ax_w.set(xlabel="t (s)", ylabel="Wc_1", title="agent 1's critic weights")
fig.tight_layout()
fig.savefig(result.run_dir / "example.png")
print("figure:", result.run_dir / "example.png")
