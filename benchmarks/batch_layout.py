"""Would a scenario-innermost layout make compiled batches cheap on a CPU? One piece, measured.

Usage (from the repository root)::

    OMP_NUM_THREADS=1 python -m benchmarks.batch_layout [--batch 256]

aci keeps every tensor batch-first, ``(B, N, ...)``, so that models (dynamics, bases, the
identifier) are written for ``(..., n)`` rows. Compiled, the kernels then loop over inner axes of
2 to 21 entries, too short for vector units. This script times the identifier's right-hand side
(docs/method.md#identifier, a large piece of a five-agent evaluation) five ways, all compiled, at one
batch size, after checking that they agree to 1e-12 relative:

- aci's ``DynamicNeuralIdentifier.derivatives`` (batch-first, scalar C++ kernels: the solver's
  setting, :data:`aci.compiling.COMPILE_OPTIONS`);
- the same call with vector kernels (inductor's default ``cpp.simdlen``);
- the same equations by hand, batch-first (scalar and vector kernels): what is not the layout;
- the same equations by hand with the scenario axis last, ``(N, ..., B)``, vector
  kernels: what a scenario-innermost rewrite of every model would buy on this piece.

It prints a markdown table; the ratios come from one process, timings interleaved.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

import torch  # noqa: E402

from aci.compiling import COMPILE_OPTIONS  # noqa: E402
from aci.dynamics import PaperAgent  # noqa: E402
from aci.identifier import DynamicNeuralIdentifier  # noqa: E402

from .run import interleaved  # noqa: E402


def scenario_last(ident: DynamicNeuralIdentifier, x, xhat, W, V, v, xtilde0, u, u_applied, g):
    """``DynamicNeuralIdentifier.derivatives`` for the sigmoid, every tensor ``(N, ..., B)``.

    ``x`` (N, n, B), ``W`` (N, m+1, n, B), ``V`` (N, n, m, B), ``u`` (N, p, B), ``g`` (N, n, p, B).
    Returns ``Fhat`` and the rates of ``xhat``, ``W``, ``V``, ``v`` in the same layout.
    """
    m = V.shape[2]
    col = lambda p: p[:, None, None]  # noqa: E731  per-agent gain against (N, ., B)
    xtilde = x - xhat
    z = (V * xhat[:, :, None]).sum(1)  # Vf' xhat (N, m, B)
    a = torch.sigmoid(z)
    ds = a * (1 - a)  # s' without its zero bias row
    s = torch.cat([a, torch.ones_like(a[:, :1])], 1)  # (N, m+1, B)
    fhat = (W * s[:, :, None]).sum(1)  # Wf' s (N, n, B)
    mu = ident.k_f[:, None, None] * (xtilde - xtilde0) + v
    g_u = (g * u[:, None]).sum(2)
    g_u_applied = (g * u_applied[:, None]).sum(2)
    xhat_dot = fhat + g_u_applied + mu
    F_hat = fhat + g_u + mu
    v_dot = col(ident.k_f * ident.alpha_f + ident.gamma_f) * xtilde \
        + col(ident.beta_1f) * torch.sign(xtilde)
    Vx = (V * xhat_dot[:, :, None]).sum(1)  # Vf' xhat' (N, m, B)
    a1 = torch.cat([ds * Vx, torch.zeros_like(Vx[:, :1])], 1)  # s' Vf' xhat' (N, m+1, B)
    W_dot = col(ident.gamma_wf)[..., None] * a1[:, :, None] * xtilde[:, None]
    b = (W[:, :m] * xtilde[:, None]).sum(2) * ds  # xtilde' Wf' s' (N, m, B)
    V_dot = col(ident.gamma_vf)[..., None] * xhat_dot[:, :, None] * b[:, None]
    return F_hat, xhat_dot, W_dot, V_dot, v_dot


def batch_first(ident: DynamicNeuralIdentifier, x, xhat, W, V, v, xtilde0, u, u_applied, g):
    """:func:`scenario_last`'s arithmetic in aci's batch-first layout ``(B, N, ...)``.

    Where :func:`scenario_last` differs from ``DynamicNeuralIdentifier.derivatives`` other than
    in its layout (hand-written sums instead of matrix products, the sigmoid's derivative written
    out instead of forward-mode AD), this shows what that alone is worth.
    """
    m = V.shape[-1]
    col = lambda p: p[:, None]  # noqa: E731  per-agent gain against (B, N, .)
    xtilde = x - xhat
    z = (V * xhat[..., :, None]).sum(-2)  # (B, N, m)
    a = torch.sigmoid(z)
    ds = a * (1 - a)
    s = torch.cat([a, torch.ones_like(a[..., :1])], -1)
    fhat = (W * s[..., :, None]).sum(-2)  # (B, N, n)
    mu = col(ident.k_f) * (xtilde - xtilde0) + v
    g_u = (g * u[..., None, :]).sum(-1)
    g_u_applied = (g * u_applied[..., None, :]).sum(-1)
    xhat_dot = fhat + g_u_applied + mu
    F_hat = fhat + g_u + mu
    v_dot = col(ident.k_f * ident.alpha_f + ident.gamma_f) * xtilde \
        + col(ident.beta_1f) * torch.sign(xtilde)
    Vx = (V * xhat_dot[..., :, None]).sum(-2)  # (B, N, m)
    a1 = torch.cat([ds * Vx, torch.zeros_like(Vx[..., :1])], -1)
    W_dot = col(ident.gamma_wf)[..., None] * a1[..., :, None] * xtilde[..., None, :]
    b = (W[..., :m, :] * xtilde[..., None, :]).sum(-1) * ds  # (B, N, m)
    V_dot = col(ident.gamma_vf)[..., None] * xhat_dot[..., :, None] * b[..., None, :]
    return F_hat, xhat_dot, W_dot, V_dot, v_dot


def scenarios_last(t: torch.Tensor) -> torch.Tensor:
    """``(B, N, ...)`` -> ``(N, ..., B)``, contiguous."""
    return t.permute(*range(1, t.ndim), 0).contiguous()


def problem(batch: int, n_agents: int = 5, seed: int = 0):
    """aci's identifier for paper agents and the inputs of its right-hand side, batch-first."""
    dyn = PaperAgent()
    ident = DynamicNeuralIdentifier(dyn, n_agents)
    gen = torch.Generator().manual_seed(seed)
    shape = (batch, n_agents)
    x = torch.randn(*shape, 2, generator=gen)
    u = torch.randn(*shape, 1, generator=gen)
    state = ident.initial_state(x + 0.1 * torch.randn(*shape, 2, generator=gen), gen)
    inputs = [x, x - 0.05 * torch.randn(*shape, 2, generator=gen), state["identifier_W"],
              state["identifier_V"], torch.randn(*shape, 2, generator=gen),
              0.01 * torch.randn(*shape, 2, generator=gen), u,
              u + 0.1 * torch.randn(*shape, 1, generator=gen), dyn.input_gain(x)]
    return ident, inputs


def aci_derivatives(ident, x, xhat, W, V, v, xtilde0, u, u_applied, g):
    """``DynamicNeuralIdentifier.derivatives`` with :func:`scenario_last`'s arguments and outputs."""
    state = {"xhat": xhat, "identifier_W": W, "identifier_V": V, "rise_v": v, "xtilde0": xtilde0}
    F_hat, d = ident.derivatives(x, u, u_applied, state, g=g)
    return F_hat, d["xhat"], d["identifier_W"], d["identifier_V"], d["rise_v"]


def largest_difference(ident, inputs) -> float:
    """The largest relative difference of :func:`batch_first` and :func:`scenario_last` to aci's
    identifier, each output relative to its largest entry (``v'`` reaches ~1e4)."""
    reference = aci_derivatives(ident, *inputs)
    rel = lambda a, b: ((a - b).abs().max() / a.abs().max().clamp_min(1e-300)).item()  # noqa: E731
    last = scenario_last(ident, *[scenarios_last(t) for t in inputs])
    first = batch_first(ident, *inputs)
    return max(max(rel(scenarios_last(a), b) for a, b in zip(reference, last, strict=True)),
               max(rel(a, b) for a, b in zip(reference, first, strict=True)))


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.batch_layout",
                                description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--min-time", type=float, default=0.3)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    B, N = args.batch, 5
    ident, args_first = problem(B, N)
    args_last = [scenarios_last(t) for t in args_first]

    with torch.no_grad():
        diff = largest_difference(ident, args_first)
        assert diff < 1e-12, f"the hand-written equations differ from aci's by {diff:.3g} (relative)"
        vector_opts = dict(COMPILE_OPTIONS, **{"cpp.simdlen": None})
        # one lambda per compiled version: each is its own code object, with its own cache entry
        scalar = torch.compile(lambda: aci_derivatives(ident, *args_first), dynamic=False,
                               options=dict(COMPILE_OPTIONS))
        vector = torch.compile(lambda: aci_derivatives(ident, *args_first), dynamic=False,
                               options=vector_opts)
        inner = torch.compile(lambda: scenario_last(ident, *args_last), dynamic=False,
                              options=vector_opts)
        hand_scalar = torch.compile(lambda: batch_first(ident, *args_first), dynamic=False,
                                    options=dict(COMPILE_OPTIONS))
        hand_vector = torch.compile(lambda: batch_first(ident, *args_first), dynamic=False,
                                    options=vector_opts)
        fns = {"batch-first, scalar kernels (aci's setting)": scalar,
               "batch-first, vector kernels": vector,
               "batch-first, scalar kernels (hand-written)": hand_scalar,
               "batch-first, vector kernels (hand-written)": hand_vector,
               "scenario-innermost, vector kernels (hand-written)": inner}
        for fn in fns.values():
            fn()
        best = interleaved(fns, min_time=args.min_time, repeats=args.repeats)
    base = best["batch-first, scalar kernels (aci's setting)"]
    print(f"Identifier right-hand side, {N} agents, B = {B}, {torch.get_num_threads()} thread(s); "
          f"all agree to {diff:.1e} (relative).\n")
    print("| layout | us / evaluation | us / scenario | speed-up |")
    print("| --- | --- | --- | --- |")
    for name, t in best.items():
        print(f"| {name} | {t * 1e6:,.1f} | {t * 1e6 / B:.3f} | {base / t:.2f} |")


if __name__ == "__main__":
    main()
