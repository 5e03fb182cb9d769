"""Command line: ``python -m aci.train --config FILE [--set a.b=value ...] [--out DIR]``.

Runs one experiment and writes a run directory with ``config.yaml`` (the resolved config),
``trajectory.npz``, ``summary.json`` (formats in docs/guide.md), ``checkpoint.pt``, a TensorBoard
event file and the figures. ``python -m aci.train --resume RUN_DIR`` continues an interrupted run
from its checkpoint; the result equals the uninterrupted run bitwise.

The run integrates in chunks of simulated time (``solver.chunk``); between chunks it logs,
updates the progress bar and, every ``solver.checkpoint_every`` chunks, checkpoints. Ctrl-C or
SIGTERM stop it at the next record with a checkpoint (a second signal stops at once).

A config with ``scenarios.count: B`` runs B scenarios as one batch; the summary, the console and
the figures then add statistics across them (consensus fraction, mean and spread of the weights).

A run directory that already holds a run is refused (exit 2) unless ``--overwrite`` replaces
it. The directory and its ``config.yaml`` are written before anything slow, so a run stopped
at any moment can be continued with ``--resume``; one stopped before its first checkpoint
starts again from t = 0 (and says so).

Exit status: 0 done; 2 invalid config, a run directory in use or nothing to resume; 3 diverged (every scenario of a
batch; the trajectory up to the divergence, the summary marked diverged and a checkpoint are
written); 128 + signal number when
interrupted (130 for Ctrl-C, 143 for SIGTERM).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path


def _interrupted_while_importing(signum, frame):
    print(f"aci.train: interrupted ({signal.Signals(signum).name}) before the run started; "
          f"nothing written", file=sys.stderr, flush=True)
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    # python -m aci.train: the imports below take seconds; a Ctrl-C there ends with the message
    # and 130, not a traceback (main() takes over from here)
    signal.signal(signal.SIGINT, _interrupted_while_importing)

import torch  # noqa: E402
import yaml  # noqa: E402

from .api import RunDirectoryError, claim_run_dir, default_run_dir  # noqa: E402
from .checkpoint import CHECKPOINT, Checkpoint, CheckpointError  # noqa: E402
from .config import ConfigError, format_config_error, from_dict, load_config  # noqa: E402
from .experiment import build, compile_choice, scenario_initial_states  # noqa: E402
from .solver import export_solver_state, import_solver_state, run_simulation, steps_taken  # noqa: E402
from .trajectory import Recording, Trajectory, atomic_write, scenario_statistics, summarize, write_json  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m aci.train", description=__doc__.splitlines()[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="YAML experiment config")
    source.add_argument("--resume", metavar="RUN_DIR",
                        help="continue the interrupted run in RUN_DIR from its checkpoint, with "
                             "its own config.yaml")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set solver.step_size=1e-3 "
                        "or --set agents.2.critic.eta_c=2 (repeatable)")
    p.add_argument("--out", help="run directory (default: runs/<name>__<seed>__<time>); one "
                                 "that holds a run is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out (its files are removed first)")
    p.add_argument("--device", help="torch device, e.g. cpu or cuda (overrides the config)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no final report")
    p.add_argument("--no-figures", action="store_true",
                   help="skip the figures (PNG and TensorBoard); `python -m aci.plot` makes them")
    return p.parse_args(argv)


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


def run(cfg, out_dir: Path, *, quiet: bool = False, figures: bool = True, resume: bool = False,
        stop=None) -> dict:
    """Run ``cfg`` (or continue it from ``out_dir``'s checkpoint) and write its run directory.

    ``stop`` (a callable, checked at every record, like Ctrl-C) may interrupt the run. Returns
    the summary; its ``status`` is ``complete``, ``diverged`` or ``interrupted``.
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
    config asks for (``initial_weights: lqr`` or ``cooperative``)."""
    notes = [f"compile: {compile_reason}"]
    if compiling:
        # the first record interval is silent while it compiles: say how long that can be
        notes.append("compile: the first record interval builds the compiled steps: a few "
                     "seconds when inductor's cache holds them, ~15-40 s for the five-agent "
                     "network when it does not (a new machine, network shape or torch version; "
                     "docs/results/performance.md#cold-start)")
    for kind, what in (("lqr", "each agent's LQR value at the origin, neighbours treated as at consensus"),
                       ("cooperative", "the cooperative regulator u_i = -c K_i e_i at the origin")):
        agents = [i + 1 for i, a in enumerate(cfg.agents)
                  if any(isinstance(w, str) and w.strip().lower() == kind
                         for w in (a.critic.initial_weights, a.actor.initial_weights))]
        if agents:
            notes.append(f"initial weights: {kind} for agents {agents}, a deviation from the paper "
                         f"(weights at 1): {what} (python -m aci.check CONFIG shows them)")
    return notes


def verdict(summary: dict, tolerance: float) -> str:
    """One line: consensus yes or no, and per agent whether ``||x_i(T)|| < tolerance``."""
    agents = summary["agents"]
    reached = [a["final_state_norm"] < tolerance for a in agents]
    ok = all(reached) and not summary.get("diverged")
    per_agent = ", ".join(f"{a['agent']} {'yes' if r else 'no'}"
                          for a, r in zip(agents, reached, strict=True))
    return (f"consensus: {'yes' if ok else 'no'} (||x_i(T)|| < {tolerance:g}; agents: "
            f"{per_agent})")


def batch_report(stats: dict) -> str:
    """The console lines of a batch: consensus fraction, and per agent the weights' spread."""
    B, tol = stats["count"], stats["consensus_tolerance"]
    n_consensus = round(stats["consensus_fraction"] * B)
    n_diverged = round(stats["diverged_fraction"] * B)
    lines = [f"{B} scenarios: {n_consensus}/{B} reached consensus (every ||x_i|| < {tol:g}), "
             f"{n_diverged}/{B} diverged"]
    for a in stats["agents"]:
        w = a["critic_weights"]
        if w is None:
            lines.append(f"agent {a['agent']}: every scenario diverged")
            continue
        text = ", ".join(f"{m:.4f}±{sd:.2g}" for m, sd in zip(w["mean"], w["std"], strict=True))
        lines.append(f"agent {a['agent']}: consensus in {a['consensus_fraction']:.0%}  "
                     f"Wc = [{text}] (mean±std over the {B - n_diverged} not diverged)")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C raises KeyboardInterrupt until the run loop's StopRequest takes it over
        signal.signal(signal.SIGINT, signal.default_int_handler)
    where: dict = {}
    try:
        return _main(args, where)
    except KeyboardInterrupt:
        out = where.get("out")
        if out is None or not (out / "config.yaml").is_file():
            print("aci.train: interrupted (SIGINT) before the run started; nothing written",
                  file=sys.stderr)
        elif not (out / CHECKPOINT).is_file():
            print(f"aci.train: interrupted (SIGINT) before the first checkpoint; {out} holds the "
                  f"config. Start it again (from t = 0) with: python -m aci.train --resume {out}",
                  file=sys.stderr)
        else:
            # a second signal in the run loop, or the first one before it (the StopRequest
            # takes Ctrl-C over only once the loop starts)
            print(f"aci.train: stopped at once (SIGINT); the last checkpoint is in {out}. "
                  f"Continue with: python -m aci.train --resume {out}", file=sys.stderr)
        return 128 + signal.SIGINT


def _main(args, where: dict) -> int:
    """:func:`main` after the arguments; ``where["out"]`` is the run directory once known."""
    resume = bool(args.resume)
    if args.resume:
        if args.overrides or args.out or args.device or args.overwrite:
            print("aci.train: --resume continues a run with its own config.yaml; --set, --out, "
                  "--device and --overwrite do not apply", file=sys.stderr)
            return 2
        out = where["out"] = Path(args.resume)
        try:
            cfg = load_config(out / "config.yaml")
        except ConfigError as err:
            print(format_config_error(err, f"aci.train: cannot resume {out}"), file=sys.stderr)
            return 2
        if not (out / CHECKPOINT).is_file():
            # stopped before its first checkpoint: nothing to continue, so the run starts again
            print(f"aci.train: {out} has no checkpoint yet (the run stopped before its first); "
                  f"starting it from t = 0", file=sys.stderr)
            claim_run_dir(out, overwrite=True, keep_config=True)
            resume = False
    else:
        overrides = list(args.overrides)
        if args.device:
            overrides.append(f"device={args.device}")
        try:
            cfg = load_config(args.config, overrides)
        except ConfigError as err:
            print(format_config_error(err, "aci.train"), file=sys.stderr)
            return 2
        out = Path(args.out) if args.out else default_run_dir(cfg)
        try:
            claim_run_dir(out, overwrite=args.overwrite)
        except RunDirectoryError as err:
            print(f"aci.train: {err}", file=sys.stderr)
            return 2
        where["out"] = out
    try:
        summary = run(cfg, out, quiet=args.quiet, figures=not args.no_figures, resume=resume)
    except ConfigError as err:
        print(format_config_error(err, "aci.train"), file=sys.stderr)
        return 2
    except CheckpointError as err:
        print(f"aci.train: cannot resume: {err}", file=sys.stderr)
        return 2
    if summary["status"] == "diverged":
        print(f"aci.train: the run diverged: {'; '.join(summary['divergence'])}. The trajectory up "
              f"to that point, the summary (marked diverged) and a checkpoint are in {out}",
              file=sys.stderr)
        return 3
    if summary["status"] == "interrupted":
        print(f"aci.train: interrupted ({summary['signal'] or 'stop request'}) at "
              f"t = {summary['duration']:.3f} s; checkpoint written. Continue with: "
              f"python -m aci.train --resume {out}", file=sys.stderr)
        return 128 + signal.Signals[summary["signal"]].value if summary["signal"] else 1
    if not args.quiet:
        if "scenarios" in summary:
            print("scenario 0 (the configured one):")
        for a in summary["agents"]:
            w = ", ".join(f"{v:.4f}" for v in a["critic_weights"])
            print(f"agent {a['agent']}: ||x|| = {a['final_state_norm']:.3e}  Wc = [{w}]  "
                  f"cost = {a['cost']:.4f}")
        if "scenarios" in summary:
            print(batch_report(summary["scenarios"]))
        print(f"wall time {summary['wall_time_s']:.1f} s, {summary['n_steps']} steps of "
              f"{summary['step_size']:g} s ({summary['method']}); run directory: {out}")
        print(verdict(summary, cfg.scenarios.consensus_tolerance)
              + (" [scenario 0]" if "scenarios" in summary else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
