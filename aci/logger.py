"""TensorBoard logging of a run (``torch.utils.tensorboard``), written as the records are evaluated.

Everything comes from each evaluation block of the recorded states (:class:`aci.records.RecordStream`
hands them to :meth:`TensorBoardLogger.log_block`, from :meth:`Trajectory.from_states`, which
evaluates the closed loop at the records); nothing is logged from inside the right-hand side.

**The global step is simulated time in milliseconds** (microseconds when ``solver.record_every``
is not a whole number of milliseconds; the tag ``time/simulated_s`` holds ``t`` in seconds
either way), so runs with different ``record_every`` or ``log.every`` line up on one axis.
Tags, per agent ``i`` numbered from 1 (scenario 0):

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
``cost/accumulated/agent_i``          ``integral of r_i`` so far (docs/method.md#cost)
``time/simulated_s``                  ``t`` of the step
``perf/sim_seconds_per_wall_second``  speed over the last chunk (at the chunk's last step)
==================================== ==========================================================

With extrapolation (docs/method.md#extrapolation): ``extrapolation/rank_condition/agent_i``
(``lambda_min((1/P) sum_k omega^k omega^k' / rho^k)`` at the record's points),
``extrapolation/bellman_error_rms/agent_i`` (what the fit leaves at the points) and
``critic/gain_norm/agent_i`` (``||gamma_i||``). With the concurrent identifier:
``identifier/stack_min_eigenvalue/agent_i`` (``lambda_min(sum_j Yint_j' Yint_j)``) and
``identifier/parameter_error/agent_i`` (``max |theta_hat_i - theta*|``, the model's truth).
With messages (:mod:`aci.channels`): ``network/age/agent_i`` (the age of the oldest value agent
``i`` holds of an agent upstream of it) and ``network/delivered/k->i`` (the fraction of the
messages on edge ``k -> i`` delivered so far).

A batch (``scenarios.count > 1``) adds ``scenarios/within_tolerance_fraction`` (the fraction of
scenarios whose every ``||x_i||`` is below ``scenarios.consensus_tolerance``; a diverged scenario
is frozen at its last good state) and ``scenarios/critic_weight_spread/agent_i`` (the largest
standard deviation across scenarios of an entry of ``Wc_i``).

**A large network** (more than :data:`aci.records.AUTO_ALL_AGENTS` agents), or one whose
``record.agents`` keeps only some agents in full, writes the per-agent tags of those agents only
(at most :data:`aci.records.AUTO_ALL_AGENTS`; ``auto`` keeps 8), and per quantity the
aggregate tags ``GROUP/qP`` (:func:`quantile_tag`: ``consensus/state_norm/q50`` is the median
over the agents of ``||x_i||``) of the quantiles ``record.quantiles``; ``critic/abs_bellman_error``
and ``actor/policy_norm`` aggregate ``|delta_i|`` and ``||u_i||``.

At the start: the resolved config as a markdown table (``add_text("hyperparameters")``) and a
custom-scalars layout (:func:`custom_scalars_layout`: the CUSTOM SCALARS tab shows one chart per
quantity with every agent on it). At the end: the hparams summaries with the final metrics
(``final/...``) and the figures of :mod:`aci.figures` as images (tags ``figures/<name>``: the
run directory's PNG files, not drawn a second time).

**One event file per run.** The hparams summaries go into the run's own file (torch's
``add_hparams`` would open a second one), and a resumed run appends to the file it finds, after
cutting off a record that a killed run left half-written; it then writes TensorBoard's purge
marker (``purge_step``) at its first new step, so that records a killed run logged after its last
checkpoint are hidden instead of doubled.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

from .records import AUTO_ALL_AGENTS, sample_agents
from .trajectory import Trajectory

EVENT_FILES = "events.out.tfevents.*"
MAX_DIAGNOSTIC_NUMBERS = 2**24
"""Numbers of the extrapolation diagnostics' largest intermediate per call (128 MiB in float64):
on 100 agents with 50 points and M = 36 one record is 6.5 M, so blocks are logged a few records
at a time."""


def step_unit(record_every: float) -> float:
    """Seconds per global step: 1e-3 (milliseconds) when ``record_every`` is a whole number of
    milliseconds, else 1e-6."""
    ms = record_every * 1e3
    return 1e-3 if abs(ms - round(ms)) <= 1e-9 * max(ms, 1.0) and round(ms) >= 1 else 1e-6


def quantile_tag(q: float) -> str:
    """``q50`` for the median: an aggregate tag's last part, the quantile in percent."""
    return f"q{100 * q:g}"


def custom_scalars_layout(n_agents: int, *, agents=None, aggregate: bool = False) -> dict:
    """TensorBoard's custom-scalars layout: one chart per quantity, every agent overlaid.

    ``{category: {chart title: ["Multiline", [tag regex, ...]]}}``; the weights get one chart
    per agent of ``agents`` (0-based, default every agent; its basis functions overlaid), since
    agents' weights are different functions. With ``aggregate``, one more chart per quantity
    overlays its quantiles over the agents (``.../qP``).
    """
    every = r"agent_\d+"
    per_quantity = {
        "consensus": {
            "||e_i||, local consensus error": ["Multiline", [rf"consensus/error_norm/{every}$"]],
            "||x_i||, distance to the leader": ["Multiline", [rf"consensus/state_norm/{every}$"]],
        },
        "critic": {
            "delta_i, Bellman error": ["Multiline", [rf"critic/bellman_error/{every}$"]],
            "trace(gamma_i)": ["Multiline", [rf"critic/gain_trace/{every}$"]],
            "lambda_min(gamma_i)": ["Multiline", [rf"critic/gain_min_eigenvalue/{every}$"]],
        },
        "identifier": {
            "||x_i - xhat_i||, identifier error": ["Multiline",
                                                   [rf"identifier/error_norm/{every}$"]],
        },
        "actor": {
            "||Wa_i - Wc_i||": ["Multiline", [rf"actor/weight_gap/{every}$"]],
            "u_i, policy (no probe)": ["Multiline", [rf"actor/policy/{every}(/u\d+)?$"]],
        },
        "cost": {
            "integral of r_i": ["Multiline", [rf"cost/accumulated/{every}$"]],
        },
        "learning without a probe": {
            "rank condition at the points": ["Multiline",
                                             [rf"extrapolation/rank_condition/{every}$"]],
            "RMS Bellman error at the points": ["Multiline",
                                                [rf"extrapolation/bellman_error_rms/{every}$"]],
            "||gamma_i||": ["Multiline", [rf"critic/gain_norm/{every}$"]],
            "lambda_min of the history stack": ["Multiline",
                                                [rf"identifier/stack_min_eigenvalue/{every}$"]],
            "max |theta_hat - theta*|": ["Multiline",
                                         [rf"identifier/parameter_error/{every}$"]],
        },
        "critic weights": {
            f"Wc_{i + 1} (agent {i + 1})": ["Multiline",
                                            [rf"critic/weights/agent_{i + 1}/w\d+$"]]
            for i in (range(n_agents) if agents is None else agents)
        },
    }
    if aggregate:
        quantile = r"q[\d.e+-]+$"
        per_quantity["over the agents (quantiles)"] = {
            f"{group}, quantiles": ["Multiline", [rf"{group}/{quantile}"]]
            for group in ("consensus/error_norm", "consensus/state_norm", "critic/abs_bellman_error",
                          "identifier/error_norm", "actor/weight_gap", "actor/policy_norm",
                          "cost/accumulated", "critic/gain_trace", "critic/gain_min_eigenvalue",
                          "extrapolation/rank_condition", "extrapolation/bellman_error_rms",
                          "critic/gain_norm", "identifier/stack_min_eigenvalue",
                          "identifier/parameter_error")}
    return per_quantity


# ---------------------------------------------------------------------------- the event file
def _masked_crc(data: bytes) -> int:
    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c

    return masked_crc32c(data)


def whole_records_end(path: Path) -> int:
    """Bytes of ``path`` (a TFRecord event file) up to its last whole record.

    A record is a little-endian ``uint64`` length, the masked CRC of those 8 bytes, the data and
    its masked CRC. The headers are checked record by record and the last record's data too: a
    killed writer leaves at most one record cut short.
    """
    data = Path(path).read_bytes()
    pos = last = 0
    while pos + 12 <= len(data):
        header = data[pos:pos + 8]
        if struct.unpack("<I", data[pos + 8:pos + 12])[0] != _masked_crc(header):
            break
        (length,) = struct.unpack("<Q", header)
        end = pos + 12 + length + 4
        if end > len(data):
            break
        last, pos = pos, end
    if pos > 0:
        (length,) = struct.unpack("<Q", data[last:last + 8])
        body = data[last + 12:last + 12 + length]
        if struct.unpack("<I", data[last + 12 + length:pos])[0] != _masked_crc(body):
            pos = last
    return pos


def _appending_file_writer(path: Path):
    """torch's ``FileWriter`` on an existing event file, opened for appending."""
    from tensorboard.summary.writer.event_file_writer import EventFileWriter, _AsyncWriter
    from tensorboard.summary.writer.record_writer import RecordWriter
    from torch.utils.tensorboard.writer import FileWriter

    end = whole_records_end(path)
    with open(path, "r+b") as f:
        f.truncate(end)
    events = EventFileWriter.__new__(EventFileWriter)  # its __init__ would create a new file
    events._logdir, events._file_name = str(path.parent), str(path)
    events._general_file_writer = open(path, "ab")  # noqa: SIM115 - closed by close()
    events._async_writer = _AsyncWriter(RecordWriter(events._general_file_writer), 10, 120)
    writer = FileWriter.__new__(FileWriter)
    writer.event_writer = events
    return writer


class _RunWriter(SummaryWriter):
    """A ``SummaryWriter`` that, resuming, appends to the run's event file instead of opening a
    second one; ``purge_step`` then hides what a killed run logged from that step on."""

    def __init__(self, log_dir: Path, *, resume_step: int | None = None):
        self._resume_step = resume_step
        super().__init__(log_dir=str(log_dir))

    def _get_file_writer(self):
        if self.all_writers is None or self.file_writer is None:
            existing = sorted(Path(self.log_dir).glob(EVENT_FILES))
            if self._resume_step is not None and existing:
                self.file_writer = _appending_file_writer(existing[-1])
            else:
                self.file_writer = super()._get_file_writer()
            self.all_writers = {self.file_writer.get_logdir(): self.file_writer}
            if self._resume_step is not None:
                from tensorboard.compat.proto.event_pb2 import Event, SessionLog

                self.file_writer.add_event(Event(step=self._resume_step,
                                                 file_version="brain.Event:2"))
                self.file_writer.add_event(Event(step=self._resume_step,
                                                 session_log=SessionLog(status=SessionLog.START)))
        return self.file_writer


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
    record_every : float
        Seconds between records (``solver.record_every``): record ``k`` is logged at step
        ``round(k * record_every / step_unit(record_every))``.
    first_record : int
        Records before this index are already logged.
    resume : bool
        A resumed run: the event file in ``log_dir`` is appended to, with the purge marker at
        ``first_record``'s step (what the earlier run logged from there on is hidden).
    agents : sequence of int, optional
        The agents (0-based) that get per-agent tags (default: every agent; more than
        :data:`aci.records.AUTO_ALL_AGENTS` are sampled down to 8).
    quantiles : sequence of float
        The aggregate tags' quantiles over the agents, written where not every agent has its
        own tags.
    scenario : int
        Which scenario of the batch is logged.
    tolerance : float
        A batch's ``scenarios/within_tolerance_fraction`` counts scenarios whose every
        ``||x_i||`` is below this.
    """

    def __init__(self, log_dir: Path, loop, *, every: int = 1, record_every: float = 0.01,
                 first_record: int = 0, resume: bool = False, agents=None,
                 quantiles=(0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0), scenario: int = 0,
                 tolerance: float = 0.01):
        self.steps_per_record = record_every / step_unit(record_every)
        self.writer = _RunWriter(log_dir, resume_step=self.step(first_record)
                                 if resume or first_record > 0 else None)
        self.loop, self.every, self.scenario = loop, every, scenario
        self.tolerance = tolerance
        self.logged = first_record
        """Records ``0..logged-1`` are in the log."""
        self.has_identifier = "xhat" in loop.layout
        N = loop.n_agents
        agents = list(range(N)) if agents is None else [int(a) for a in agents]
        self.agents = agents if len(agents) <= AUTO_ALL_AGENTS else sample_agents(N, 8)
        """The agents with per-agent tags."""
        self.aggregate = len(self.agents) < N
        """Whether the quantile tags over the agents are written (not every agent has its own)."""
        self.quantiles = tuple(float(q) for q in quantiles)
        self._tags = self._make_tags()

    def _make_tags(self) -> dict:
        m = self.loop.n_inputs
        n_basis = self.loop.critic.basis.n_basis_per_agent
        per_agent = lambda group: {i: f"{group}/agent_{i + 1}" for i in self.agents}  # noqa: E731
        return {
            "error_norm": per_agent("consensus/error_norm"),
            "state_norm": per_agent("consensus/state_norm"),
            "identifier_error": per_agent("identifier/error_norm"),
            "bellman_error": per_agent("critic/bellman_error"),
            "critic_weights": {i: [f"critic/weights/agent_{i + 1}/w{k + 1:02d}"
                                   for k in range(n_basis[i])] for i in self.agents},
            "gain_trace": per_agent("critic/gain_trace"),
            "gain_min_eig": per_agent("critic/gain_min_eigenvalue"),
            "weight_gap": per_agent("actor/weight_gap"),
            "policy": {i: [f"actor/policy/agent_{i + 1}" + (f"/u{j + 1}" if m > 1 else "")
                           for j in range(m)] for i in self.agents},
            "cost": per_agent("cost/accumulated"),
        }

    def step(self, record: int) -> int:
        """The global step of record ``record``: its simulated time in the step unit."""
        return round(record * self.steps_per_record)

    # ------------------------------------------------------------------ start and chunks
    def log_hyperparameters(self, cfg) -> None:
        """The config table and the custom-scalars layout (once, at the start of a run)."""
        self.writer.add_text("hyperparameters", hyperparameter_table(cfg))
        self.writer.add_custom_scalars(custom_scalars_layout(self.loop.n_agents, agents=self.agents,
                                                             aggregate=self.aggregate))

    def _quantile_tags(self, group: str, values: np.ndarray) -> list[tuple[str, np.ndarray]]:
        """``group/qP`` (P the quantile in percent) over the agents of ``values`` (T, N)."""
        q = np.quantile(values, self.quantiles, axis=-1)  # (Q, T)
        return [(f"{group}/{quantile_tag(p)}", q[k]) for k, p in enumerate(self.quantiles)]

    def scalars(self, traj: Trajectory, states: torch.Tensor) -> list[tuple[str, np.ndarray]]:
        """``(tag, values (T,))`` of every tag at the records ``traj`` (every agent) of the
        states ``states`` (T, B, D)."""
        s, tags = self.scenario, self._tags
        min_eig = self.loop.smallest_gain_eigenvalue(self.loop.layout.unpack(states[:, s])).cpu().numpy()
        gap = np.linalg.norm(traj.actor_weights[:, s] - traj.critic_weights[:, s], axis=-1)
        error_norm = np.linalg.norm(traj.error[:, s], axis=-1)
        state_norm = np.linalg.norm(traj.x[:, s], axis=-1)
        out = []
        for i in self.agents:
            out.append((tags["error_norm"][i], error_norm[:, i]))
            out.append((tags["state_norm"][i], state_norm[:, i]))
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
        if self.aggregate:
            groups = {"consensus/error_norm": error_norm, "consensus/state_norm": state_norm,
                      "critic/abs_bellman_error": np.abs(traj.bellman_error[:, s]),
                      "critic/gain_trace": traj.critic_gain_trace[:, s],
                      "critic/gain_min_eigenvalue": min_eig, "actor/weight_gap": gap,
                      "actor/policy_norm": np.linalg.norm(traj.policy[:, s], axis=-1),
                      "cost/accumulated": traj.cost[:, s]}
            if self.has_identifier:
                groups["identifier/error_norm"] = traj.identifier_error[:, s]
            for group, values in groups.items():
                out.extend(self._quantile_tags(group, values))
        if traj.x.shape[1] > 1:
            norms = np.linalg.norm(traj.x, axis=-1)  # (T, B, N)
            out.append(("scenarios/within_tolerance_fraction",
                        (norms < self.tolerance).all(axis=2).mean(axis=1)))
            for i in self.agents:
                m = traj.n_basis[i]
                spread = traj.critic_weights[:, :, i, :m].std(axis=1).max(axis=1)
                out.append((f"scenarios/critic_weight_spread/agent_{i + 1}", spread))
        out.extend(self._model_based(states[:, s]))
        if traj.message_age is not None:  # messages (aci.channels)
            from .channels import edge_labels

            for i in self.agents:
                out.append((f"network/age/agent_{i + 1}", traj.message_age[:, s, i]))
            for i, slot, name in edge_labels(self.loop.graph):
                out.append((f"network/delivered/{name}", traj.delivered_fraction[:, s, i, slot]))
        out.append(("time/simulated_s", traj.times))
        return out

    def _model_based(self, states: torch.Tensor) -> list[tuple[str, np.ndarray]]:
        """Extrapolation's and the concurrent identifier's curves (none without them): per
        agent the rank condition at the points, the points' RMS Bellman error, ``||gamma_i||``,
        the stack's ``lambda_min`` and ``max |theta_hat - theta*|`` (the truth is the model's)."""
        loop, out = self.loop, []
        with torch.no_grad():
            # each (T, N): records as the batch, in slices whose points' regressors and gains
            # (rows x P x N x M^2 numbers) stay within MAX_DIAGNOSTIC_NUMBERS
            rows = len(states)
            if loop.extrapolation is not None:
                M = max(loop.critic.basis.n_basis_per_agent)
                per_row = loop.extrapolation.n_points * loop.n_agents * M * M
                rows = max(1, MAX_DIAGNOSTIC_NUMBERS // per_row)
            pieces = [loop.extrapolation_diagnostics(states[a:a + rows]) for a in range(0, len(states), rows)]
            diag = {k: torch.cat([p[k] for p in pieces]) for k in pieces[0]}
            ident = loop.identifier
            if hasattr(ident, "stack_eigenvalue"):
                p = loop.layout.unpack(states)
                diag["stack_min_eigenvalue"] = ident.stack_eigenvalue(p)
                truth = loop.dynamics.true_parameters().to(states)
                diag["parameter_error"] = (p["theta_hat"] - truth).abs().amax(-1)
        groups = {"rank_condition": "extrapolation/rank_condition",
                  "points_bellman_rms": "extrapolation/bellman_error_rms",
                  "gain_norm": "critic/gain_norm",
                  "stack_min_eigenvalue": "identifier/stack_min_eigenvalue",
                  "parameter_error": "identifier/parameter_error"}
        for key, values in diag.items():
            v = values.cpu().numpy()
            for i in self.agents:
                out.append((f"{groups[key]}/agent_{i + 1}", v[:, i]))
            if self.aggregate:
                out.extend(self._quantile_tags(groups[key], v))
        return out

    def log_block(self, traj: Trajectory, states: torch.Tensor, first_record: int) -> int:
        """Log the records of ``traj`` (every agent; its row ``j`` is record ``first_record + j``,
        of the state ``states[j]``) not logged yet; returns how many."""
        end = first_record + len(traj)
        index = [k for k in range(max(self.logged, first_record), end) if k % self.every == 0]
        self.logged = max(self.logged, end)
        if not index:
            return 0
        rows = [k - first_record for k in index]
        sub = traj._with({k: v[rows] for k, v in traj._over_time().items()}, None)
        series = self.scalars(sub, states[rows])
        self._write([self.step(k) for k in index], series)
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

    def log_speed(self, record: int, sim_seconds_per_wall_second: float) -> None:
        self.writer.add_scalar("perf/sim_seconds_per_wall_second", sim_seconds_per_wall_second,
                               self.step(record))

    # ------------------------------------------------------------------ end
    def log_final(self, cfg, summary: dict, *, record: int, figures: dict | None = None) -> None:
        """The hparams summaries with the final metrics, and the run's figures
        (``{name: PNG bytes}``, :func:`aci.figures.render_figures`), at the step of record
        ``record``."""
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        hparams = {k: _hparam_value(v) for k, v in flatten(cfg.to_dict()).items()}
        metrics = {}
        selected = set(self.agents)
        for a in summary["agents"]:
            if a["agent"] - 1 not in selected:  # a large network: the per-agent tags' agents
                continue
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
                if a["critic_weights"] is not None and a["agent"] - 1 in selected:  # None: every scenario diverged
                    metrics[f"scenarios/critic_weight_std_max/agent_{a['agent']}"] = max(
                        a["critic_weights"]["std"])
        # What add_hparams writes, but into this run's event file: add_hparams opens a second
        # writer, hence a second file.
        step = self.step(record)
        file_writer = self.writer._get_file_writer()
        for summary_proto in hparams_summaries(hparams, metrics):
            file_writer.add_summary(summary_proto, step)
        for tag, value in metrics.items():
            self.writer.add_scalar(tag, value, step)
        for name, png in (figures or {}).items():
            file_writer.add_summary(_png_summary(f"figures/{name}", png), step)

    def close(self) -> None:
        self.writer.close()


def _png_summary(tag: str, png: bytes):
    """An image summary that holds ``png`` (PNG bytes) as they are: what ``add_figure`` writes,
    without drawing the figure again. Size and channels come from the PNG's ``IHDR`` header."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    if png[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{tag}: not PNG bytes (first bytes {png[:8]!r})")
    width, height = struct.unpack(">II", png[16:24])
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(png[25], 3)  # IHDR colour type (3: palette, RGB)
    image = Summary.Image(height=height, width=width, colorspace=channels,
                          encoded_image_string=png)
    return Summary(value=[Summary.Value(tag=tag, image=image)])
