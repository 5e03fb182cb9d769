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

import signal
import sys
import threading
import time
from pathlib import Path

import torch
import yaml

from .checkpoint import CHECKPOINT, Checkpoint, CheckpointError
from .config import ConfigError, from_dict
from .experiment import build, compile_choice, scenario_initial_states
from .provenance import markdown as provenance_markdown
from .provenance import provenance
from .solver import export_solver_state, import_solver_state, run_simulation, steps_taken
from .trajectory import Recording, Trajectory, atomic_write, scenario_statistics, summarize, write_json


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

def resumable_checkpoint(cfg, out_dir: Path) -> Checkpoint:
    """The checkpoint of ``out_dir``, checked to belong to ``cfg`` and to have work left."""
    checkpoint = Checkpoint.load(out_dir / CHECKPOINT)
    try:
        same = from_dict(yaml.safe_load(checkpoint.config)) == cfg
    except ConfigError:
        same = False
    if not same:
        raise CheckpointError(f"{out_dir / 'config.yaml'} differs from the config the checkpoint "
                              f"was written with; resuming would not continue the same run")
    if checkpoint.status == "complete":
        raise CheckpointError(f"the run in {out_dir} is complete (t = {checkpoint.time:g} s); "
                              f"nothing to resume")
    if checkpoint.status == "diverged":
        why = "; ".join(checkpoint.divergence[b] for b in sorted(checkpoint.divergence))
        raise CheckpointError(f"the run in {out_dir} diverged ({why}); nothing to resume. Its "
                              f"checkpoint holds the state at the last good record")
    return checkpoint

def recorded_so_far(loop, checkpoint: Checkpoint, out_dir: Path) -> Recording:
    """The records before the checkpoint's first state, from ``trajectory.npz``."""
    path = out_dir / "trajectory.npz"
    done = None
    if checkpoint.first_record > 0:
        try:
            done = Trajectory.load(path).head(checkpoint.first_record)
        except (OSError, ValueError, KeyError) as err:
            raise CheckpointError(f"cannot read the records before t = "
                                  f"{float(checkpoint.times[checkpoint.first_record]):g} s from "
                                  f"{str(path)!r}: {err}") from None
        if len(done) < checkpoint.first_record or not (
                done.times == checkpoint.times[:checkpoint.first_record].numpy()).all():
            raise CheckpointError(f"{str(path)!r} does not hold the {checkpoint.first_record} "
                                  f"records the checkpoint continues; resuming would lose them")
    return Recording(loop, checkpoint.states.shape[1], done=done)

def run_experiment(cfg, out_dir: Path, *, quiet: bool = False, figures: bool = True,
                   resume: bool = False, stop=None, invocation: str = "run_experiment",
                   threads_reason: str | None = None) -> dict:
    """Run ``cfg`` (or continue it from ``out_dir``'s checkpoint) and write its run directory.

    ``stop`` (a callable, checked at every record, like Ctrl-C) may interrupt the run. Returns
    the summary; its ``status`` is ``complete``, ``diverged`` or ``interrupted``. ``invocation``
    (the command line or the Python call) goes into the summary's ``provenance``
    (:mod:`aci.provenance`), ``threads_reason`` (why this thread count) into the run's notes.
    """
    out_dir = Path(out_dir)
    checkpoint = resumable_checkpoint(cfg, out_dir) if resume else None
    # The directory and its config first, before anything slow: a run stopped from here on
    # can be continued with --resume (from t = 0 while it has no checkpoint).
    out_dir.mkdir(parents=True, exist_ok=True)
    if checkpoint is None:
        atomic_write(out_dir / "config.yaml", lambda f: f.write(cfg.to_yaml()))
    torch.manual_seed(cfg.seed)
    experiment = build(cfg)
    loop, s = experiment.loop, cfg.solver
    compiling, compile_reason = compile_choice(cfg)
    notes = start_notes(cfg, compile_reason, compiling)
    if threads_reason is not None:
        notes.append(threads_reason)
    record = provenance(cfg, invocation, resumed=checkpoint is not None)
    if not quiet:
        # First, so that TensorBoard can be pointed at the directory while the run goes on.
        print(f"run directory: {out_dir}  (tensorboard --logdir {out_dir})", flush=True)
        for line in notes:
            print(line, flush=True)
    if checkpoint is None:
        times, states, offset = [0.0], [experiment.initial_state.detach().clone()], 0
        recording = Recording(loop, len(experiment.initial_state))
        diverged_at = torch.full((len(experiment.initial_state),), float("nan"),
                                 dtype=torch.float64)
        divergence, wall_before = {}, 0.0
        solver_state = {}
    else:
        device = experiment.initial_state.device
        times = checkpoint.times.tolist()
        # states[j] is record offset + j: the records before offset are in trajectory.npz.
        states, offset = [y.to(device) for y in checkpoint.states], checkpoint.first_record
        recording = recorded_so_far(loop, checkpoint, out_dir)
        diverged_at, divergence = checkpoint.diverged_at, dict(checkpoint.divergence)
        wall_before = checkpoint.wall_time_s
        solver_state = import_solver_state(checkpoint.solver_state, device)
    start = len(times) - 1

    logger = None
    if cfg.log.tensorboard:
        from .logger import TensorBoardLogger

        logger = TensorBoardLogger(out_dir, loop, every=cfg.log.every, record_every=s.record_every,
                                   first_record=0 if checkpoint is None else start + 1,
                                   tolerance=cfg.scenarios.consensus_tolerance)
        if checkpoint is None:
            logger.log_hyperparameters(cfg)
            logger.writer.add_text("run/notes", "\n\n".join(notes))
            logger.log_records(times, states, offset=offset)  # record 0, the initial state
        # every leg of a resumed run says what ran it, at its first record
        logger.writer.add_text("run/provenance", provenance_markdown(record),
                               global_step=logger.step(start))

    per_chunk = max(1, round(s.chunk / s.record_every))
    n_records = round(s.duration / s.record_every)
    clock = time.perf_counter()
    last = {"t": times[-1], "wall": clock}

    def save_checkpoint(status: str) -> Checkpoint:
        """Write ``trajectory.npz`` (every evaluated record; at the end every record) and then
        ``checkpoint.pt``: a crash between the two leaves a checkpoint whose records before its
        first state are a prefix of ``trajectory.npz``."""
        recording.advance(times, states, offset=offset, final=status != "running")
        if recording.n_done > 0:  # none yet: the checkpoint holds every record so far
            recording.trajectory().save(out_dir / "trajectory.npz")
        checkpoint = Checkpoint.from_run(
            times, states, offset=offset, config=cfg.to_yaml(), status=status,
            wall_time_s=wall_before + time.perf_counter() - clock,
            diverged_at=diverged_at.clone(), divergence=dict(divergence),
            solver_state=export_solver_state(solver_state))
        checkpoint.save(out_dir / CHECKPOINT)
        return checkpoint

    progress = Progress(s.duration, quiet=quiet, initial=times[-1])

    def on_chunk(k, t, y, times, states):
        now = time.perf_counter()
        if logger is not None:
            logger.log_records(times, states, offset=offset)
            logger.log_speed(k, (t - last["t"]) / max(now - last["wall"], 1e-9))
        last.update(t=t, wall=now)
        progress.update(t, f"max|x| = {float(loop.layout.unpack(y)['x'].abs().max()):.2e}")
        chunk_index, boundary = divmod(k, per_chunk)
        if (s.checkpoint_every and boundary == 0 and k < n_records
                and chunk_index % s.checkpoint_every == 0):
            save_checkpoint("running")

    request = StopRequest()
    try:
        with request:
            try:
                result = run_simulation(
                    loop, states[-1], duration=s.duration, method=s.method, step_size=s.step_size,
                    record_every=s.record_every, chunk=s.chunk, compile=compiling,
                    startup_duration=s.startup_duration, startup_substeps=s.startup_substeps,
                    divergence_bound=s.divergence_bound, on_chunk=on_chunk, start_index=start,
                    times=times, states=states, diverged_at=diverged_at, divergence=divergence,
                    solver_state=solver_state,
                    stop=lambda: request() or (stop is not None and bool(stop())))
            finally:
                progress.close()
            # In a batch, diverged scenarios are an outcome, counted in the statistics; the run
            # itself diverged only when every scenario did.
            n_diverged = int(torch.isfinite(diverged_at).sum())
            batch = len(diverged_at) > 1
            run_diverged = n_diverged == len(diverged_at) if batch else n_diverged > 0
            status = ("diverged" if run_diverged else
                      "interrupted" if result.interrupted else "complete")
            # The records since the last chunk, so that the checkpoint and the log agree.
            if logger is not None:
                logger.log_records(times, states, offset=offset)
            final = save_checkpoint(status)
            traj = recording.trajectory()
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
            summary["provenance"] = record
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
                    from .figures import figure_options, make_figures, render_figures, write_pngs

                    pngs = render_figures(make_figures(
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
    return notes
