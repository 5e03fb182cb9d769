"""Command line: ``python -m aci.train --config FILE [--set a.b=value ...] [--out DIR]``.

Runs one experiment and writes a run directory with ``config.yaml`` (the resolved config),
``trajectory.npz``, ``summary.json`` (formats in docs/guide.md), ``checkpoint.pt``, a TensorBoard
event file and the figures. ``python -m aci.train --resume RUN_DIR`` continues an interrupted run
from its checkpoint; the result equals the uninterrupted run bitwise. ``--resume RUN_DIR --extend
SECONDS`` continues a finished run for SECONDS more, bitwise as if it had been that long.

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
from pathlib import Path


def _interrupted_while_importing(signum, frame):
    print(f"aci.train: interrupted ({signal.Signals(signum).name}) before the run started; "
          f"nothing written", file=sys.stderr, flush=True)
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    # python -m aci.train: the imports below take seconds; a Ctrl-C there ends with the message
    # and 130, not a traceback (main() takes over from here)
    signal.signal(signal.SIGINT, _interrupted_while_importing)

from .api import extended_config, run  # noqa: E402
from .checkpoint import CHECKPOINT, CheckpointError  # noqa: E402
from .config import ConfigError, format_config_error, load_config  # noqa: E402
from .provenance import command_line  # noqa: E402
from .rundir import RunDirectoryError, default_run_dir  # noqa: E402
from .threads import check_threads  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m aci.train", description=__doc__.splitlines()[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="YAML experiment config")
    source.add_argument("--resume", metavar="RUN_DIR",
                        help="continue the interrupted run in RUN_DIR from its checkpoint, with "
                             "its own config.yaml")
    p.add_argument("--extend", type=float, metavar="SECONDS",
                   help="with --resume: continue the run for SECONDS more (its solver.duration "
                        "grows by SECONDS), bitwise as if it had been that long from the start")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set solver.step_size=1e-3 "
                        "or --set agents.2.critic.eta_c=2 (repeatable)")
    p.add_argument("--out", help="run directory (default: runs/<name>__<seed>__<time>); one "
                                 "that holds a run is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out (its files are removed first)")
    p.add_argument("--device", help="torch device, e.g. cpu or cuda (overrides the config)")
    p.add_argument("--threads", type=_threads, metavar="N",
                   help="torch threads during the run (default: OMP_NUM_THREADS when set, else 1, "
                        "the measured best; docs/guide.md#threads)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no final report")
    p.add_argument("--no-figures", action="store_true",
                   help="skip the figures (PNG and TensorBoard); `python -m aci.plot` makes them")
    return p.parse_args(argv)


def _threads(text: str) -> int:
    try:
        return check_threads(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}") from None


def verdict(summary: dict, tolerance: float) -> str:
    """One line: consensus yes or no, and per agent whether ``||x_i(T)|| < tolerance``."""
    agents = summary["agents"]
    reached = [a["final_state_norm"] < tolerance for a in agents]
    # the summary's own verdict is scenario 0's: in a batch, "diverged" is any scenario's
    ok = summary["consensus"] if "consensus" in summary else all(reached) and not summary.get("diverged")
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
    args.command_line = command_line(argv)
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
            cfg = (load_config(out / "config.yaml") if args.extend is None
                   else extended_config(out, args.extend))
        except ConfigError as err:
            print(format_config_error(err, f"aci.train: cannot resume {out}"), file=sys.stderr)
            return 2
        except CheckpointError as err:
            print(f"aci.train: cannot extend: {err}", file=sys.stderr)
            return 2
        if not (out / CHECKPOINT).is_file():
            # stopped before its first checkpoint: nothing to continue, so the run starts again
            print(f"aci.train: {out} has no checkpoint yet (the run stopped before its first); "
                  f"starting it from t = 0", file=sys.stderr)
            resume = False  # aci.run(overwrite=True) clears the directory and writes the config again
    elif args.extend is not None:
        print(f"aci.train: --extend {args.extend:g} continues a finished run: give it with "
              f"--resume RUN_DIR", file=sys.stderr)
        return 2
    else:
        overrides = list(args.overrides)
        if args.device:
            overrides.append(f"device={args.device}")
        try:
            cfg = load_config(args.config, overrides)
        except ConfigError as err:
            print(format_config_error(err, "aci.train"), file=sys.stderr)
            return 2
        out = where["out"] = Path(args.out) if args.out else default_run_dir(cfg)
    try:
        summary = run(cfg, out, quiet=args.quiet, figures=not args.no_figures, resume=resume,
                      overwrite=args.overwrite or bool(args.resume), threads=args.threads,
                      invocation=args.command_line).summary
    except RunDirectoryError as err:
        print(f"aci.train: {err}", file=sys.stderr)
        return 2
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
        if summary.get("actors_at_bound"):
            held = ", ".join(map(str, summary["actors_at_bound"]))
            print(f"warning: the actors of agents {held} end at their projection bound (actor.bound): "
                  f"the projection, not the critic, shapes their policies; raise the bound or drop it "
                  f"(actor.bound: .inf; docs/guide.md#run-directory)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
