"""Why the concurrent identifier's stack holds integral (ICL) entries: their data residual
against a finite-difference derivative's, on the single agent with the probe.

Runs configs/single_agent.yaml with ``identifier.kind=concurrent`` (RK4, step ``h``, windows of
0.1 s), recording every step, and reports, relative to the size of the data:

- ICL: ``|dint_j - Yint_j theta*| / |dint_j|`` over the stack's entries;
- finite differences of the recorded states at ``h`` (central; and forward, the causal one):
  ``|xdot_fd(t_k) - g(x_k) u_applied(t_k) - Y(x_k) theta*| / |xdot_fd(t_k)|`` over the run;
- the same central difference from records every 0.01 s (a logging rate).

    python experiments/icl_residual.py --duration 2 --step 1e-3
"""

from __future__ import annotations

import argparse

import torch

from aci.config import load_config
from aci.experiment import build
from aci.solver import run_simulation


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--step", type=float, default=1e-3)
    args = p.parse_args(argv)
    h = args.step
    cfg = load_config("configs/single_agent.yaml", [
        "identifier.kind=concurrent", f"solver.step_size={h}", f"solver.duration={args.duration}"])
    ex = build(cfg)
    loop = ex.loop
    res = run_simulation(loop, ex.initial_state, duration=args.duration, method="rk4",
                         step_size=h, record_every=h, chunk=args.duration)
    theta = loop.dynamics.true_parameters().to(res.states)
    parts = loop.layout.unpack(res.states[-1])
    count = int(parts["stack_count"][0, 0])
    Yint, dint = parts["stack_regressor"][0, 0, :count], parts["stack_data"][0, 0, :count]
    icl = ((dint - Yint @ theta).norm(dim=-1) / dint.norm(dim=-1)).max()
    print(f"ICL, {count} entries of 0.1 s: max relative residual {float(icl):.1e}")

    states = res.states[:, 0]  # (T, D)
    times = res.times
    ev = loop.evaluate(times, states)  # one time per row
    x = ev.parts["x"][:, 0]  # (T, n)
    g_u = (ev.input_gain @ ev.applied_input[..., None])[:, 0, :, 0]
    model = (loop.dynamics.regressor(x) @ theta[..., None])[..., 0]

    def residual(xdot, k):
        return float(((xdot - g_u[k] - model[k]).norm(dim=-1) / xdot.norm(dim=-1)).median()), \
            float(((xdot - g_u[k] - model[k]).norm(dim=-1) / xdot.norm(dim=-1)).max())

    k = torch.arange(1, len(times) - 1)
    central = (x[k + 1] - x[k - 1]) / (2 * h)
    forward = (x[k + 1] - x[k]) / h
    every = round(0.01 / h)
    kc = torch.arange(every, len(times) - every, every)
    coarse = (x[kc + every] - x[kc - every]) / (2 * every * h)
    for name, xdot, kk in (("central difference at h", central, k),
                           ("forward difference at h", forward, k),
                           ("central difference at 0.01 s", coarse, kc)):
        med, top = residual(xdot, kk)
        print(f"{name}: relative residual median {med:.1e}, max {top:.1e}")


if __name__ == "__main__":
    main()
