"""TensorBoard logging of a run (``torch.utils.tensorboard``), written between chunks.

Everything is computed from the recorded states with :meth:`Trajectory.from_states`, which
evaluates the closed loop at the records; nothing is logged from inside the right-hand side. The
global step is the record index ``k``: simulated time ``t = k * solver.record_every`` (the tag
``time/simulated_s`` holds ``t`` itself). Tags, per agent ``i`` numbered from 1 (scenario 0):

==================================== ==========================================================
``consensus/error_norm/agent_i``      ``||e_i||``, the local consensus error ``Upsilon_i(x)``
``consensus/state_norm/agent_i``      ``||x_i||`` (the leader sits at the origin)
``identifier/error_norm/agent_i``     ``||xtilde_i|| = ||x_i - xhat_i||`` (DNN identifier only)
``critic/bellman_error/agent_i``      ``delta_i = r_i + Wc_i' omega_i`` (no probe)
``critic/weights/agent_i/wNN``        ``Wc_i``, entry ``NN`` (from 01) of agent i's basis
``critic/gain_trace/agent_i``         ``trace(gamma_i)``
``critic/gain_min_eigenvalue/agent_i`` ``lambda_min(gamma_i)`` of the real block (reset floor)
``actor/weight_gap/agent_i``          ``||Wa_i - Wc_i||``
``actor/policy/agent_i[/uJ]``         ``u_i`` (without the probe); ``/uJ`` when ``m > 1``
``cost/accumulated/agent_i``          ``integral of r_i`` so far (SPEC section 2)
``time/simulated_s``                  ``t`` of the step
``perf/sim_seconds_per_wall_second``  speed over the last chunk (at the chunk's last step)
==================================== ==========================================================

A batch (``scenarios.count > 1``) adds ``scenarios/within_tolerance_fraction`` (the fraction of
scenarios whose every ``||x_i||`` is below ``scenarios.consensus_tolerance``; a diverged scenario
is frozen at its last good state) and ``scenarios/critic_weight_spread/agent_i`` (the largest
standard deviation across scenarios of an entry of ``Wc_i``).

At the start: the resolved config as a markdown table (``add_text("hyperparameters")``). At the
end: ``add_hparams`` with the final metrics (``final/...``) and the figures of
:mod:`aci.figures` (``add_figure``, tags ``figures/<name>``).

A resumed run opens the same directory with ``purge_step`` at its first new record, so records
that a killed run logged after its last checkpoint are hidden instead of doubled.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .trajectory import Trajectory


def flatten(data, prefix: str = "") -> dict:
    """Nested plain data as ``{"a.b.c": value}``; lists stay values."""
    out = {}
    if isinstance(data, dict) and data:
        for k, v in data.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def hyperparameter_table(cfg) -> str:
    """The resolved config as a markdown table, one row per leaf (CleanRL's habit)."""
    rows = [f"|{k}|{v}|" for k, v in flatten(cfg.to_dict()).items()]
    return "|parameter|value|\n|-|-|\n" + "\n".join(rows)


def _hparam_value(v):
    """``add_hparams`` takes numbers, strings and booleans; lists and None become strings."""
    if isinstance(v, (bool, int, float, str)):
        return v
    return str(v)


class TensorBoardLogger:
    """The TensorBoard event file of one run, in the run directory.

    Parameters
    ----------
    log_dir : path
    loop : ClosedLoop
        Evaluated at the recorded states.
    every : int
        Log records whose index is a multiple of ``every``.
    first_record : int
        Records before this index are already logged (a resumed run); also the ``purge_step``.
    scenario : int
        Which scenario of the batch is logged.
    tolerance : float
        A batch's ``scenarios/within_tolerance_fraction`` counts scenarios whose every
        ``||x_i||`` is below this.
    """

    def __init__(self, log_dir: Path, loop, *, every: int = 1, first_record: int = 0,
                 scenario: int = 0, tolerance: float = 0.01):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir),
                                    purge_step=first_record if first_record > 0 else None)
        self.loop, self.every, self.scenario = loop, every, scenario
        self.tolerance = tolerance
        self.logged = first_record
        """Records ``0..logged-1`` are in the log."""
        self.has_identifier = "xhat" in loop.layout
        self._tags = self._make_tags()

    def _make_tags(self) -> dict:
        N, m = self.loop.n_agents, self.loop.n_inputs
        n_basis = self.loop.critic.basis.n_basis_per_agent
        per_agent = lambda group: [f"{group}/agent_{i + 1}" for i in range(N)]  # noqa: E731
        return {
            "error_norm": per_agent("consensus/error_norm"),
            "state_norm": per_agent("consensus/state_norm"),
            "identifier_error": per_agent("identifier/error_norm"),
            "bellman_error": per_agent("critic/bellman_error"),
            "critic_weights": [[f"critic/weights/agent_{i + 1}/w{k + 1:02d}"
                                for k in range(n_basis[i])] for i in range(N)],
            "gain_trace": per_agent("critic/gain_trace"),
            "gain_min_eig": per_agent("critic/gain_min_eigenvalue"),
            "weight_gap": per_agent("actor/weight_gap"),
            "policy": [[f"actor/policy/agent_{i + 1}" + (f"/u{j + 1}" if m > 1 else "")
                        for j in range(m)] for i in range(N)],
            "cost": per_agent("cost/accumulated"),
        }

    # ------------------------------------------------------------------ start and chunks
    def log_hyperparameters(self, cfg) -> None:
        self.writer.add_text("hyperparameters", hyperparameter_table(cfg))

    def scalars(self, times: torch.Tensor, states: torch.Tensor) -> list[tuple[str, np.ndarray]]:
        """``(tag, values (T,))`` of every tag at the records ``states`` (T, B, D)."""
        traj = Trajectory.from_states(self.loop, times, states)
        s, tags = self.scenario, self._tags
        gain = self.loop.layout.unpack(states[:, s])["critic_gain"]
        min_eig = self.loop.critic.smallest_gain_eigenvalue(gain).cpu().numpy()
        gap = np.linalg.norm(traj.actor_weights[:, s] - traj.critic_weights[:, s], axis=-1)
        out = []
        for i in range(self.loop.n_agents):
            out.append((tags["error_norm"][i], np.linalg.norm(traj.error[:, s, i], axis=-1)))
            out.append((tags["state_norm"][i], np.linalg.norm(traj.x[:, s, i], axis=-1)))
            if self.has_identifier:
                out.append((tags["identifier_error"][i], traj.identifier_error[:, s, i]))
            out.append((tags["bellman_error"][i], traj.bellman_error[:, s, i]))
            for k, tag in enumerate(tags["critic_weights"][i]):
                out.append((tag, traj.critic_weights[:, s, i, k]))
            out.append((tags["gain_trace"][i], traj.critic_gain_trace[:, s, i]))
            out.append((tags["gain_min_eig"][i], min_eig[:, i]))
            out.append((tags["weight_gap"][i], gap[:, i]))
            for j, tag in enumerate(tags["policy"][i]):
                out.append((tag, traj.policy[:, s, i, j]))
            out.append((tags["cost"][i], traj.cost[:, s, i]))
        if traj.x.shape[1] > 1:
            norms = np.linalg.norm(traj.x, axis=-1)  # (T, B, N)
            out.append(("scenarios/within_tolerance_fraction",
                        (norms < self.tolerance).all(axis=2).mean(axis=1)))
            for i, m in enumerate(traj.n_basis):
                spread = traj.critic_weights[:, :, i, :m].std(axis=1).max(axis=1)
                out.append((f"scenarios/critic_weight_spread/agent_{i + 1}", spread))
        out.append(("time/simulated_s", traj.times))
        return out

    def log_records(self, times: list, states: list) -> int:
        """Log the records not logged yet (indices ``logged..len(states)-1``); returns how many."""
        end = min(len(times), len(states))
        index = [k for k in range(self.logged, end) if k % self.every == 0]
        self.logged = max(self.logged, end)
        if not index:
            return 0
        t = torch.tensor([times[k] for k in index], dtype=torch.float64)
        y = torch.stack([states[k] for k in index])
        series = self.scalars(t, y)
        self._write(index, series)
        self.writer.flush()
        return len(index)

    def _write(self, steps: list[int], series: list[tuple[str, np.ndarray]]) -> None:
        # One event per step holding every tag: the event file's checksum is computed in pure
        # Python, per event and per byte, so one event of 100 values costs about a fifth of 100
        # add_scalar calls (measured: 14 us against 78 us per value). What add_scalar would write,
        # value by value, is the same.
        from tensorboard.compat.proto.summary_pb2 import Summary

        file_writer = self.writer._get_file_writer()
        for j, step in enumerate(steps):
            values = [Summary.Value(tag=tag, simple_value=float(v[j])) for tag, v in series]
            file_writer.add_summary(Summary(value=values), global_step=step)

    def log_speed(self, step: int, sim_seconds_per_wall_second: float) -> None:
        self.writer.add_scalar("perf/sim_seconds_per_wall_second", sim_seconds_per_wall_second,
                               step)

    # ------------------------------------------------------------------ end
    def log_final(self, cfg, summary: dict, *, step: int, figures: dict | None = None) -> None:
        """``add_hparams`` with the final metrics, and the run's figures (``{name: Figure}``)."""
        hparams = {k: _hparam_value(v) for k, v in flatten(cfg.to_dict()).items()}
        metrics = {}
        for a in summary["agents"]:
            metrics[f"final/state_norm/agent_{a['agent']}"] = a["final_state_norm"]
            metrics[f"final/cost/agent_{a['agent']}"] = a["cost"]
        metrics["final/max_state_norm"] = max(a["final_state_norm"] for a in summary["agents"])
        metrics["final/total_cost"] = sum(a["cost"] for a in summary["agents"])
        metrics["final/diverged"] = float(summary["diverged"])
        batch = summary.get("scenarios")
        if batch is not None:
            metrics["scenarios/consensus_fraction"] = batch["consensus_fraction"]
            metrics["scenarios/diverged_fraction"] = batch["diverged_fraction"]
            for a in batch["agents"]:
                if a["critic_weights"] is not None:  # None: every scenario diverged
                    metrics[f"scenarios/critic_weight_std_max/agent_{a['agent']}"] = max(
                        a["critic_weights"]["std"])
        # run_name "." keeps the hparams session in the run's own directory, beside its scalars.
        self.writer.add_hparams(hparams, metrics, run_name=".", global_step=step)
        for name, fig in (figures or {}).items():
            self.writer.add_figure(f"figures/{name}", fig, global_step=step, close=True)

    def close(self) -> None:
        self.writer.close()
