"""The recorded trajectory of a run, the quantities derived from it, and the run's summary.

Derived quantities (controls, Bellman errors, identifier errors) are recomputed from the saved
states with :meth:`ClosedLoop.evaluate`, vectorised over time, so the right-hand side never logs.

The states are evaluated in blocks of :func:`block_records` records that start at multiples of
it, counted from record 0: record ``k``'s row is always evaluated together with the same other
rows, however the run was cut into parts. So a run interrupted and resumed writes the same
``trajectory.npz`` bitwise as one that was not, while the checkpoint holds only the states of the
block it stopped in (:mod:`aci.checkpoint`). The records before it stream to ``trajectory.parts``
as they are evaluated (:mod:`aci.records`, which also applies the recording policy), and are
consolidated into ``trajectory.npz`` when the run stops; neither the run nor the consolidation
holds the whole trajectory in memory.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

BLOCK_RECORDS = 50
"""Records per evaluation block (fewer for large batches and states, see :func:`block_records`).
A resumed run re-evaluates the block it stopped in, so the checkpoint holds at most this many
states."""
MAX_ROWS = 4096
"""Rows (records x scenarios) per call of :meth:`ClosedLoop.evaluate`: bounds its memory."""
MAX_BLOCK_NUMBERS = 2**22
"""Numbers (records x scenarios x state size) of one block's states, 32 MiB in float64: bounds
what the run holds of its states and what the checkpoint holds (one record of a state larger
than this)."""
PARTS = "trajectory.parts"
"""The folder of a run directory that its records stream to, one ``.npz`` file per part
(:meth:`Trajectory.save_part`), until they are consolidated into ``trajectory.npz``."""

SERIES = ("x", "error", "policy", "applied_input", "critic_weights", "actor_weights",
          "critic_gain_trace", "bellman_error", "identifier_error", "cost", "theta_hat",
          "parameter_error", "message_age", "delivered_fraction")
"""The per-agent arrays of a :class:`Trajectory`, each (T, B, K, ...)."""


def block_records(n_scenarios: int, state_size: int = 0) -> int:
    """Records per evaluation block for a batch of ``n_scenarios`` states of ``state_size``
    numbers: ``BLOCK_RECORDS``, or fewer so that a block's rows stay within ``MAX_ROWS`` and its
    states within ``MAX_BLOCK_NUMBERS`` (0: the state's size not counted)."""
    by_numbers = MAX_BLOCK_NUMBERS // max(n_scenarios * state_size, 1)
    return max(1, min(BLOCK_RECORDS, MAX_ROWS // max(n_scenarios, 1), by_numbers))


def block_start(record: int, n_scenarios: int, state_size: int = 0) -> int:
    """The first record of the evaluation block that holds ``record``."""
    size = block_records(n_scenarios, state_size)
    return record // size * size


@dataclass
class Trajectory:
    """Arrays of a run, time first: ``times`` (T,), the :data:`SERIES` (T, B, K, ...).

    The per-agent arrays hold every agent (``K = N``) or, where the recording policy keeps only
    some in full (docs/guide.md#recording), the agents ``agents`` (0-based, sorted); then ``ends``
    holds records 0 and T-1 of every agent, and :meth:`first` and :meth:`last` read every agent's
    either way. ``statistics`` (``{name: (T, B, Q)}``, :data:`aci.records.STATISTICS`) holds the
    ``quantiles`` (Q,) over the agents at every record, where the policy asks for them.

    Weights are trimmed to each agent's basis size when read through :meth:`critic_weights_of`.
    ``theta_hat`` and ``parameter_error`` exist (else ``None``) only with the concurrent
    identifier (docs/method.md#extrapolation), ``parameter_error`` only where the dynamics know ``theta*``.
    ``message_age`` and ``delivered_fraction`` exist only with messages (:mod:`aci.channels`).
    """

    times: np.ndarray
    x: np.ndarray                 # (T, B, N, n)
    error: np.ndarray             # e (T, B, N, n)
    policy: np.ndarray            # u without probe (T, B, N, m)
    applied_input: np.ndarray     # u + probe (T, B, N, m)
    critic_weights: np.ndarray    # (T, B, N, M), zero-padded
    actor_weights: np.ndarray     # (T, B, N, M)
    critic_gain_trace: np.ndarray  # trace(gamma_i) (T, B, N)
    bellman_error: np.ndarray     # delta (T, B, N)
    identifier_error: np.ndarray  # ||x - xhat|| (T, B, N), zero for the exact identifier
    cost: np.ndarray              # integral of r_i (T, B, N)
    n_basis: list                 # M_i per agent, every agent
    theta_hat: np.ndarray | None = None        # concurrent identifier's estimate (T, B, N, p)
    parameter_error: np.ndarray | None = None  # ||theta_hat - theta*|| (T, B, N), truth known
    message_age: np.ndarray | None = None      # age of the oldest value agent i holds (T, B, N)
    delivered_fraction: np.ndarray | None = None  # per in-neighbour slot (T, B, N, K_in), so far
    agents: np.ndarray | None = None           # (K,) the agents of the arrays; None: every agent
    quantiles: np.ndarray | None = None        # (Q,) of statistics
    statistics: dict | None = None             # {name: (T, B, Q)} quantiles over the agents
    ends: Trajectory | None = None             # records 0 and T-1 of every agent (with agents)

    @classmethod
    def from_states(cls, loop, times: torch.Tensor, states: torch.Tensor, *,
                    first_record: int = 0) -> Trajectory:
        """Recompute every derived quantity at the recorded ``states`` (T, B, D).

        ``states[j]`` is record ``first_record + j``; the rows are evaluated in the blocks of
        :func:`block_start`, so that the result for a record does not depend on where the given
        range starts or ends, only on the blocks it covers.
        """
        T, B, D = states.shape
        size = block_records(B, D)
        # Block boundaries relative to the given range: multiples of size counted from record 0.
        cuts = sorted({0, T, *range(block_start(first_record, B, D) + size - first_record, T, size)})
        pieces = []
        with torch.no_grad():
            for a, b in zip(cuts[:-1], cuts[1:], strict=True):
                flat = states[a:b].reshape((b - a) * B, D)
                t_flat = times[a:b].to(states.dtype).repeat_interleave(B)
                for start in range(0, flat.shape[0], MAX_ROWS):  # only when B > MAX_ROWS
                    sl = slice(start, start + MAX_ROWS)
                    pieces.append(_derived(loop, t_flat[sl], flat[sl]))
        arrays = {k: torch.cat([pc[k] for pc in pieces]).cpu().numpy() for k in pieces[0]}
        arrays = {k: v.reshape(T, B, *v.shape[1:]) for k, v in arrays.items()}
        return cls(times=times.cpu().numpy(), n_basis=list(loop.critic.basis.n_basis_per_agent),
                   **arrays)

    # ------------------------------------------------------------------ records and agents
    def _over_time(self) -> dict:
        """``{name: array}`` of everything with a time axis first."""
        out = {"times": self.times}
        out.update({k: getattr(self, k) for k in SERIES if getattr(self, k) is not None})
        out.update({f"statistics_{k}": v for k, v in (self.statistics or {}).items()})
        return out

    def _with(self, arrays: dict, ends) -> Trajectory:
        series = {k: arrays[k] for k in SERIES if k in arrays}
        stats = {k[len("statistics_"):]: v for k, v in arrays.items() if k.startswith("statistics_")}
        return type(self)(times=arrays["times"], n_basis=list(self.n_basis), agents=self.agents,
                          quantiles=self.quantiles, statistics=stats or None, ends=ends, **series)

    def rows(self, start: int, stop: int) -> Trajectory:
        """Records ``start..stop-1``; without ``ends`` (those of the rows are not known here)."""
        return self._with({k: v[start:stop] for k, v in self._over_time().items()}, None)

    @classmethod
    def concatenate(cls, parts: list[Trajectory]) -> Trajectory:
        """Consecutive parts of one run, in time order (``ends`` from the last part)."""
        pieces = [p._over_time() for p in parts]
        arrays = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
        return parts[0]._with(arrays, parts[-1].ends)

    def head(self, n_records: int) -> Trajectory:
        """The first ``n_records`` records."""
        return self.rows(0, n_records)

    def __len__(self) -> int:
        return len(self.times)

    @property
    def n_agents(self) -> int:
        """``N``, every agent of the run (the arrays may hold fewer)."""
        return len(self.n_basis)

    @property
    def recorded(self) -> list[int]:
        """The agents (0-based) of the per-agent arrays, in their order."""
        return list(range(self.n_agents)) if self.agents is None else [int(a) for a in self.agents]

    def column(self, agent: int) -> int:
        """Where agent ``agent`` (0-based) is in the per-agent arrays."""
        if self.agents is None:
            return agent
        found = np.flatnonzero(self.agents == agent)
        if not len(found):
            raise KeyError(f"agent {agent + 1} is not among the agents recorded in full "
                           f"({', '.join(str(a + 1) for a in self.recorded)}); see record.agents")
        return int(found[0])

    def first(self, name: str) -> np.ndarray:
        """``name`` of every agent at record 0, (B, N, ...)."""
        return getattr(self if self.ends is None else self.ends, name)[0]

    def last(self, name: str) -> np.ndarray:
        """``name`` of every agent at the last record, (B, N, ...)."""
        return getattr(self if self.ends is None else self.ends, name)[-1]

    def critic_weights_of(self, agent: int, scenario: int = 0) -> np.ndarray:
        """Agent ``agent``'s (0-based) critic weights over time, (T, M_i)."""
        return self.critic_weights[:, scenario, self.column(agent), : self.n_basis[agent]]

    # ------------------------------------------------------------------ files
    def arrays(self) -> dict:
        """Everything as named arrays, the keys of ``trajectory.npz`` (docs/guide.md#run-directory)."""
        arrays = self._over_time()
        if self.agents is not None:
            arrays["agents"] = np.asarray(self.agents)
        if self.quantiles is not None:
            arrays["quantiles"] = np.asarray(self.quantiles)
        if self.ends is not None:
            arrays.update({f"ends_{k}": v for k, v in self.ends._over_time().items()})
        arrays["n_basis"] = np.asarray(self.n_basis)
        return arrays

    @classmethod
    def from_arrays(cls, data: dict) -> Trajectory:
        data = dict(data)
        n_basis = [int(m) for m in data.pop("n_basis")]
        ends = {k[len("ends_"):]: data.pop(k) for k in list(data) if k.startswith("ends_")}
        stats = {k[len("statistics_"):]: data.pop(k) for k in list(data) if k.startswith("statistics_")}
        traj = cls(n_basis=n_basis, statistics=stats or None, **data)
        if ends:
            traj.ends = cls(n_basis=n_basis, agents=None, **ends)
        return traj

    def save(self, path: Path) -> None:
        atomic_write(path, lambda f: np.savez_compressed(f, **self.arrays()), binary=True)

    @classmethod
    def load(cls, path: Path) -> Trajectory:
        """``trajectory.npz``; where a run stopped before writing it (killed), the records it
        streamed to ``trajectory.parts`` beside it."""
        path = Path(path)
        parts = path.parent / PARTS
        if not path.is_file() and path.name == "trajectory.npz" and parts.is_dir() and part_files(parts):
            return cls.concatenate([cls.load(p) for _, _, p in part_files(parts)])
        with np.load(path) as data:
            return cls.from_arrays({k: data[k] for k in data.files})


def part_files(folder: Path) -> list[tuple[int, int, Path]]:
    """``(first record, end record, path)`` of the parts in ``folder``, in record order."""
    out = []
    for p in Path(folder).glob("*.npz"):
        a, _, b = p.stem.partition("-")
        if a.isdigit() and b.isdigit():
            out.append((int(a), int(b), p))
    return sorted(out)


def part_path(folder: Path, start: int, stop: int) -> Path:
    return Path(folder) / f"{start:09d}-{stop:09d}.npz"


def write_consolidated(path: Path, pieces) -> None:
    """``trajectory.npz`` of consecutive pieces (part files or :class:`Trajectory`), written array
    by array and piece by piece: the file never exists whole in memory, only one piece's array."""
    pieces = list(pieces)

    def array_of(piece, key) -> np.ndarray:
        if isinstance(piece, Trajectory):
            return piece.arrays()[key]
        with np.load(piece) as data:
            return data[key]

    def keys_of(piece) -> list:
        if isinstance(piece, Trajectory):
            return list(piece.arrays())
        with np.load(piece) as data:
            return list(data.files)

    keys = keys_of(pieces[0])
    over_time = [k for k in keys if k == "times" or k in SERIES or k.startswith("statistics_")]
    lengths = [len(array_of(p, "times")) for p in pieces]

    def write(f):
        with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
            for key in over_time:
                like = array_of(pieces[0], key)
                header = np.lib.format.header_data_from_array_1_0(like)
                header.update(shape=(sum(lengths), *like.shape[1:]), fortran_order=False)  # C order below
                with zf.open(f"{key}.npy", "w", force_zip64=True) as fid:
                    np.lib.format.write_array_header_2_0(fid, header)
                    for piece in pieces:
                        fid.write(np.ascontiguousarray(array_of(piece, key), dtype=like.dtype).tobytes())
            for key in keys_of(pieces[-1]):  # constant over time (agents, n_basis) or the last ends
                if key not in over_time:
                    with zf.open(f"{key}.npy", "w", force_zip64=True) as fid:
                        np.lib.format.write_array(fid, np.asanyarray(array_of(pieces[-1], key)),
                                                  allow_pickle=False)

    atomic_write(path, write, binary=True)


def _derived(loop, t: torch.Tensor, y: torch.Tensor) -> dict:
    """The recorded quantities at rows ``y`` (R, D), times ``t`` (R,); after a link failure
    each row under the graph of its time (:meth:`aci.link_failures.LinkFailures.by_epoch`)."""
    failures = getattr(loop, "link_failures", None)
    if failures is not None and failures.n_epochs > 1:
        return failures.by_epoch(loop, t, y, _derived_now)
    return _derived_now(loop, t, y)


def _derived_now(loop, t: torch.Tensor, y: torch.Tensor) -> dict:
    ev = loop.evaluate(t, y)
    p = ev.parts
    xt = (p["x"] - p["xhat"]).norm(dim=-1) if "xhat" in p else torch.zeros_like(p["cost"])
    out = dict(x=p["x"], error=ev.error, policy=ev.policy, applied_input=ev.applied_input,
               critic_weights=p["critic_weights"], actor_weights=p["actor_weights"],
               critic_gain_trace=loop.critic_gain_trace(p),
               bellman_error=ev.bellman_error, identifier_error=xt, cost=p["cost"])
    if "theta_hat" in p:  # the concurrent identifier (docs/method.md#extrapolation)
        out["theta_hat"] = p["theta_hat"]
        truth = true_parameters(loop)
        if truth is not None:
            out["parameter_error"] = (p["theta_hat"] - truth.to(p["theta_hat"])).norm(dim=-1)
    if loop.channels is not None:  # messages (aci.channels)
        out["message_age"] = loop.channels.age(t, p)
        out["delivered_fraction"] = loop.channels.delivered_per_slot(loop.ops, p)
    return out


def true_parameters(loop) -> torch.Tensor | None:
    """``theta*`` (p,) or (N, p) of the loop's dynamics, or ``None`` where they do not know it."""
    try:
        return loop.dynamics.true_parameters()
    except NotImplementedError:
        return None


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def atomic_write(path: Path, write, *, binary: bool = False) -> None:
    """Write through a temporary file in the same folder and rename: never a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates the file for its owner only; give it the mode open() would have.
        os.chmod(tmp, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def failed_agents(final_x: np.ndarray, tolerance: float) -> list[int]:
    """The agents (1-based) whose ``||x_i(T)||`` is not below ``tolerance`` (NaN counts as failed);
    ``final_x`` (N, n)."""
    norms = np.linalg.norm(final_x, axis=-1)
    return [i + 1 for i in range(len(norms)) if not norms[i] < tolerance]


def actors_at_bound(traj: Trajectory, bounds, *, fraction: float = 1 - 1e-6) -> list[int]:
    """The agents (1-based) whose final ``||Wa_i||`` is at least ``fraction`` of their projection
    bound (``bounds[i]``, ``actor.bound``) in some scenario: the projection, not the critic, then
    shapes their policy (``Wa`` can sit at the bound while ``||Wc||`` is far beyond it). A held
    actor sits on the bound or, by a step's rate, just outside it; one that reaches 1 - 1e-6 of it
    from inside without being held is a coincidence this test accepts."""
    norms = np.linalg.norm(traj.last("actor_weights"), axis=-1)  # (B, N); padded weights are 0
    return [i + 1 for i, bound in enumerate(bounds)
            if math.isfinite(bound) and bool((norms[:, i] >= fraction * bound).any())]


def summarize(traj: Trajectory, *, wall_time_s: float, n_steps: int, step_size: float,
              method: str, scenario: int = 0, consensus_tolerance: float | None = None,
              scenario_diverged: bool = False, **extra) -> dict:
    """The ``summary.json`` of a run (format in docs/guide.md#run-directory).

    With ``consensus_tolerance``, it holds ``consensus`` (``scenario`` never diverged, flagged by
    ``scenario_diverged``, and every ``||x_i(T)|| < consensus_tolerance``) and ``failed_agents``
    (:func:`failed_agents`).
    """
    agents = []
    x, cost = traj.last("x")[scenario], traj.last("cost")[scenario]
    critic, actor = traj.last("critic_weights")[scenario], traj.last("actor_weights")[scenario]
    theta_hat = None if traj.theta_hat is None else traj.last("theta_hat")[scenario]
    parameter_error = None if traj.parameter_error is None else traj.last("parameter_error")[scenario]
    for i, m in enumerate(traj.n_basis):
        agent = {
            "agent": i + 1,
            "critic_weights": critic[i, :m].tolist(),
            "actor_weights": actor[i, :m].tolist(),
            "final_state": x[i].tolist(),
            "final_state_norm": float(np.linalg.norm(x[i])),
            "cost": float(cost[i]),
        }
        if theta_hat is not None:
            agent["theta_hat"] = theta_hat[i].tolist()
        if parameter_error is not None:
            agent["parameter_error"] = float(parameter_error[i])
        agents.append(agent)
    verdict = {}
    if consensus_tolerance is not None:
        failed = failed_agents(x, consensus_tolerance)
        verdict = {"consensus": not scenario_diverged and not failed, "failed_agents": failed}
    return {"agents": agents, **verdict, "wall_time_s": wall_time_s, "n_steps": n_steps,
            "step_size": step_size, "method": method, "duration": float(traj.times[-1]),
            **extra}


def _stats(values: np.ndarray) -> dict | None:
    """Mean, standard deviation (population), min and max over axis 0; None for no values."""
    if len(values) == 0:
        return None
    as_list = (lambda a: a.tolist()) if values.ndim > 1 else float  # noqa: E731
    return {"mean": as_list(values.mean(0)), "std": as_list(values.std(0)),
            "min": as_list(values.min(0)), "max": as_list(values.max(0))}


def consensus_mask(traj: Trajectory, diverged_at: np.ndarray, tolerance: float) -> np.ndarray:
    """(B,) bool: never diverged and every ``||x_i(T)|| < tolerance``."""
    norms = np.linalg.norm(traj.last("x"), axis=-1)  # (B, N)
    return ~np.isfinite(diverged_at) & (norms < tolerance).all(axis=1)


def scenario_statistics(traj: Trajectory, diverged_at, *, tolerance: float, seeds) -> dict:
    """Statistics across a batch's scenarios, the ``scenarios`` entry of ``summary.json``.

    Fractions count all ``B`` scenarios; the weight, state and cost statistics are over the
    scenarios that did not diverge (a diverged scenario's frozen last state says nothing about
    where learning goes), ``None`` where every scenario diverged.
    """
    diverged_at = np.asarray(diverged_at, dtype=float)
    diverged = np.isfinite(diverged_at)
    consensus = consensus_mask(traj, diverged_at, tolerance)
    kept = ~diverged
    x_first, x_last = traj.first("x"), traj.last("x")
    critic, actor = traj.last("critic_weights"), traj.last("actor_weights")
    cost = traj.last("cost")
    norms = np.linalg.norm(x_last, axis=-1)  # (B, N)
    per_agent = []
    for i, m in enumerate(traj.n_basis):
        per_agent.append({
            "agent": i + 1,
            "consensus_fraction": float(((norms[:, i] < tolerance) & kept).mean()),
            "final_state_norm": _stats(norms[kept, i]),
            "critic_weights": _stats(critic[kept, i, :m]),
            "actor_weights": _stats(actor[kept, i, :m]),
            "cost": _stats(cost[kept, i]),
        })
    per_scenario = [{"scenario": b, "identifier_seed": int(seeds[b]),
                     "x0": x_first[b].tolist(), "diverged": bool(diverged[b]),
                     "diverged_at": float(diverged_at[b]) if diverged[b] else None,
                     "consensus": bool(consensus[b]),
                     "failed_agents": failed_agents(x_last[b], tolerance),
                     "max_final_state_norm": float(norms[b].max())}
                    for b in range(len(diverged_at))]
    return {"count": len(diverged_at), "consensus_tolerance": tolerance,
            "consensus_fraction": float(consensus.mean()), "diverged_fraction": float(diverged.mean()),
            "agents": per_agent, "per_scenario": per_scenario}


def write_json(path: Path, data: dict) -> None:
    atomic_write(path, lambda f: json.dump(data, f, indent=2))
