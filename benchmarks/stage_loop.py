"""What a smaller loop body buys: the split step's four evaluations as one traced evaluation.

Inductor's compile of the multi-step loop grows with the body's graph, and the split step's body
holds four evaluations of the closed loop's non-stiff part (~380 ATen operations each) and two
exact critic flows. This builds, each in a fresh process on an inductor cache that holds none of
them (the precompiled headers aside), three :class:`aci.multistep.MultiStep` loops of the default
config:

- ``stage``: one Runge-Kutta stage per iteration (advance, one evaluation): the smallest body;
- ``split step``: the split step as the solver runs it (:meth:`aci.split.SplitRK4.step`);
- ``staged split step``: the same step with its four evaluations as an inner ``while_loop``
  over one evaluation traced once (:func:`staged_split_step`): iteration ``s`` = 0, 1, 2 is RK4's
  stage ``k2``, ``k3``, ``k4``, iteration 3 the evaluation at the new state that the next step
  starts from.

It reports each loop's first call (traces and compile) and its cost per iteration, then, in a
fourth process that loads both split loops from the cache, their cost per step interleaved
(best and median of 10 calls of 1,000 steps) and whether 40 steps of each end in the same
state bit for bit.

    OMP_NUM_THREADS=1 python -m benchmarks.stage_loop

docs/results/performance.md#cold-start quotes a run.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

VARIANTS = ("stage", "split step", "staged split step")


def staged_split_step(loop, example):
    """``step(t, h, carry)`` for :class:`~aci.multistep.MultiStep`, ``carry = (state, rate, aux)``
    as :meth:`~aci.split.SplitRK4.step` takes it, with the step's four evaluations as one
    inner ``while_loop`` over a graph of one evaluation.

    The evaluation is traced here (``make_fx``, real tensors: ``example`` is a carry of the
    right shapes): forward-mode AD does not run inside a ``while_loop`` body, so the body is
    the traced graph, in which it is plain arithmetic, and the problem's tensors it read are
    passed to the inner loop as inputs. Stage weights and points are selected with ``where``
    in the order the fused step adds them, so the two agree bit for bit.
    """
    import torch
    from torch._higher_order_ops.while_loop import while_loop_op
    from torch.fx.experimental.proxy_tensor import make_fx

    from aci.closed_loop import StiffData
    from aci.multistep import _lift_constants, drop_identity_views, merge_common_subexpressions

    def stage(s, k, acc, rest, critic, t, h):
        c = torch.where(s < 2, 0.5, 1.0).to(h.dtype)
        point = torch.where(s < 3, rest + (c * h) * k, rest + (h / 6.0) * acc)
        k_next, data = loop.nonstiff(t + c * h, (point, critic))
        w = torch.where(s < 2, 2.0, 1.0).to(k.dtype)
        acc = torch.where(s < 3, acc + w * k_next, acc)
        return s + 1, k_next, acc, data.regressor, data.instantaneous_cost

    (rest0, critic0), rate0, _ = example
    scalar = torch.zeros((), dtype=torch.float64)
    with torch.no_grad():
        graph = make_fx(stage)(torch.zeros((), dtype=torch.int64), rate0.clone(), rate0.clone(),
                               rest0, critic0, scalar, scalar.clone())
    graph.graph.eliminate_dead_code()
    constants = _lift_constants(graph)
    # cleaned as MultiStep cleans the step it traces (it sees this graph only as a subgraph)
    drop_identity_views(graph.graph)
    merge_common_subexpressions(graph.graph)
    graph.recompile()

    def body(s, k, acc, omega, r, rest, critic, t, h, *consts):
        out = graph(s, k, acc, rest, critic, t, h, *consts)
        return tuple(x.clone(memory_format=torch.contiguous_format) for x in out)

    def step(t, h, carry):
        state, rate, aux = carry
        rest, critic = loop.stiff(state, aux, 0.5 * h)
        k1 = loop.refresh(rate, aux, (rest, critic))
        first = torch.zeros((), dtype=torch.int64, device=k1.device)
        _, rate, acc, omega, r = while_loop_op(
            lambda s, *_: s < 4, body, (first, k1, k1.clone(), aux.regressor,
                                        aux.instantaneous_cost),
            (rest, critic, t, h, *constants))
        aux = StiffData(omega, r, None, None)
        return loop.stiff((rest + (h / 6.0) * acc, critic), aux, 0.5 * h), rate, aux

    return step


def _problem():
    import torch

    from aci.config import load_config
    from aci.experiment import build
    from aci.solver import Integrator
    from benchmarks.multistep import carry_at_start

    torch.set_num_threads(1)
    cfg = load_config("configs/five_agents.yaml")
    ex = build(cfg)
    loop, h = ex.loop, cfg.solver.step_size
    if loop.actor.has_extra_term:
        raise SystemExit("the staged step carries omega and r only: the default config's actor")
    integ = Integrator(loop, method="split_rk4", step_size=h)  # eager: its stepper and carry
    return loop, integ._stepper, carry_at_start(integ, ex.initial_state), h


def _body(which, loop, split, carry):
    if which == "stage":
        def stage(t, h, carry):
            rest, rate, _ = carry
            moved = loop.advance(rest, rate, h)
            return (moved, *loop.nonstiff(t, moved))
        return stage
    if which == "split step":
        return lambda t, h, carry: split.step(t, carry[0], h, carry[1], carry[2])
    return staged_split_step(loop, carry)


def measure(which: str) -> None:
    import torch

    from aci.multistep import MultiStep

    loop, split, carry, h = _problem()
    with torch.no_grad():
        t0 = time.perf_counter()
        loop_fn = MultiStep(_body(which, loop, split, carry))
        loop_fn(0, 20, h, carry)
        first = time.perf_counter() - t0
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            loop_fn(0, 2000, h, carry)
            best = min(best, time.perf_counter() - t0)
    print(f"| {which} | {first:.1f} | {best / 2000 * 1e6:.1f} |", flush=True)


def split_loops():
    """The default config's split step and staged split step as :class:`~aci.multistep.MultiStep`
    loops, their carry at the start and the step size."""
    from aci.multistep import MultiStep

    loop, split, carry, h = _problem()
    return {w: MultiStep(_body(w, loop, split, carry)) for w in VARIANTS[1:]}, carry, h


def equal_after(loops: dict, carry, h: float, n_steps: int = 40) -> bool:
    """Whether the loops end ``n_steps`` steps from ``carry`` in the same state, bit for bit."""
    import torch
    import torch.utils._pytree as pytree

    with torch.no_grad():
        a, b = ([x for x in pytree.tree_leaves(f(0, n_steps, h, carry)) if x is not None]
                for f in loops.values())
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def compare() -> None:
    import torch

    loops, carry, h = split_loops()
    times = {w: [] for w in loops}
    same = equal_after(loops, carry, h)
    with torch.no_grad():
        for _ in range(10):
            for w, f in loops.items():
                t0 = time.perf_counter()
                f(0, 1000, h, carry)
                times[w].append((time.perf_counter() - t0) / 1000 * 1e6)
    print("\n| loop (cache loaded) | us per step, best | median |\n| --- | --- | --- |")
    for w, ts in times.items():
        print(f"| {w} | {min(ts):.1f} | {statistics.median(ts):.1f} |")
    print(f"\n40 steps, staged vs split step: {'equal bit for bit' if same else 'DIFFERENT'}")
    if not same:
        raise SystemExit(1)


def main() -> int:
    if len(sys.argv) > 1:
        compare() if sys.argv[1] == "compare" else measure(sys.argv[1])
        return 0
    print("| loop body | first call s (traces, compile; not in the cache) | us per iteration |\n"
          "| --- | --- | --- |", flush=True)
    with tempfile.TemporaryDirectory(prefix="aci-stage-") as cache:
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache)
        for which in (*VARIANTS, "compare"):
            subprocess.run([sys.executable, "-m", "benchmarks.stage_loop", which], env=env,
                           check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
