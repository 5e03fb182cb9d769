"""Benchmarks of aci against a plain NumPy implementation, measured in one run.

Usage (from the repository root)::

    python -m benchmarks.run                 # the full table (about 9 minutes on 2 busy cores)
    python -m benchmarks.run --quick         # a reduced version (about 3 minutes, most compiling)
    python -m benchmarks.run --quick --no-compile   # eager rows only (about 1 minute)

It prints a markdown table and writes it to ``--out`` (default ``benchmarks/results.md``):

0. the agreement check, asserted before anything is timed: with the exact drift, the framework
   and the NumPy baseline (``benchmarks/numpy_baseline.py``) integrate the same trajectory to
   1e-9 over 1 s (RK4, Kutta's 3/8 rule, at dt = 5e-5);
1. microseconds per right-hand-side evaluation of ``configs/five_agents.yaml`` (eager and
   compiled against the baseline);
2. simulated seconds per wall second for that config over a fixed horizon, the same for both
   sides: the configured split integrator at dt = 1e-3 against the baseline's RK4 at the step it
   needs (5e-5; 2.5e-4 and 1.25e-4 go to NaN, docs/method.md#numerics), and at equal step;
3. cost per agent per evaluation for N identical paper agents on random graphs
   (``benchmarks/networks.py``);
4. cost per step for a batch of B independent five-agent scenarios (different initial states
   and identifier seeds, built by ``aci.experiment.build(cfg, batch_x0=..., seeds=...)``).

Every ratio compares numbers measured in this run, interleaved where they are short, so that
other jobs on the machine slow both sides alike; each timing is the best of a few repeats.
Compile times are reported separately and never included in a timing.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

import numpy as np  # noqa: E402
import torch  # noqa: E402

from aci.compiling import compiled, steady_state  # noqa: E402
from aci.config import load_config  # noqa: E402
from aci.experiment import build  # noqa: E402
from aci.solver import Integrator, run_simulation  # noqa: E402
from aci.solvers.rk4_fused import FusedRK4  # noqa: E402
from aci.split import SplitRK4  # noqa: E402

from .agreement import baseline_of, trajectory_difference  # noqa: E402
from .networks import network_config  # noqa: E402
from .numpy_baseline import rk4_step  # noqa: E402
from .numpy_lean import LeanLoop  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "five_agents.yaml"
BASELINE_STEP = 5e-5  # RK4 at 2.5e-4 and 1.25e-4 goes to NaN in the first second (docs/method.md#numerics)
TOLERANCE = 1e-9
SPLIT_STEP = 1e-3  # section 3's split step: any step costs the same


# ----------------------------------------------------------------------------- timing helpers
def per_call(fn, *, min_time: float, repeats: int) -> float:
    """Seconds per call of ``fn``: the best, over ``repeats``, of the mean over >= min_time."""
    best = math.inf
    for _ in range(repeats):
        n, start = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_time:
                break
        best = min(best, elapsed / n)
    return best


def interleaved(fns: dict, *, min_time: float, repeats: int) -> dict:
    """``per_call`` of several functions, repeat by repeat in turn (contention hits all alike)."""
    best = {k: math.inf for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            best[k] = min(best[k], per_call(fn, min_time=min_time, repeats=1))
    return best


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def fmt(x, digits=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if abs(x) >= 100:
        return f"{x:,.0f}"
    return f"{x:.{digits}g}"


# ----------------------------------------------------------------------------- the sections
class Report:
    def __init__(self):
        self.lines: list[str] = []
        self.targets: list[tuple[str, str, str]] = []

    def add(self, *lines):
        for line in lines:
            self.lines.append(line)
            print(line, flush=True)

    def table(self, header, rows):
        self.add("| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |")
        for r in rows:
            self.add("| " + " | ".join(str(c) for c in r) + " |")
        self.add("")

    def target(self, name, measured, met):
        self.targets.append((name, measured, "yes" if met else "**no**"))


def five_agents(args, overrides=()):
    return load_config(CONFIG, [f"device={args.device}", *overrides])


def section_check(rep: Report, args):
    rep.add("## 0. Agreement with the NumPy baseline (asserted before timing)", "")
    cfg = five_agents(args)
    out = trajectory_difference(cfg, duration=args.check_horizon, step_size=BASELINE_STEP,
                                compile=args.compile and not args.quick)
    ok = out["finite"] and out["max_relative_difference"] < TOLERANCE
    rep.table(["check", "horizon", "step", "max relative difference (per quantity)",
               "at the end", "entry by entry", "tolerance", "result"],
              [["exact drift, RK4 (3/8 rule), five agents", f"{args.check_horizon:g} s",
                f"{BASELINE_STEP:g}", f"{out['max_relative_difference']:.2e}",
                f"{out['final_relative_difference']:.2e}",
                f"{out['max_entrywise_difference']:.2e}", f"{TOLERANCE:g}",
                "pass" if ok else "FAIL"]])
    rep.add("(Compared at ten times; per agent and state component, max |difference| / max(1, "
            "max |entry| of the component); why not entry by entry: `benchmarks/agreement.py`. "
            f"Wall {out['framework_s']:.1f} s aci, {out['baseline_s']:.1f} s NumPy.)", "")
    if not ok:
        raise SystemExit(f"the framework and the NumPy baseline disagree: {out}")


def section_rhs(rep: Report, args, state):
    rep.add("## 1. Right-hand side, `configs/five_agents.yaml` (one scenario)", "")
    cfg = five_agents(args)
    ex = build(cfg)
    loop, y = ex.loop, ex.initial_state
    base, yb = baseline_of(cfg, ex)
    t = torch.tensor(0.37, dtype=y.dtype, device=y.device)
    lean = LeanLoop.from_config(cfg)
    lean_rate, base_rate = lean.rhs(0.37, yb), base.rhs(0.37, yb)
    lean_error = float(np.abs(lean_rate - base_rate).max() / np.abs(base_rate).max())
    if not lean_error < 1e-13:
        raise SystemExit(f"the lean NumPy loop and the baseline disagree ({lean_error:.1e})")
    fns = {"numpy": lambda: base.rhs(0.37, yb), "lean": lambda: lean.rhs(0.37, yb),
           "eager": lambda: loop(t, y)}
    compile_s = {}
    if args.compile:
        rhs = compiled(loop)
        _, compile_s["rhs"] = timed(lambda: rhs(t, y))
        fns["compiled"] = lambda: rhs(t, y)

        def ten_steady():
            with steady_state():
                for _ in range(10):
                    rhs(t, y)

        fns["steady x10"] = ten_steady
        split = SplitRK4(loop, compile=True)
        s = loop.split_state(y)
        carried = split.start(t, s)  # the evaluation a step takes from the one before
        _, compile_s["split"] = timed(lambda: split._step(t, s, cfg.solver.step_size, *carried))
        fns["split step"] = lambda: split._step(t, s, cfg.solver.step_size, *carried)
    with torch.no_grad():
        best = interleaved(fns, min_time=args.min_time, repeats=args.repeats)
    us = {k: v * 1e6 for k, v in best.items()}
    rows = [["NumPy baseline (Python loop over agents)", fmt(us["numpy"]), "1"],
            ["a lean per-agent NumPy loop written apart (`benchmarks/numpy_lean.py`)",
             fmt(us["lean"]), fmt(us["numpy"] / us["lean"])],
            ["aci, eager", fmt(us["eager"]), fmt(us["numpy"] / us["eager"])]]
    rep.target("the NumPy baseline's RHS no slower than a lean per-agent loop",
               f"{us['numpy']:.0f} us vs {us['lean']:.0f} us", us["numpy"] <= us["lean"])
    if args.compile:
        per_eval = us["split step"] / 4
        steady = us["steady x10"] / 10
        rows += [["aci, compiled (`torch.compile(loop)`, one call)", fmt(us["compiled"]),
                  fmt(us["numpy"] / us["compiled"])],
                 ["aci, compiled, calls in steady state (guards skipped, as in `Integrator`)",
                  fmt(steady), fmt(us["numpy"] / steady)],
                 ["aci, compiled split step / 4 (the configured run's evaluations)",
                  fmt(per_eval), fmt(us["numpy"] / per_eval)]]
        rep.target("RHS >= 5x faster than NumPy (compiled, one call)",
                   f"{us['numpy'] / us['compiled']:.1f}x", us["numpy"] / us["compiled"] >= 5)
        rep.target("RHS >= 5x faster than NumPy (compiled, inside the split step)",
                   f"{us['numpy'] / per_eval:.1f}x", us["numpy"] / per_eval >= 5)
    rep.table(["implementation", "us / evaluation", "speed-up vs NumPy"], rows)
    rep.add(f"(The lean loop computes the baseline's derivative to {lean_error:.0e} relative, "
            "checked before timing; both loop over the agents in Python.)", "")
    if compile_s:
        rep.add(f"(compile: {compile_s['rhs']:.0f} s for the right-hand side, "
                f"{compile_s['split']:.0f} s for the split step; a split step makes four "
                "evaluations and two exact critic flows in one compiled call)", "")
    state["numpy_us"] = us["numpy"]


def section_run(rep: Report, args, state):
    H = args.horizon
    rep.add(f"## 2. Whole run, `configs/five_agents.yaml`, {H:g} simulated seconds", "")
    cfg = five_agents(args)
    s = cfg.solver
    rows, final = [], {}  # final: max |x - x_NumPy| at the end, per row

    # NumPy baseline: RK4 at the step it needs, recording every record_every like a run does.
    ex = build(cfg)
    base, yb = baseline_of(cfg, ex)
    n_rec, per_rec = round(H / s.record_every), round(s.record_every / BASELINE_STEP)

    def numpy_run():
        y, record = yb, []
        for k in range(n_rec):
            for j in range(per_rec):
                y = rk4_step(base.rhs, (k * per_rec + j) * BASELINE_STEP, y, BASELINE_STEP)
            y = base.reset_gains(y)  # at the records, where aci resets too
            record.append(y.copy())
        return y

    y_np, wall_np = timed(numpy_run)
    x_np = np.stack([base.unpack_agent(y_np, i)["x"] for i in range(cfg.n_agents)])
    rows.append(["NumPy baseline, RK4 (3/8 rule)", f"{BASELINE_STEP:g}", 4, fmt(wall_np),
                 fmt(H / wall_np), "1", "0"])

    def aci_run(method, step, compile, label, startup=False):
        ex = build(cfg)
        integrator = Integrator(ex.loop, method=method, step_size=step, compile=compile)
        compile_s = 0.0
        if compile:  # compile (and warm) on a throw-away run of one record interval
            with torch.no_grad():
                _, compile_s = timed(lambda: integrator(ex.initial_state, 0.0, s.record_every))
        result, wall = timed(lambda: run_simulation(
            ex.loop, ex.initial_state, duration=H, record_every=s.record_every, chunk=s.chunk,
            divergence_bound=s.divergence_bound, integrator=integrator,
            startup_duration=s.startup_duration if startup else 0.0,
            startup_substeps=s.startup_substeps))
        evals = 4  # split_rk4 too: it carries its end evaluation into the next step
        x = ex.loop.layout.unpack(result.states[-1])["x"][0].cpu().numpy()
        final[label] = np.abs(x - x_np).max()
        rows.append([label, f"{step:g}", evals, fmt(wall), fmt(H / wall), fmt(wall_np / wall),
                     f"{final[label]:.1e}"])
        return wall, compile_s

    configured = f"aci {s.method}, {'compiled' if args.compile else 'eager'} (the config)"
    wall_cfg, comp = aci_run(s.method, s.step_size, args.compile, configured, startup=True)
    if args.compile:
        aci_run("split_rk4", s.step_size, False, "aci split_rk4, eager", startup=True)
        rep.target(f"whole run >= 5x faster over {H:g} s (split at {s.step_size:g} vs NumPy RK4 "
                   f"at {BASELINE_STEP:g})",
                   f"{wall_np / wall_cfg:.0f}x", wall_np / wall_cfg >= 5)
    if args.compile and not args.quick:
        # The configured run over its whole duration: its fixed costs (the startup layer's
        # steps, the first calls) weigh on a 0.25 s horizon as they do not on the real run.
        # NumPy's cost per step is constant (no compile), so its time for the duration is
        # extrapolated.
        ex = build(cfg)
        integrator = Integrator(ex.loop, method=s.method, step_size=s.step_size, compile=True)
        with torch.no_grad():
            integrator(ex.initial_state, 0.0, s.record_every)  # compiled above: cache warm
        _, wall_full = timed(lambda: run_simulation(
            ex.loop, ex.initial_state, duration=s.duration, record_every=s.record_every,
            chunk=s.chunk, divergence_bound=s.divergence_bound, integrator=integrator,
            startup_duration=s.startup_duration, startup_substeps=s.startup_substeps))
        numpy_full = wall_np * s.duration / H
        rows.append([f"aci {s.method}, compiled (the config), its whole {s.duration:g} s; NumPy "
                     f"extrapolated: {numpy_full:.0f} s", f"{s.step_size:g}", 4, fmt(wall_full),
                     fmt(s.duration / wall_full), fmt(numpy_full / wall_full), "-"])
        rep.target(f"whole run >= 5x faster, the config's {s.duration:g} s (NumPy extrapolated "
                   f"from {H:g} s)", f"{numpy_full / wall_full:.0f}x", numpy_full / wall_full >= 5)
    if args.compile and not args.quick:  # two more compiles: the full version only
        wall_eq, _ = aci_run("split_rk4", BASELINE_STEP, True, "aci split_rk4, compiled, equal step")
        wall_rk4, _ = aci_run("rk4", BASELINE_STEP, True,
                              "aci rk4 (torchdiffeq, 3/8 rule), compiled RHS, equal step")
        wall_fused, _ = aci_run("rk4_fused", BASELINE_STEP, True,
                                "aci rk4_fused (the same steps, one compiled call each), equal step")
        rep.target("(for the record) whole run at equal step 5e-5, split vs RK4",
                   f"{wall_np / wall_eq:.1f}x", wall_np / wall_eq >= 5)
        rep.target("(for the record) whole run at equal step 5e-5, RK4 vs RK4",
                   f"{wall_np / wall_rk4:.1f}x", wall_np / wall_rk4 >= 5)
        rep.target("(for the record) whole run at equal step 5e-5, rk4_fused vs RK4",
                   f"{wall_np / wall_fused:.1f}x", wall_np / wall_fused >= 5)
    rep.table(["integrator", "step", "evaluations / step", "wall s", "simulated s / wall s",
               "speed-up vs NumPy", f"max abs x(t={H:g}) - NumPy's"], rows)
    rep.add(f"Last column: are they computing the same run (max |x| = {np.abs(x_np).max():.2f})? "
            "The split scheme integrates the stiff critic exactly, so its step can be 20x the one "
            "explicit RK4 needs for stability; it is second order, so at the configured step "
            "(with its startup layer, docs/results/stiffness.md) it differs from "
            "RK4 at 5e-5 by its O(h^2) splitting error, and at equal step it makes four "
            "evaluations per step, as RK4 does, plus two exact critic flows.", "")
    if args.compile:
        rep.add(f"(compile of the configured step: {comp:.0f} s, not included)", "")


def _agents_case(N, args):
    """The right-hand side of a random network of N agents (NumPy, eager, compiled) and the
    compiled split step, as functions to time, and the table row's fixed entries."""
    cfg = network_config(N, seed=N, overrides={"device": args.device})
    ex = build(cfg)
    loop, y = ex.loop, ex.initial_state
    base, yb = baseline_of(cfg, ex)
    t = torch.tensor(0.37, dtype=y.dtype, device=y.device)
    fns = {(N, "numpy"): lambda: base.rhs(0.37, yb), (N, "eager"): lambda: loop(t, y)}
    comp = None
    if args.compile:
        rhs = compiled(loop)
        _, comp = timed(lambda: rhs(t, y))
        fns[(N, "compiled")] = lambda: rhs(t, y)
        # the evaluations as a run makes them: four per compiled split step, one call per step
        split, s, h = SplitRK4(loop, compile=True), loop.split_state(y), SPLIT_STEP
        carried = split.start(t, s)
        split._step(t, s, h, *carried)
        fns[(N, "split step")] = lambda: split._step(t, s, h, *carried)
    return fns, [N, loop.n_basis, int(ex.graph.max_neighbourhood)], comp


def section_agents(rep: Report, args):
    rep.add("## 3. Scaling in the number of agents (random graphs, paper agents, one scenario)",
            "")
    rep.add("Spanning tree from one pinned agent, in-degree <= 2, quadratic bases with cross terms "
            "over each neighbourhood (M = 21 for three blocks), DNN identifiers. Cost per agent "
            "per right-hand-side evaluation: one call, and inside a compiled split step "
            f"(dt = {SPLIT_STEP:g}; its four evaluations and two critic flows / 4), where the "
            "call's fixed cost is shared by four evaluations as in a run.", "")
    rows, per_agent, fns, fixed = [], {}, {}, {}
    for N in args.agents:
        case, fixed[N], comp = _agents_case(N, args)
        fns.update(case)
        fixed[N].append(comp)
    with torch.no_grad():  # every N in turn, repeat by repeat: ratios across N from one round
        best = interleaved(fns, min_time=args.min_time, repeats=args.repeats)
    for N in args.agents:
        us = {mode: best[(n, mode)] * 1e6 / n for (n, mode) in best if n == N}
        if "split step" in us:
            us["split step"] /= 4
        per_agent[N] = us
        *head, comp = fixed[N]
        rows.append([*head, fmt(us["numpy"]), fmt(us["eager"]), fmt(us.get("compiled")),
                     fmt(us.get("split step")), fmt(comp, 2) if comp is not None else "-"])
    rep.table(["N", "M (padded)", "K", "NumPy us / agent", "aci eager us / agent",
               "aci compiled us / agent", "aci compiled split step / 4 us / agent",
               "compile s (RHS)"], rows)
    big = [n for n in per_agent if n >= 50]
    for mode in ("eager", "compiled", "split step"):
        vals = [per_agent[n][mode] for n in big if mode in per_agent[n]]
        if len(vals) >= 2:
            spread = max(vals) / min(vals)
            grow = per_agent[big[-1]][mode] / per_agent[big[0]][mode]
            label = "compiled, inside the split step" if mode == "split step" else mode
            rep.add(f"{label}: cost per agent from N = {big[0]} to N = {big[-1]} varies by "
                    f"{spread:.2f}x (N = {big[-1]} / N = {big[0]}: {grow:.2f})", "")
            rep.target(f"cost per agent within 2x from N = {big[0]} to {big[-1]} ({label})",
                       f"max/min {spread:.2f}x", spread <= 2)
    rep.add("")


def _batch_case(cfg, x0, h, args) -> dict:
    """The split step (eager, and compiled) for the batch of scenarios starting at ``x0`` (B, N, n),
    as functions to time; compiled before it returns."""
    B = len(x0)
    ex = build(cfg, batch_x0=x0, seeds=list(range(B)))
    loop = ex.loop
    state = loop.split_state(ex.initial_state)
    t = torch.tensor(0.37, dtype=ex.initial_state.dtype, device=ex.initial_state.device)
    eager = SplitRK4(loop)
    with torch.no_grad():
        carried = eager.start(t, state)
    fns = {(B, "eager"): lambda: eager._step(t, state, h, *carried)}
    if args.compile:
        fast = SplitRK4(loop, compile=True)
        with torch.no_grad():
            fast._step(t, state, h, *carried)  # compile
        fns[(B, "compiled")] = lambda: fast._step(t, state, h, *carried)
    return fns


def section_batch(rep: Report, args):
    rep.add("## 4. Scaling in the batch of independent scenarios (`configs/five_agents.yaml`)", "")
    cfg = five_agents(args)
    h = cfg.solver.step_size
    rep.add("Different initial states (configured x0 + U(-0.5, 0.5)) and identifier seeds per "
            f"scenario; cost per split step (dt = {h:g}, the config's), all scenarios together. "
            "Every batch size is built and compiled first, then all are timed in turn, repeat by "
            "repeat, so that the ratios compare timings taken minutes apart by no more than one "
            "round.", "")
    rows, fns = [], {}
    # Largest first: a compiled call checks the guards of the versions compiled after its own
    # before it finds its own, so the single scenario, compiled last, pays for none of them.
    for B in sorted(args.batches, reverse=True):
        rng = np.random.default_rng(B)
        x0 = np.array([a.x0 for a in cfg.agents])[None] + rng.uniform(-0.5, 0.5, (B, 5, 2))
        fns.update(_batch_case(cfg, x0, h, args))
    with torch.no_grad():
        best = interleaved(fns, min_time=args.min_time, repeats=args.repeats)
    cost = {B: {mode: best[(b, mode)] * 1e6 for (b, mode) in best if b == B} for B in args.batches}
    b0 = args.batches[0]
    for B in args.batches:
        c = cost[B]
        rows.append([B, fmt(c["eager"]), fmt(c["eager"] / cost[b0]["eager"]),
                     fmt(c["eager"] / B),
                     fmt(c.get("compiled")),
                     fmt(c["compiled"] / cost[b0]["compiled"]) if "compiled" in c else "-",
                     fmt(c["compiled"] / B) if "compiled" in c else "-"])
    rep.table(["B", "eager us / step", f"eager / B = {b0}", "eager us / step / scenario",
               "compiled us / step", f"compiled / B = {b0}", "compiled us / step / scenario"],
              rows)
    if 256 in cost and 1 in cost:
        for mode in ("eager", "compiled"):
            if mode in cost[256]:
                r = cost[256][mode] / cost[1][mode]
                rep.target(f"B = 256 costs <= 8x B = 1 per step ({mode})", f"{r:.1f}x", r <= 8)


ONE_THREAD_XLA = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false", "PJRT_NPROC": "1"}
"""XLA on one thread, as torch (``OMP_NUM_THREADS=1``) and NumPy run here: Eigen's own threads
off, and ``PJRT_NPROC=1`` sizes the CPU client's thread pool, on which XLA's runtime otherwise
runs independent kernels of one program side by side (the first JAX version used a second
thread for ~45% of its work, unless the process was pinned to one core)."""


def _import_jax():
    """The JAX baseline, or None where JAX is not installed (the ``bench`` extra)."""
    for name, value in ONE_THREAD_XLA.items():  # read when JAX starts its backend
        os.environ.setdefault(name, value)
    try:
        import jax

        from . import jax_baseline
    except ImportError:
        return None, None
    return jax, jax_baseline


def _jax_check(jax_baseline, args, identifier, duration, step):
    """aci (eager, split at ``step``, gain reset every 0.01 s) against the JAX baseline: the
    worst per-quantity difference over the records (``quantity_difference``)."""
    cfg = five_agents(args, [f"identifier.kind={identifier}"])
    ex = build(cfg)
    record = 0.01
    result = run_simulation(ex.loop, ex.initial_state, duration=duration, record_every=record,
                            integrator=Integrator(ex.loop, method="split_rk4", step_size=step))
    model = jax_baseline.JaxACI.from_config(cfg, reset_every=record)
    parts = lambda y: {k: v[0].numpy() for k, v in ex.loop.layout.unpack(y).items()}  # noqa: E731
    _, records = model.run(model.from_framework(parts(ex.initial_state)), duration, step)
    worst = 0.0
    for r, y in enumerate(result.states[1:]):
        ref = model.from_framework(parts(y))
        worst = max(worst, jax_baseline.quantity_difference(
            {k: np.asarray(v[r]) for k, v in records.items()}, ref))
    return worst


EXTRAPOLATION_CONFIG = ROOT / "configs" / "five_agents_extrapolation.yaml"
NETWORK_AGENTS = 1000  # the large network of section 5 (section 3's random graph)


def _jax_extrapolation_check(jax_baseline, args, duration):
    """The extrapolation config between two events (critic evaluated at t = 0 and held): aci's
    eager rk4_fused without events against JaxACI's RK4, the per-quantity difference at the end."""
    cfg = load_config(EXTRAPOLATION_CONFIG, [f"device={args.device}"])
    ex = build(cfg)
    h = cfg.solver.step_size
    y = Integrator(ex.loop, method="rk4_fused", step_size=h, events=False)(ex.initial_state, 0.0, duration)
    model = jax_baseline.JaxACI.from_config(cfg, reset_every=duration)
    parts = lambda y: {k: v[0].cpu().numpy() for k, v in ex.loop.layout.unpack(y).items()}  # noqa: E731
    final, _ = model.run(model.from_framework(parts(ex.initial_state)), duration, h, method="rk4")
    return jax_baseline.quantity_difference(final, model.from_framework(parts(y)))


def _jax_network_check(jax_baseline, args, cfg):
    """One right-hand side of the large network: JaxACI against aci (eager) at the initial
    state, the largest difference relative to the largest rate."""
    ex = build(cfg)
    y = ex.initial_state
    rate = ex.loop(torch.tensor(0.37, dtype=y.dtype, device=y.device), y)
    model = jax_baseline.JaxACI.from_config(cfg)
    parts = lambda y: {k: v[0].cpu().numpy() for k, v in ex.loop.layout.unpack(y).items()}  # noqa: E731
    got = jax_baseline.jax.jit(model.rhs)(0.37, model.from_framework(parts(y)))
    ref = model.from_framework(parts(rate))
    scale = max(float(np.abs(v).max()) for v in ref.values())
    return max(float(np.abs(np.asarray(got[k]) - ref[k]).max()) for k in got) / scale


def section_jax(rep: Report, args):
    rep.add("## 5. Against a JAX implementation (`benchmarks/jax_baseline.py`)", "")
    if not args.compile:
        rep.add("(skipped: it compares aci's compiled steps; run without --no-compile)", "")
        return
    jax, jax_baseline = _import_jax()
    if jax is None:
        rep.add("JAX is not installed: `pip install -c constraints.txt -e '.[bench]'` "
                "(`make bench` does it).", "")
        return
    rep.add("The same equations written the way a user who cares about speed would: vectorised "
            "over agents (padded bases), `jax.jit`, `lax.scan` over the steps, `jax.vmap` over "
            f"scenarios; JAX {jax.__version__}, float64, `XLA_FLAGS={os.environ['XLA_FLAGS']}`, "
            f"`PJRT_NPROC={os.environ.get('PJRT_NPROC')}` (one thread, as torch's "
            f"{torch.get_num_threads()} and NumPy's). It imports nothing "
            "from aci. aci's numbers are its compiled steps (`torch.compile`, the calls in "
            "steady state as `Integrator` makes them), timed in turn with JAX's in this run.", "")
    cfg = five_agents(args)
    h_split, h_rk4 = cfg.solver.step_size, BASELINE_STEP

    # agreement first: exact drift over 1 s, the DNN identifier over 0.25 s (quick: 0.1, 0.05)
    checks = [("exact", 0.1 if args.quick else 1.0), ("dnn", 0.05 if args.quick else 0.25)]
    rows = []
    for identifier, duration in checks:
        diff = _jax_check(jax_baseline, args, identifier, duration, h_split)
        rows.append([f"{identifier}, split at {h_split:g}, gain reset every 0.01 s",
                     f"{duration:g} s", f"{diff:.1e}", f"{TOLERANCE:g}",
                     "pass" if diff < TOLERANCE else "FAIL"])
        if not diff < TOLERANCE:
            raise SystemExit(f"aci and the JAX baseline disagree ({identifier}): {diff:.2e}")
    ex_duration = 0.02 if args.quick else 0.1
    diff = _jax_extrapolation_check(jax_baseline, args, ex_duration)
    rows.append(["`five_agents_extrapolation.yaml` between two events, RK4 at its step",
                 f"{ex_duration:g} s", f"{diff:.1e}", f"{TOLERANCE:g}", "pass" if diff < TOLERANCE else "FAIL"])
    if not diff < TOLERANCE:
        raise SystemExit(f"aci and the JAX baseline disagree (extrapolation step): {diff:.2e}")
    big_cfg = network_config(NETWORK_AGENTS, seed=NETWORK_AGENTS, overrides={"device": args.device})
    diff = _jax_network_check(jax_baseline, args, big_cfg)
    rows.append([f"{NETWORK_AGENTS} agents (section 3's graph), one right-hand side", "-",
                 f"{diff:.1e} (of the largest rate)", "1e-13", "pass" if diff < 1e-13 else "FAIL"])
    if not diff < 1e-13:
        raise SystemExit(f"aci and the JAX baseline disagree ({NETWORK_AGENTS} agents): {diff:.2e}")
    rep.table(["agreement with aci (eager)", "horizon", "max relative difference (per quantity)",
               "tolerance", "result"], rows)

    ex = build(cfg)
    loop, y = ex.loop, ex.initial_state
    base, yb = baseline_of(cfg, ex)
    model = jax_baseline.JaxACI.from_config(cfg)
    parts = {k: v.numpy() for k, v in loop.layout.unpack(y).items()}
    s1 = {k: v[0] for k, v in model.from_framework(parts).items()}
    t = torch.tensor(0.37, dtype=y.dtype)
    n_steps = 200 if args.quick else 1000

    def jax_steps(state, method, h, n, batched=False, m=model):
        run = lambda: jax.block_until_ready(  # noqa: E731
            m.simulate(state, 0.37, h, method, 1, n, batched))
        return run, timed(run)[1]  # compiled on this first call

    # JaxACI, and the first version (EinsumJaxACI: gathers and einsum), timed in turn with it
    before = jax_baseline.EinsumJaxACI.from_config(cfg)
    fns, compile_s = {}, {}
    fns["jax rk4"], compile_s["jax rk4"] = jax_steps(s1, "rk4", h_rk4, n_steps)
    fns["jax split"], compile_s["jax split"] = jax_steps(s1, "split_rk4", h_split, n_steps)
    fns["jax0 rk4"], compile_s["jax0 rk4"] = jax_steps(s1, "rk4", h_rk4, n_steps, m=before)
    fns["jax0 split"], compile_s["jax0 split"] = jax_steps(s1, "split_rk4", h_split, n_steps, m=before)
    fused = FusedRK4(loop, compile=True)
    _, compile_s["aci rk4"] = timed(lambda: fused._step(t, y, h_rk4))
    split = SplitRK4(loop, compile=True)
    ys = loop.split_state(y)
    # a split step carries its end evaluation (rate, aux) into the next: start it once
    carried = split.start(t, ys)
    split_step = lambda t, s, h: split._step(t, s, h, *carried)  # noqa: E731
    _, compile_s["aci split"] = timed(lambda: split_step(t, ys, h_split))

    def ten(step, state, h):
        def run():
            with steady_state():
                for _ in range(10):
                    step(t, state, h)
        return run

    fns["aci rk4"], fns["aci split"] = ten(fused._step, y, h_rk4), ten(split_step, ys, h_split)
    fns["numpy rk4"] = lambda: rk4_step(base.rhs, 0.37, yb, h_rk4)

    # the extrapolation config's step (rk4_fused at 1e-3; the critic is set at events, every
    # 0.1 s, and held in between): aci's compiled step against JaxACI's RK4 of what moves
    cfg_ex = load_config(EXTRAPOLATION_CONFIG, [f"device={args.device}"])
    h_ex = cfg_ex.solver.step_size
    ex_ex = build(cfg_ex)
    y_ex = ex_ex.initial_state
    fused_ex = FusedRK4(ex_ex.loop, compile=True)
    _, compile_s["aci extrapolation"] = timed(lambda: fused_ex._step(t, y_ex, h_ex))
    fns["aci extrapolation"] = ten(fused_ex._step, y_ex, h_ex)
    model_ex = jax_baseline.JaxACI.from_config(cfg_ex)
    s_ex = {k: v[0] for k, v in model_ex.from_framework(
        {k: v.numpy() for k, v in ex_ex.loop.layout.unpack(y_ex).items()}).items()}
    fns["jax extrapolation"], compile_s["jax extrapolation"] = jax_steps(s_ex, "rk4", h_ex, n_steps, m=model_ex)

    # the large network: section 3's random graph of NETWORK_AGENTS agents, split step at SPLIT_STEP
    ex_big = build(big_cfg)
    ys_big = ex_big.loop.split_state(ex_big.initial_state)
    split_big = SplitRK4(ex_big.loop, compile=True)
    carried_big = split_big.start(t, ys_big)
    split_big_step = lambda t, s, h: split_big._step(t, s, h, *carried_big)  # noqa: E731
    _, compile_s["aci network"] = timed(lambda: split_big_step(t, ys_big, SPLIT_STEP))
    fns["aci network"] = ten(split_big_step, ys_big, SPLIT_STEP)
    big_parts = {k: v.numpy() for k, v in ex_big.loop.layout.unpack(ex_big.initial_state).items()}
    n_big = 5 if args.quick else 20
    for key, cls in (("jax network", jax_baseline.JaxACI), ("jax0 network", jax_baseline.EinsumJaxACI)):
        m = cls.from_config(big_cfg)
        s_big = {k: v[0] for k, v in m.from_framework(big_parts).items()}
        fns[key], compile_s[key] = jax_steps(s_big, "split_rk4", SPLIT_STEP, n_big, m=m)

    # batch: aci's compiled split step for B scenarios against JAX's vmap of its own
    B = 16 if args.quick else 256
    rng = np.random.default_rng(B)
    x0 = np.array([a.x0 for a in cfg.agents])[None] + rng.uniform(-0.5, 0.5, (B, 5, 2))
    exb = build(cfg, batch_x0=x0, seeds=list(range(B)))
    yb_state = exb.loop.split_state(exb.initial_state)
    split_b = SplitRK4(exb.loop, compile=True)
    carried_b = split_b.start(t, yb_state)
    split_b_step = lambda t, s, h: split_b._step(t, s, h, *carried_b)  # noqa: E731
    _, compile_s["aci batch"] = timed(lambda: split_b_step(t, yb_state, h_split))
    fns["aci batch"] = ten(split_b_step, yb_state, h_split)
    sb = model.from_framework({k: v.numpy() for k, v in exb.loop.layout.unpack(exb.initial_state).items()})
    n_batch = 10 if args.quick else 50
    fns["jax batch"], compile_s["jax batch"] = jax_steps(sb, "split_rk4", h_split, n_batch, True)
    fns["jax0 batch"], compile_s["jax0 batch"] = jax_steps(sb, "split_rk4", h_split, n_batch, True,
                                                           m=before)

    # many steps per compiled call (aci.multistep.MultiStep): one call integrates n_steps steps
    # in a compiled while_loop, no events (events=False), as between two events of a run
    for name, lp, y0, method, h in (("aci rk4 loop", loop, y, "rk4_fused", h_rk4),
                                    ("aci split loop", loop, y, "split_rk4", h_split),
                                    ("aci extrapolation loop", ex_ex.loop, y_ex, "rk4_fused", h_ex)):
        integ = Integrator(lp, method=method, step_size=h, compile=True, events=False)

        def many(integ=integ, h=h, y0=y0):
            with torch.no_grad():
                integ(y0, 0.0, n_steps * h)

        fns[name], compile_s[name] = many, timed(many)[1]

    # each function timed `repeats` times in turn; per function the median of its repeats
    # (the machine is shared: a median is steadier than the best under changing load)
    samples = {k: [] for k in fns}
    for _ in range(args.repeats):
        for k, v in interleaved(fns, min_time=args.min_time, repeats=1).items():
            samples[k].append(v)
    best = {k: float(np.median(v)) for k, v in samples.items()}
    per_step = {"numpy rk4": 1, "aci rk4": 10, "aci split": 10, "aci extrapolation": 10,
                "aci network": 10, "aci batch": 10 * B, "jax rk4": n_steps, "jax split": n_steps,
                "jax0 rk4": n_steps, "jax0 split": n_steps, "jax extrapolation": n_steps,
                "jax network": n_big, "jax0 network": n_big, "jax batch": n_batch * B,
                "jax0 batch": n_batch * B, "aci rk4 loop": n_steps, "aci split loop": n_steps,
                "aci extrapolation loop": n_steps}
    us = {k: best[k] * 1e6 / per_step[k] for k in per_step}

    # the whole run: the config's duration at its step, with its startup layer and gain resets
    s_cfg = cfg.solver
    duration = 1.0 if args.quick else s_cfg.duration
    fresh = jax_baseline.JaxACI.from_config(cfg)  # a new instance: its own, first compile

    def jax_run(m):
        out = m.run(s1, duration, h_split, startup_duration=s_cfg.startup_duration,
                    startup_substeps=s_cfg.startup_substeps)
        return jax.block_until_ready(out)[0]

    _, jax_first = timed(lambda: jax_run(fresh))
    final_jax, jax_wall = timed(lambda: jax_run(fresh))
    ex_run = build(cfg)
    integrator = Integrator(ex_run.loop, method=s_cfg.method, step_size=h_split, compile=True)
    _, aci_compile = timed(lambda: integrator(ex_run.initial_state, 0.0, s_cfg.record_every))
    result, aci_wall = timed(lambda: run_simulation(
        ex_run.loop, ex_run.initial_state, duration=duration, record_every=s_cfg.record_every,
        chunk=s_cfg.chunk, divergence_bound=s_cfg.divergence_bound, integrator=integrator,
        startup_duration=s_cfg.startup_duration, startup_substeps=s_cfg.startup_substeps))
    x_aci = ex_run.loop.layout.unpack(result.states[-1])["x"][0].numpy()
    x_gap = float(np.abs(np.asarray(final_jax["x"]) - x_aci).max())

    r = lambda a, b: fmt(a / b)  # noqa: E731

    def row(label, unit, numpy, aci, jax_key, before=None):
        now = us[jax_key] if isinstance(jax_key, str) else jax_key
        was = us[before] if isinstance(before, str) else before
        return [label, unit, fmt(numpy), fmt(aci), fmt(was), fmt(now),
                r(was, now) if was is not None else "-", r(aci, now), r(numpy, now) if numpy else "-"]

    rows = [row(f"RK4 step (3/8 rule), one scenario, dt = {h_rk4:g}", "us", us["numpy rk4"],
                us["aci rk4"], "jax rk4", "jax0 rk4"),
            row(f"RK4 step, one scenario, {n_steps} steps per compiled call (while_loop)", "us", None,
                us["aci rk4 loop"], "jax rk4", "jax0 rk4"),
            row(f"split step, one scenario, dt = {h_split:g}", "us", None, us["aci split"],
                "jax split", "jax0 split"),
            row(f"split step, one scenario, {n_steps} steps per compiled call (while_loop)", "us", None,
                us["aci split loop"], "jax split", "jax0 split"),
            row(f"`five_agents_extrapolation.yaml` step (rk4_fused, dt = {h_ex:g}), one call per step",
                "us", None, us["aci extrapolation"], "jax extrapolation"),
            row(f"`five_agents_extrapolation.yaml` step, {n_steps} steps per compiled call", "us", None,
                us["aci extrapolation loop"], "jax extrapolation"),
            row(f"split step, {NETWORK_AGENTS} agents (section 3's graph, dt = {SPLIT_STEP:g}), one call per step",
                "us", None, us["aci network"], "jax network", "jax0 network"),
            row(f"whole run, {duration:g} s at {h_split:g} (startup layer, resets), compile excluded",
                "s", None, aci_wall, jax_wall),
            row(f"whole run, {duration:g} s, compile included", "s", None, aci_wall + aci_compile, jax_first),
            row(f"split step, batch of B = {B}, per scenario-step", "us", None, us["aci batch"],
                "jax batch", "jax0 batch")]
    rep.table(["quantity", "unit", "NumPy loop", "aci compiled", "JAX before (`EinsumJaxACI`)",
               "JAX (`JaxACI`)", "JAX before / now", "aci / JAX", "NumPy / JAX"], rows)
    rep.add(f"Compile: JAX {compile_s['jax rk4']:.1f} s (RK4 scan), {compile_s['jax split']:.1f} s "
            f"(split scan), {compile_s['jax extrapolation']:.1f} s (extrapolation), "
            f"{compile_s['jax network']:.1f} s ({NETWORK_AGENTS} agents), {compile_s['jax batch']:.1f} s "
            f"(batch), {jax_first - jax_wall:.1f} s (whole run, two step sizes); aci "
            f"{compile_s['aci rk4']:.1f} s (RK4 step), {compile_s['aci split']:.1f} s (split step), "
            f"{compile_s['aci extrapolation']:.1f} s (extrapolation step), {compile_s['aci network']:.1f} s "
            f"({NETWORK_AGENTS} agents), {compile_s['aci batch']:.1f} s (batch), "
            f"{aci_compile:.1f} s (whole run), each at its first call in this process (a version that "
            f"an earlier section compiled is reused: then ~0). Per step: JAX's scan of {n_steps} steps "
            f"({NETWORK_AGENTS} agents: {n_big}, batch: {n_batch}) / steps; aci's compiled step, ten calls "
            "in steady state / 10 (the whole run adds the events between calls, records, divergence "
            f"checks, and its startup layer of {cfg.solver.startup_duration:g} s at "
            f"1/{cfg.solver.startup_substeps} of the step, through the same compiled loop in aci). "
            f"Each number is the median of {args.repeats} repeats taken in turn. The two whole "
            f"runs end {x_gap:.1e} apart in x (max |x| {np.abs(x_aci).max():.2f}).", "")
    for key, label in (("rk4", "RK4 step"), ("split", "split step"), ("network", f"{NETWORK_AGENTS}-agent split step")):
        rep.target(f"JAX baseline >= 2x faster than its first version ({label})",
                   f"{us['jax0 ' + key] / us['jax ' + key]:.2f}x", us["jax0 " + key] >= 2 * us["jax " + key])
    for key, label in (("rk4 loop", "RK4 step"), ("split loop", "split step"),
                       ("extrapolation loop", "extrapolation config's step")):
        ref = "jax " + key.split()[0]
        rep.target(f"aci's compiled {label}, many per call, within 3x of JAX's",
                   f"{us['aci ' + key] / us[ref]:.2f}x", us["aci " + key] <= 3 * us[ref])
    rep.target(f"aci's compiled {NETWORK_AGENTS}-agent split step within 3x of JAX's",
               f"{us['aci network'] / us['jax network']:.2f}x", us["aci network"] <= 3 * us["jax network"])
    rep.target("(for the record) aci's compiled split step vs JAX's, one scenario, one call per step",
               f"aci {us['aci split'] / us['jax split']:.1f}x slower",
               us["aci split"] <= us["jax split"])
    rep.target(f"(for the record) aci vs JAX per scenario-step, B = {B}",
               f"aci {us['aci batch'] / us['jax batch']:.1f}x slower", us["aci batch"] <= us["jax batch"])


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="reduced version: short horizons, N = 5, 50, B = 1, 16, an eager "
                        "agreement check over 0.01 s, no equal-step rows")
    p.add_argument("--no-compile", dest="compile", action="store_false",
                   help="eager rows only (no torch.compile)")
    p.add_argument("--horizon", type=float, help="simulated seconds of section 2 (default 0.25)")
    p.add_argument("--check-horizon", type=float, help="seconds of the agreement check (1.0)")
    p.add_argument("--agents", help="comma-separated N of section 3 (5,50,200,1000)")
    p.add_argument("--batches", help="comma-separated B of section 4 (1,16,256,1024)")
    p.add_argument("--sections", default="0,1,2,3,4,5", help="which sections to run")
    p.add_argument("--device", default="cpu", help="torch device (cpu or cuda)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results.md"),
                   help="markdown file to write ('-' for none)")
    args = p.parse_args(argv)
    quick = args.quick
    args.horizon = args.horizon or (0.05 if quick else 0.25)
    args.check_horizon = args.check_horizon or (0.01 if quick else 1.0)
    args.agents = [int(a) for a in (args.agents or ("5,50" if quick else "5,50,200,1000")).split(",")]
    args.batches = [int(b) for b in (args.batches or ("1,16" if quick else "1,16,256,1024")).split(",")]
    args.sections = {int(s) for s in args.sections.split(",")}
    args.min_time = 0.2 if quick else 0.3
    args.repeats = 3 if quick else 5
    return args


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    # Many compiled versions (every N and B) of the same two functions in one process; never
    # fall back to eager silently when there are more than dynamo's default eight.
    torch._dynamo.config.recompile_limit = 64
    torch._dynamo.config.fail_on_recompile_limit_hit = True
    rep = Report()
    command = "python -m benchmarks.run " + " ".join(argv if argv is not None else sys.argv[1:])
    load = os.getloadavg()
    rep.add("# aci benchmarks", "",
            f"`{command.strip()}` on {datetime.datetime.now():%Y-%m-%d %H:%M}: "
            f"{platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} "
            f"thread), NumPy {np.__version__}, float64, device {args.device}. Load average at the "
            f"start {load[0]:.2f}: other jobs were running on this machine, so absolute times are "
            "inflated; ratios compare numbers measured in this run.", "")
    start = time.perf_counter()
    state: dict = {}
    with torch.no_grad():  # compile and time in the same grad mode, the one runs use
        if 0 in args.sections:
            section_check(rep, args)
        if 1 in args.sections:
            section_rhs(rep, args, state)
        if 2 in args.sections:
            section_run(rep, args, state)
        if 3 in args.sections:
            section_agents(rep, args)
        if 4 in args.sections:
            section_batch(rep, args)
        if 5 in args.sections:
            section_jax(rep, args)
    if rep.targets:
        rep.add("## Targets", "")
        rep.table(["target", "measured", "met"], rep.targets)
    load = os.getloadavg()
    rep.add(f"Total wall time {time.perf_counter() - start:.0f} s; load average at the end "
            f"{load[0]:.2f}.")
    if args.out != "-":
        Path(args.out).write_text("\n".join(rep.lines) + "\n")
        print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
