"""The run loop: a validated config integrated in chunks into its run directory.

:func:`run_experiment` writes ``config.yaml``, ``trajectory.npz``, ``summary.json``,
``checkpoint.pt``, the TensorBoard event file and the figures, and continues an interrupted run
from its checkpoint (bitwise the uninterrupted run). It is the layer under :func:`aci.run`
(:mod:`aci.api`), which also resolves the config and claims the run directory
(:mod:`aci.rundir`); ``python -m aci.train`` calls :func:`aci.run`.

The run integrates in chunks of simulated time (``solver.chunk``); between chunks it logs,
updates the progress bar and, every ``solver.checkpoint_every`` chunks, checkpoints. Ctrl-C or
SIGTERM stop it at the next record with a checkpoint (a second signal stops at once).
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time
from pathlib import Path

import torch
import yaml

from .callbacks import Record
from .checkpoint import CHECKPOINT, Checkpoint, CheckpointError
from .config import ConfigError, from_dict
from .experiment import build, compile_choice, scenario_initial_states
from .link_failures import failures_summary
from .provenance import markdown as provenance_markdown
from .provenance import provenance
from .records import RecordPolicy, RecordStream
from .solver import export_solver_state, import_solver_state, run_simulation, steps_taken
from .trajectory import (
    PARTS,
    Trajectory,
    actors_at_bound,
    atomic_write,
    block_start,
    scenario_statistics,
    summarize,
    write_json,
)
from .warm_start import is_warm_start


class Progress:
    """A tqdm bar over simulated time: ``t``, sim-seconds per wall-second and the ETA.

    Silent with ``--quiet`` or when ``stream`` (default stderr) is not a terminal, so that logs
    and pipes get no control characters. ``initial`` is where a resumed run starts.
    """

    BAR = ("{l_bar}{bar}| t = {n:.2f}/{total:.2f} s [{elapsed}<{remaining}, {rate_fmt}"
           "{postfix}]")

    def __init__(self, duration: float, *, quiet: bool = False, initial: float = 0.0,
                 stream=None):
        stream = sys.stderr if stream is None else stream
        self.enabled = not quiet and stream.isatty()
        self.bar = None
        if self.enabled:
            from tqdm import tqdm

            # unit " sim s" makes tqdm's rate read "12.3 sim s/s": simulated seconds per wall
            # second. smoothing weighs recent chunks, so the compile time of the first one fades.
            self.bar = tqdm(total=duration, initial=initial, file=stream, unit=" sim s",
                            bar_format=self.BAR, smoothing=0.3, dynamic_ncols=True)

    def update(self, t: float, postfix: str | None = None):
        if self.bar is None:
            return
        if postfix:
            self.bar.set_postfix_str(postfix, refresh=False)
        self.bar.update(t - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()

class StopRequest:
    """Ctrl-C (SIGINT) or SIGTERM ask the run to stop at its next record and checkpoint.

    A second signal raises ``KeyboardInterrupt`` at once. Handlers are installed only in the main
    thread (Python allows no other) and restored on exit.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def __call__(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str | None:
        return None if self.signum is None else signal.Signals(self.signum).name

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()

def extends(cfg, written) -> bool:
    """Whether ``cfg`` is the config ``written`` with a longer ``solver.duration`` and nothing
    else changed: the same run, continued further (``--extend``)."""
    longer = dataclasses.replace(cfg, solver=dataclasses.replace(
        cfg.solver, duration=written.solver.duration))
    return cfg.solver.duration > written.solver.duration and longer == written


def resumable_checkpoint(cfg, out_dir: Path) -> Checkpoint:
    """The checkpoint of ``out_dir``, checked to belong to ``cfg`` and to have work left.

    ``cfg`` may be the checkpoint's config with a longer ``solver.duration`` (:func:`extends`):
    the run then continues from its checkpoint to the new duration, as if it had been that long
    from the start.
    """
    checkpoint = Checkpoint.load(out_dir / CHECKPOINT)
    try:
        written = from_dict(yaml.safe_load(checkpoint.config))
    except ConfigError:
        written = None
    longer = written is not None and extends(cfg, written) and checkpoint.status != "diverged"
    # A config holding Python objects is written with markers that do not load: the same text is
    # the same run, given its objects again (docs/extending.md#python-objects).
    same = written == cfg if written is not None else checkpoint.config == cfg.to_yaml()
    if not (same or longer):
        raise CheckpointError(f"{out_dir / 'config.yaml'} differs from the config the checkpoint "
                              f"was written with; resuming would not continue the same run")
    if checkpoint.status == "diverged":
        why = "; ".join(checkpoint.divergence[b] for b in sorted(checkpoint.divergence))
        raise CheckpointError(f"the run in {out_dir} diverged ({why}); nothing to resume or "
                              f"extend. Its checkpoint holds the state at the last good record")
    if checkpoint.status == "complete" and not longer:
        raise CheckpointError(f"the run in {out_dir} is complete (t = {checkpoint.time:g} s); "
                              f"nothing to resume. Continue it further with python -m aci.train "
                              f"--resume {out_dir} --extend SECONDS")
    return checkpoint

class StateWindow(list):
    """The recorded states a run still needs: the list that ``run_simulation`` appends to.

    ``self[j]`` is record ``offset + j``. Each append hands the complete evaluation blocks among
    the records whose times are known to ``stream`` (evaluated, logged, reduced), and drops the
    states that neither the stream nor a checkpoint needs any more: those before the stream's
    next record or the block of the last record, whichever is earlier (what
    :meth:`Checkpoint.from_run` keeps). So it holds about two blocks of states, not the run's.
    """

    def __init__(self, states, *, offset: int, times: list, stream: RecordStream):
        super().__init__(states)
        self.offset, self.times, self.stream = offset, times, stream

    def append(self, y) -> None:
        super().append(y)
        self.stream.advance(self.times, self, offset=self.offset)
        self.trim()

    def trim(self) -> None:
        last = self.offset + len(self) - 1
        keep = min(self.stream.n_done, block_start(last, self.stream.n_scenarios, self.stream.state_size))
        if keep > self.offset:
            del self[:keep - self.offset]
            self.offset = keep


def resumed_stream(stream: RecordStream, checkpoint: Checkpoint, out_dir: Path) -> None:
    """``stream`` continued before the checkpoint's first state, from ``trajectory.parts``."""
    try:
        stream.resume(checkpoint.first_record, checkpoint.times.tolist())
    except (OSError, ValueError, KeyError) as err:
        raise CheckpointError(f"cannot read the records before t = "
                              f"{float(checkpoint.times[checkpoint.first_record]):g} s from "
                              f"{str(out_dir / PARTS)!r} (or trajectory.npz): {err}; resuming "
                              f"would lose them") from None

def run_experiment(cfg, out_dir: Path, *, quiet: bool = False, figures: bool = True,
                   resume: bool = False, stop=None, callback=None, invocation: str = "run_experiment",
                   threads_reason: str | None = None) -> dict:
    """Run ``cfg`` (or continue it from ``out_dir``'s checkpoint) and write its run directory.

    ``stop`` (a callable, checked at every record, like Ctrl-C) may interrupt the run.
    ``callback(record)`` (:class:`aci.callbacks.Record`) is called at every record; a true
    return value (a string: the reason) ends the run there, ``complete`` with ``stopped:
    "callback"`` and ``stop_reason`` in the summary. Returns the summary; its ``status`` is
    ``complete``, ``diverged`` or ``interrupted``. With ``resume``, ``cfg`` may be the
    checkpoint's config with a longer ``solver.duration`` (:func:`extends`): the run continues to it.
    ``invocation`` (the command line or the Python call) goes into the summary's ``provenance``
    (:mod:`aci.provenance`), ``threads_reason`` (why this thread count) into the run's notes.
    """
    out_dir = Path(out_dir)
    checkpoint = resumable_checkpoint(cfg, out_dir) if resume else None
    extending = checkpoint is not None and (
        yaml.safe_load(checkpoint.config)["solver"]["duration"] != cfg.solver.duration)
    # The directory and its config first, before anything slow: a run stopped from here on
    # can be continued with --resume (from t = 0 while it has no checkpoint).
    out_dir.mkdir(parents=True, exist_ok=True)
    if checkpoint is None or extending:
        atomic_write(out_dir / "config.yaml", lambda f: f.write(cfg.to_yaml()))
    torch.manual_seed(cfg.seed)
    experiment = build(cfg)
    loop, s = experiment.loop, cfg.solver
    compiling, compile_reason = compile_choice(cfg)
    notes = start_notes(cfg, compile_reason, compiling)
    if extending:
        notes.append(f"extending the run from t = {checkpoint.time:g} s to solver.duration = "
                     f"{cfg.solver.duration:g} s")
    if threads_reason is not None:
        notes.append(threads_reason)
    run_provenance = provenance(cfg, invocation, resumed=checkpoint is not None)
    if not quiet:
        # First, so that TensorBoard can be pointed at the directory while the run goes on.
        print(f"run directory: {out_dir}  (tensorboard --logdir {out_dir})", flush=True)
        for line in notes:
            print(line, flush=True)
    y0 = experiment.initial_state
    logger = None
    if cfg.log.tensorboard:
        from .logger import TensorBoardLogger

        # A resumed run logs again from the checkpoint's first state, where its records are
        # evaluated again; the purge marker there hides what the earlier run logged from then on.
        logger = TensorBoardLogger(out_dir, loop, every=cfg.log.every, record_every=s.record_every,
                                   first_record=0 if checkpoint is None else checkpoint.first_record,
                                   resume=checkpoint is not None,
                                   agents=RecordPolicy.from_config(cfg.record, loop.n_agents).agents,
                                   quantiles=cfg.record.quantiles,
                                   tolerance=cfg.scenarios.consensus_tolerance)
        if checkpoint is None or checkpoint.first_record == 0:  # (the purge hides step 0's too)
            logger.log_hyperparameters(cfg)
            logger.writer.add_text("run/notes", "\n\n".join(notes))
    stream = RecordStream(loop, RecordPolicy.from_config(cfg.record, loop.n_agents), out_dir,
                          y0.shape[0], y0.shape[1],
                          on_block=None if logger is None else logger.log_block)
    if checkpoint is None:
        times = [0.0]
        states = StateWindow([y0.detach().clone()], offset=0, times=times, stream=stream)
        stream.start()
        diverged_at = torch.full((len(y0),), float("nan"), dtype=torch.float64)
        divergence, wall_before = {}, 0.0
        solver_state = {}
    else:
        device = y0.device
        times = checkpoint.times.tolist()
        resumed_stream(stream, checkpoint, out_dir)
        # states[j] is record states.offset + j: the records before it are in trajectory.parts.
        states = StateWindow([y.to(device) for y in checkpoint.states],
                             offset=checkpoint.first_record, times=times, stream=stream)
        diverged_at, divergence = checkpoint.diverged_at, dict(checkpoint.divergence)
        wall_before = checkpoint.wall_time_s
        solver_state = import_solver_state(checkpoint.solver_state, device)
    start = len(times) - 1
    if logger is not None:
        # every leg of a resumed run says what ran it, at its first record
        logger.writer.add_text("run/provenance", provenance_markdown(run_provenance),
                               global_step=logger.step(start))

    per_chunk = max(1, round(s.chunk / s.record_every))
    n_records = round(s.duration / s.record_every)
    clock = time.perf_counter()
    last = {"t": times[-1], "wall": clock}

    def save_checkpoint(status: str) -> Checkpoint:
        """Write the records before the checkpoint's first state to ``trajectory.parts`` (at the
        end, every record to ``trajectory.npz`` too), then ``checkpoint.pt``: a crash between
        the two leaves a checkpoint whose records before its first state are on disk."""
        final = status != "running"
        stream.advance(times, states, offset=states.offset, final=final)
        # A diverged run cannot be continued: it keeps its last state only (aci.plot reads the
        # divergence findings), not the block of up to MAX_BLOCK_NUMBERS numbers. A complete one
        # keeps its block, so that --extend evaluates the records after it in the same blocks as
        # one longer run would (a block's evaluation is batched: another split rounds otherwise).
        done = status == "diverged"
        kept, offset = (states[-1:], len(times) - 1) if done else (states, states.offset)
        checkpoint = Checkpoint.from_run(
            times, kept, offset=offset, config=cfg.to_yaml(), status=status,
            wall_time_s=wall_before + time.perf_counter() - clock,
            diverged_at=diverged_at.clone(), divergence=dict(divergence),
            solver_state=export_solver_state(solver_state))
        stream.flush(block_start(len(times) - 1, stream.n_scenarios, stream.state_size))
        if final:
            stream.consolidate()
        checkpoint.save(out_dir / CHECKPOINT)
        if status in ("complete", "diverged"):  # nothing left to resume
            stream.remove_parts()
        return checkpoint

    progress = Progress(s.duration, quiet=quiet, initial=times[-1])

    def on_chunk(k, t, y, times, states):
        now = time.perf_counter()
        # the chunk's records: evaluated (and logged) up to its last block, and written
        stream.advance(times, states, offset=states.offset)
        states.trim()
        stream.flush(block_start(len(times) - 1, stream.n_scenarios, stream.state_size))
        if logger is not None:
            logger.log_speed(k, (t - last["t"]) / max(now - last["wall"], 1e-9))
        last.update(t=t, wall=now)
        progress.update(t, f"max|x| = {float(loop.layout.unpack(y)['x'].abs().max()):.2e}")
        chunk_index, boundary = divmod(k, per_chunk)
        if (s.checkpoint_every and boundary == 0 and k < n_records
                and chunk_index % s.checkpoint_every == 0):
            save_checkpoint("running")

    request = StopRequest()
    stopped: dict = {}

    def record() -> Record:
        return Record(times[-1], len(times) - 1, states[-1], loop, torch.isfinite(diverged_at),
                      cfg.scenarios.consensus_tolerance)

    def should_stop() -> bool:
        if request() or (stop is not None and bool(stop())):
            return True
        reason = callback(record()) if callback is not None else None
        if reason:
            stopped["reason"] = reason if isinstance(reason, str) else "the callback asked"
        return bool(reason)

    try:
        with request:
            try:
                result = run_simulation(
                    loop, states[-1], duration=s.duration, method=s.method, step_size=s.step_size,
                    record_every=s.record_every, chunk=s.chunk, compile=compiling,
                    startup_duration=s.startup_duration, startup_substeps=s.startup_substeps,
                    divergence_bound=s.divergence_bound, on_chunk=on_chunk, start_index=start,
                    times=times, states=states, diverged_at=diverged_at, divergence=divergence,
                    solver_state=solver_state, stop=should_stop)
            finally:
                progress.close()
            if callback is not None and not result.interrupted and len(times) - 1 > start:
                callback(record())  # the last record too (the run ends there anyway)
            # In a batch, diverged scenarios are an outcome, counted in the statistics; the run
            # itself diverged only when every scenario did.
            n_diverged = int(torch.isfinite(diverged_at).sum())
            batch = len(diverged_at) > 1
            run_diverged = n_diverged == len(diverged_at) if batch else n_diverged > 0
            status = ("diverged" if run_diverged else
                      "interrupted" if result.interrupted and not stopped else "complete")
            final = save_checkpoint(status)  # evaluates (and logs) the last records
            traj = Trajectory.load(out_dir / "trajectory.npz")  # what the policy kept
            n_steps = steps_taken(float(result.times[-1]), s.step_size, s.startup_duration,
                                  s.startup_substeps)
            summary = summarize(traj, wall_time_s=final.wall_time_s, n_steps=n_steps,
                                step_size=s.step_size, method=s.method, name=cfg.name,
                                consensus_tolerance=cfg.scenarios.consensus_tolerance,
                                scenario_diverged=bool(torch.isfinite(diverged_at[0])),
                                status=status, diverged=result.any_diverged,
                                divergence=[divergence[b] for b in sorted(divergence)],
                                interrupted=status == "interrupted", signal=request.name)
            summary["compile"] = {"compiled": compiling, "reason": compile_reason}
            at_bound = actors_at_bound(traj, [a.actor.bound for a in cfg.agents])
            if at_bound:
                summary["actors_at_bound"] = at_bound
            if stopped and status == "complete":
                summary.update(stopped="callback", stop_reason=stopped["reason"])
            summary["provenance"] = run_provenance
            if loop.channels is not None:  # messages: delivered fractions, ages (aci.channels)
                from .channels import message_summary

                summary["network"] = message_summary(traj, experiment.graph, cfg.network)
            if cfg.network.failures:  # sorted by time, agents from 1, sender 0 the leader
                summary.setdefault("network", {})["failures"] = failures_summary(cfg.network.failures)
            if batch:
                summary["scenarios"] = scenario_statistics(
                    traj, diverged_at.numpy(), tolerance=cfg.scenarios.consensus_tolerance,
                    seeds=scenario_initial_states(cfg)[1])
            write_json(out_dir / "summary.json", summary)
            # An interrupted run leaves quickly (a scheduler's SIGTERM grace is short); its figures
            # can be made from the saved trajectory with `python -m aci.plot`.
            if status != "interrupted":
                pngs = None
                if figures:
                    from .figures import figure_options, render_figures, write_pngs
                    from .figures_large import run_figures

                    pngs = render_figures(run_figures(
                        traj, experiment.graph, diverged_at=diverged_at.numpy(),
                        **figure_options(cfg, experiment.graph)))
                    write_pngs(pngs, out_dir)
                if logger is not None:
                    logger.log_final(cfg, summary, record=len(times) - 1, figures=pngs)
    finally:
        if logger is not None:
            logger.close()
    return summary

def start_notes(cfg, compile_reason: str, compiling: bool = False) -> list[str]:
    """The lines logged at the start of a run: the compile choice and its reason (and, when it
    compiles, what the first interval will cost), and the deviations from the paper that the
    config asks for (``initial_weights: lqr``, ``cooperative`` or ``nash``)."""
    notes = [f"compile: {compile_reason}"]
    if compiling:
        # the first record interval is silent while it compiles: say how long that can be
        notes.append("compile: the first record interval builds the compiled steps: a few "
                     "seconds when inductor's cache holds them, ~15-40 s for the five-agent "
                     "network when it does not (a new machine, network shape or torch version; "
                     "docs/results/performance.md#cold-start)")
    for kind, what in (("lqr", "each agent's LQR value at the origin, neighbours treated as at consensus"),
                       ("cooperative", "the cooperative regulator u_i = -c K_i e_i at the origin"),
                       ("nash", "each agent's Nash value of the network linearised at the origin, "
                                "projected onto its basis")):
        agents = [i + 1 for i, a in enumerate(cfg.agents)
                  if any(isinstance(w, str) and w.strip().lower() == kind
                         for w in (a.critic.initial_weights, a.actor.initial_weights))]
        if agents:
            notes.append(f"initial weights: {kind} for agents {agents}, a deviation from the paper "
                         f"(weights at 1): {what} (python -m aci.check CONFIG shows them)")
    warm = sorted({f"{w['from_run']} (scenario {w.get('scenario', 0)})" for a in cfg.agents
                   for w in (a.critic.initial_weights, a.actor.initial_weights) if is_warm_start(w)})
    if warm:
        notes.append(f"initial weights: a warm start from the final weights of {', '.join(warm)}")
    return notes
