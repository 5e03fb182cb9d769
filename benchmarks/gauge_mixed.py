"""The gauge's paths for a network where some agents' policies are not linear in ``x``.

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m benchmarks.gauge_mixed RUN_DIR [--horizon 0.5]
        [--paths terms,mixed,mixed_compiled]

One best-response evaluation of the gauge (the rollout of the batch of N (scenario 0, agent i)
pairs over ``--horizon`` seconds at the default RK4 step and piece width, and the gradient of
``sum_i J_i`` with respect to the corrections) by each path of :class:`aci.shooting.FrozenNetwork`:

- ``terms``: every agent through ``ClosedLoop.policy_terms`` at every stage, eager (the gauge's
  path for such networks before the mixed one);
- ``mixed``: ``G x`` for the linear agents (if any), the closed-form weighted-basis gradient for
  the others, eager;
- ``mixed_compiled``: the same, each piece ``torch.compile``d (the gauge's default), timed on its
  second call (the first compiles).

Prints wall and CPU time per path and the largest differences of ``J`` and of the gradient from
the first path's. The machine is shared: compare CPU times.
"""

from __future__ import annotations

import argparse
import time

import torch

from aci.compiling import compiled
from aci.gauge import load_run
from aci.shooting import FrozenNetwork, Shooter, ShootingGrid, upstream_closure

PATHS = ("terms", "mixed", "mixed_compiled")


def evaluation(shooter, x0, agents):
    """``J`` (B, N) and ``d sum_b J[b, agent_b] / d v``, with wall and CPU seconds."""
    v = torch.zeros(x0.shape[0], shooter.grid.n_pieces, shooter.frozen.n_inputs, dtype=x0.dtype,
                    requires_grad=True)
    wall, cpu = time.perf_counter(), time.process_time()
    J, _, _ = shooter.rollout(x0, v)
    J[torch.arange(len(agents)), agents].sum().backward()
    return J.detach(), v.grad, time.perf_counter() - wall, time.process_time() - cpu


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--horizon", type=float, default=0.5)
    p.add_argument("--paths", default=",".join(PATHS))
    args = p.parse_args(argv)
    run = load_run(args.run_dir)
    loop, N = run.loop, run.loop.n_agents
    active = torch.zeros(N, N, dtype=torch.float64)
    for i in range(N):
        active[i, upstream_closure(loop.graph, i)] = 1.0
    agents = torch.arange(N)
    grid = ShootingGrid(args.horizon, 0.0025, args.horizon / 2, 0.005)
    x0 = run.x0[[0] * N] * active[..., None]
    results = {}
    for path in args.paths.split(","):
        if path not in PATHS:
            p.error(f"unknown path {path!r}; valid: {', '.join(PATHS)}")
        frozen = FrozenNetwork(loop, run.actor_weights, [0] * N, agents, active=active)
        if frozen.linear:
            p.error(f"{args.run_dir}: every agent's policy is linear in x; this benchmark needs a "
                    f"network with at least one nonlinear agent")
        frozen.mixed = path != "terms"
        shooter = Shooter(frozen, grid)
        if path == "mixed_compiled":
            shooter.piece = compiled(shooter.piece)
            *_, wall, cpu = evaluation(shooter, x0, agents)
            print(f"{path}: first call (compiles) {wall:.2f} s wall, {cpu:.2f} s CPU", flush=True)
        J, grad, wall, cpu = evaluation(shooter, x0, agents)
        results[path] = (J, grad)
        print(f"{path}: {grid.n_total_pieces} pieces, {wall:.2f} s wall, {cpu:.2f} s CPU "
              f"({1e3 * cpu / grid.n_total_pieces:.2f} ms CPU a piece)", flush=True)
    J0, g0 = next(iter(results.values()))
    for path, (J, grad) in results.items():
        print(f"{path}: max |J - J_first| / max |J| = {float((J - J0).abs().max() / J0.abs().max()):.1e}, "
              f"max |grad - grad_first| / max |grad| = {float((grad - g0).abs().max() / g0.abs().max()):.1e}")


if __name__ == "__main__":
    main()
