"""Run ``configs/five_agents.yaml`` on a CUDA device and on the CPU; compare results and timings.

Usage (from the repository root)::

    python -m benchmarks.gpu_check [--horizon 0.2] [--batch 256] [--compile]

On a machine without CUDA it prints a skip message and exits with status 0 (``--device cpu``
runs the same comparison CPU against CPU, a dry run of the script). Otherwise it

1. integrates one scenario of the five-agent config over ``--horizon`` seconds with the
   configured split integrator on ``cpu`` and on ``cuda`` and compares the final states
   (relative to ``max(1, |entry|)``; the tolerance 1e-6 allows for the stiff critic amplifying
   rounding differences between the devices' kernels, ~1e6 in the first 10 ms, see
   ``benchmarks/agreement.py``);
2. checks that one integration interval on ``cuda`` makes no host-device synchronisation
   (``torch.cuda.set_sync_debug_mode("error")``): nothing in the hot path creates a tensor on
   the CPU or reads a value back;
3. times the run for one scenario and for ``--batch`` scenarios on both devices;
4. with ``--compile``: runs the device's integration interval once with the many-steps path
   (the default: the steps between two events as one compiled ``while_loop``,
   ``aci.multistep.MultiStep``) and once with ``multistep=False`` (one compiled call per step),
   checks that they agree bit for bit (they do on the CPU, tests/test_multistep.py), and times
   both. The loop reads its stop condition on the host every iteration, so on a GPU it is
   expected to synchronise once per step; check 2 is run on the per-step path for that reason
   and reported for the loop separately;
5. ``--agents N`` (default 1000; 0 skips): the random network of N paper agents of the scaling
   benchmark (``benchmarks/networks.py``, DNN identifiers, split step 1e-3) over ``--horizon``
   on both devices: final states compared as in 1, wall time per agent-step;
6. ``--extrapolation-batch B`` (default 256; 0 skips): B scenarios of
   ``configs/five_agents_extrapolation.yaml`` (x0 + U(-0.5, 0.5), no probe, the critic set by
   least squares at 50 points every 0.1 s) over ``--horizon`` on both devices: compared as in
   1 and timed per scenario-step.

On the CPU (``--device cpu``) every check runs CPU against CPU; with small sizes
(``--agents 20 --extrapolation-batch 2 --horizon 0.01``) it takes seconds, which is how the
script is tested without a GPU (tests/test_benchmarks.py).

It exits with status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

import numpy as np  # noqa: E402
import torch  # noqa: E402

from aci.config import load_config  # noqa: E402
from aci.experiment import build  # noqa: E402
from aci.solver import Integrator, run_simulation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "five_agents.yaml"
EXTRAPOLATION_CONFIG = ROOT / "configs" / "five_agents_extrapolation.yaml"
TOLERANCE = 1e-6


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def run(device: str, *, horizon: float, batch: int, compile: bool, multistep: bool = True):
    """Final state (B, D) on the CPU and wall seconds of a run of ``horizon`` seconds."""
    cfg = load_config(CONFIG, [f"device={device}", f"solver.compile={str(compile).lower()}"])
    return run_config(cfg, horizon=horizon, batch=batch, compile=compile, multistep=multistep)


def run_config(cfg, *, horizon: float, batch: int, compile: bool, multistep: bool = True):
    """:func:`run` of any config (on its ``device``): ``batch`` scenarios, the first at the
    configured ``x0``, the others moved by U(-0.5, 0.5) per component."""
    device = cfg.device
    x0 = np.array([a.x0 for a in cfg.agents])[None].repeat(batch, 0)
    if batch > 1:
        x0 = x0 + np.random.default_rng(0).uniform(-0.5, 0.5, x0.shape)
    ex = build(cfg, batch_x0=x0, seeds=list(range(batch)))
    s = cfg.solver
    integrator = Integrator(ex.loop, method=s.method, step_size=s.step_size, compile=compile,
                            multistep=multistep)
    with torch.no_grad():  # warm-up (and compile) on one recording interval
        integrator(ex.initial_state, 0.0, s.record_every)
    _sync(device)
    start = time.perf_counter()
    result = run_simulation(ex.loop, ex.initial_state, duration=horizon,
                            record_every=s.record_every, chunk=s.chunk, integrator=integrator)
    _sync(device)
    return result.states[-1].cpu(), time.perf_counter() - start, ex, integrator


def relative_difference(y_dev, y_cpu) -> float:
    """``max |a - b| / max(1, |b|)`` over the entries; NaN where ``y_dev`` is not finite."""
    if not bool(torch.isfinite(y_dev).all()):
        return float("nan")
    return ((y_dev - y_cpu).abs() / y_cpu.abs().clamp_min(1.0)).max().item()


def compare_config(label, make_config, device, *, horizon, batch, compile, per_step_of):
    """Run ``make_config(device)`` on the CPU and on ``device``; print the comparison and the
    timings; return the failure's text, or None."""
    y_cpu, wall_cpu, ex, _ = run_config(make_config("cpu"), horizon=horizon, batch=batch, compile=compile)
    y_dev, wall_dev, _, _ = run_config(make_config(device), horizon=horizon, batch=batch, compile=compile)
    rel = relative_difference(y_dev, y_cpu)
    ok = rel < TOLERANCE
    steps = round(horizon / ex.config.solver.step_size)
    unit = per_step_of * steps
    print(f"{label}: final state, {device} vs cpu: max relative difference {rel:.2e} (tolerance "
          f"{TOLERANCE:g}): {'pass' if ok else 'FAIL'}; wall {wall_cpu:.3g} s cpu, {wall_dev:.3g} s "
          f"{device} ({wall_cpu / wall_dev:.2f}x); us per {'agent' if per_step_of > 1 and batch == 1 else 'scenario'}"
          f"-step: {wall_cpu / unit * 1e6:.3g} cpu, {wall_dev / unit * 1e6:.3g} {device}")
    return None if ok else f"{label}: {device} and cpu results differ"


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.gpu_check", description=__doc__.splitlines()[0])
    p.add_argument("--horizon", type=float, default=0.2, help="simulated seconds (0.2)")
    p.add_argument("--batch", type=int, default=256, help="scenarios of the batched timing (256)")
    p.add_argument("--compile", action="store_true", help="torch.compile as the config does")
    p.add_argument("--device", default="cuda", help="the device compared with the CPU (cuda)")
    p.add_argument("--agents", type=int, default=1000,
                   help="agents of the random network of check 5 (1000; 0 skips it)")
    p.add_argument("--extrapolation-batch", type=int, default=256,
                   help="scenarios of the extrapolation config in check 6 (256; 0 skips it)")
    args = p.parse_args(argv)
    device = args.device
    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        print("SKIP: no CUDA device (torch.cuda.is_available() is False, torch "
              f"{torch.__version__}); nothing to compare. Run this on a machine with a GPU.")
        return 0
    torch.set_default_dtype(torch.float64)
    name = torch.cuda.get_device_name() if torch.device(device).type == "cuda" else device
    print(f"device: {name}, torch {torch.__version__}, horizon {args.horizon:g} s, "
          f"compile {args.compile}")
    failures = []

    y_cpu, wall_cpu, _, _ = run("cpu", horizon=args.horizon, batch=1, compile=args.compile)
    y_dev, wall_dev, ex, integrator = run(device, horizon=args.horizon, batch=1,
                                          compile=args.compile, multistep=False)
    rel = ((y_dev - y_cpu).abs() / y_cpu.abs().clamp_min(1.0)).max().item()
    ok = bool(torch.isfinite(y_dev).all()) and rel < TOLERANCE
    print(f"1. final state, {device} vs cpu: max relative difference {rel:.2e} "
          f"(tolerance {TOLERANCE:g}): {'pass' if ok else 'FAIL'}")
    if not ok:
        failures.append(f"{device} and cpu results differ")

    # 2. no host-device synchronisation inside one integration interval
    if torch.device(device).type == "cuda":
        y = ex.initial_state
        torch.cuda.synchronize()
        try:
            torch.cuda.set_sync_debug_mode("error")
            with torch.no_grad():
                integrator(y, 0.0, ex.config.solver.record_every)
            print("2. no host-device synchronisation in an integration interval: pass")
        except RuntimeError as err:
            print(f"2. host-device synchronisation in the hot path: FAIL ({err})")
            failures.append("synchronisation in the hot path")
        finally:
            torch.cuda.set_sync_debug_mode("default")

    # 3. timings
    _, wall_cpu_b, _, _ = run("cpu", horizon=args.horizon, batch=args.batch, compile=args.compile)
    _, wall_dev_b, _, _ = run(device, horizon=args.horizon, batch=args.batch,
                              compile=args.compile)
    print("3. wall seconds per simulated second (lower is better):")
    print(f"   | scenarios | cpu | {device} | cpu / {device} |")
    print("   | --- | --- | --- | --- |")
    for B, c, g in ((1, wall_cpu, wall_dev), (args.batch, wall_cpu_b, wall_dev_b)):
        print(f"   | {B} | {c / args.horizon:.3g} | {g / args.horizon:.3g} | {c / g:.2f} |")
    # 4. the many-steps path against the per-step path, on the device
    if args.compile:
        y_loop, wall_loop, ex_loop, loop_integrator = run(device, horizon=args.horizon, batch=1,
                                                          compile=True, multistep=True)
        same = bool(torch.equal(y_loop, y_dev))
        print(f"4. many steps per call vs one call per step on {device}: "
              f"{'equal bit for bit' if same else 'DIFFER'} (max abs difference "
              f"{(y_loop - y_dev).abs().max().item():.2e}); wall {wall_loop:.3g} s against "
              f"{wall_dev:.3g} s ({wall_dev / wall_loop:.2f}x)")
        if not same:
            failures.append("the many-steps path differs from the per-step path")
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
            try:
                torch.cuda.set_sync_debug_mode("warn")
                with torch.no_grad():
                    loop_integrator(ex_loop.initial_state, 0.0, ex_loop.config.solver.record_every)
            finally:
                torch.cuda.set_sync_debug_mode("default")
            print("   (the loop's synchronisations, if any, are printed as warnings above)")
    # 5. the large network, one scenario
    if args.agents > 0:
        from .networks import network_config

        def network(dev):
            return network_config(args.agents, seed=args.agents, overrides={"device": dev})

        failure = compare_config(f"5. {args.agents} agents (random graph, DNN, split at 1e-3)", network,
                                 device, horizon=args.horizon, batch=1, compile=args.compile,
                                 per_step_of=args.agents)
        failures += [failure] if failure else []
    # 6. a batch of scenarios of the extrapolation config
    if args.extrapolation_batch > 0:
        def extrapolation(dev):
            return load_config(EXTRAPOLATION_CONFIG, [f"device={dev}",
                                                      f"solver.compile={str(args.compile).lower()}"])

        failure = compare_config(f"6. {args.extrapolation_batch} scenarios of five_agents_extrapolation.yaml",
                                 extrapolation, device, horizon=args.horizon,
                                 batch=args.extrapolation_batch, compile=args.compile,
                                 per_step_of=args.extrapolation_batch)
        failures += [failure] if failure else []
    if failures:
        print("FAILED: " + "; ".join(failures))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
