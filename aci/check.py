"""Check a config before running it: ``python -m aci.check CONFIG [--set a.b=value ...]``.

Prints, per agent, the neighbourhood ``{i} | N_i`` (or the critic support) and the two-hop set,
the basis and its size ``M_i``, the weight layout (which weight multiplies which monomial, with
the initial critic and actor weights), and, for ``initial_weights: lqr``, the LQR problem
solved. Then the eigenvalues of the closed loop linearised at the origin under the initial
policies (no probe, no learning): a linearised test, so "locally admissible" at best, and
warnings (a probe that outlasts the run, a fitted LQR value that fits badly, too few
extrapolation points for the features, ...).

Exit status: 0 the start is locally admissible; 1 it is not (an eigenvalue with a non-negative
real part); 2 the config is invalid (one error per line, no traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import Counter

import numpy as np
import torch

from .admissible import agent_initial_weights
from .config import (
    ConfigError,
    ExperimentConfig,
    agent_dynamics,
    format_config_error,
    load_config,
    probe_amplitudes,
)
from .experiment import build
from .graph import Graph

ADMISSIBLE_MARGIN = 0.0
"""A start is locally admissible when every eigenvalue's real part is below this."""
FIT_WARNING = 0.05
"""Warn when a fitted LQR value's relative RMS error exceeds this."""


def _agent(p: int, hood, n: int) -> str:
    """The flattened-E index ``p`` as ``e<agent>_<component>`` (agent numbers from 1)."""
    return f"e{hood[p // n] + 1}_{p % n + 1}"


def weight_names(basis_cfg, hood, n: int, size: int) -> list[str]:
    """What weight ``k`` of agent i's basis multiplies: a monomial ``e3_1 e1_2`` (agent 3's
    error, component 1, ...) for quadratic and polynomial bases, else ``feature k``."""
    from .basis import PolynomialBasis, QuadraticBasis

    K = len(hood)
    if basis_cfg.kind == "quadratic":
        tuples = QuadraticBasis.monomials(K, n, basis_cfg.cross_terms)
    elif basis_cfg.kind == "polynomial":
        tuples = [t for ts in PolynomialBasis.monomials(K, n, basis_cfg.degree,
                                                        basis_cfg.cross_terms).values() for t in ts]
    else:
        return [f"feature {k + 1}" for k in range(size)]
    names = []
    for t in tuples:
        counts = Counter(t)
        names.append(" ".join(_agent(p, hood, n) + (f"^{c}" if c > 1 else "")
                              for p, c in sorted(counts.items())))
    return names


def linearised_eigenvalues(cfg: ExperimentConfig) -> np.ndarray:
    """Eigenvalues of ``d x' / d x`` at ``x = 0`` for the initial policies, no probe.

    ``x' = f(x) + g(x) u(x)``, with ``u`` the actor's policy at its initial weights: the true
    plant under the initial policy (the identifier does not enter ``x'``).
    """
    quiet = dataclasses.replace(cfg, probe=dataclasses.replace(cfg.probe, amplitude=0.0),
                                scenarios=dataclasses.replace(cfg.scenarios, count=1),
                                device="cpu", dtype="float64")
    ex = build(quiet)
    loop, y0 = ex.loop, ex.initial_state
    sl = loop.layout.slices["x"]
    N, n = loop.n_agents, loop.n_states

    def xdot(x):
        y = y0.clone()
        y[:, sl] = x
        return loop(torch.tensor(0.0, dtype=y.dtype), y)[:, sl]

    J = torch.autograd.functional.jacobian(xdot, torch.zeros(1, N * n, dtype=torch.float64))
    return np.linalg.eigvals(J[0, :, 0, :].numpy())


def warnings_of(cfg: ExperimentConfig, graph: Graph, fit_errors: dict,
                basis_sizes: list[int] | None = None) -> list[str]:
    """Things that are valid but probably not what the user wants; ``basis_sizes``: ``M_i``."""
    out = []
    s, p = cfg.solver, cfg.probe
    amplitudes = probe_amplitudes(p.amplitude, graph.n_agents)
    if (amplitudes > 0).any() and p.off_after >= s.duration:
        out.append(f"the probe stays on for the whole run (probe.off_after = {p.off_after:g} s >= "
                   f"solver.duration = {s.duration:g} s): the final state and weights carry the "
                   f"probe's excitation; end it before the run does")
    if (amplitudes > 0).any() and p.decay > 0 and p.decay * min(p.off_after, s.duration) > 20:
        out.append(f"the probe's decay (rate {p.decay:g} /s) makes it negligible long before "
                   f"off_after = {p.off_after:g} s")
    if all(a == 0 for a in amplitudes):
        out.append("probe.amplitude is 0: the critic learns only from the transient (no persistent "
                   "excitation)")
    for i, agent in enumerate(cfg.agents):
        if np.allclose(agent.x0, 0.0):
            out.append(f"agent {i + 1}: x0 = 0 is already at the leader; nothing to learn from its "
                       f"own transient")
    ex = cfg.extrapolation
    if ex.enabled and basis_sizes and ex.n_points <= max(basis_sizes):
        i = int(np.argmax(basis_sizes))
        out.append(f"extrapolation.n_points = {ex.n_points} does not exceed agent {i + 1}'s "
                   f"{basis_sizes[i]} critic features: the evaluation at the points needs more points "
                   f"than features (docs/method.md#critic-support); use more than {max(basis_sizes)}")
    for (i, part), err in fit_errors.items():
        if err > FIT_WARNING:
            out.append(f"agent {i + 1}: the {part}'s basis fits the LQR value with a relative RMS "
                       f"error of {err:.2g} (> {FIT_WARNING}); the start may not be the LQR policy")
    from .experiment import compile_choice

    chosen, reason = compile_choice(cfg)
    if s.compile is False and "would pay" in reason:
        out.append(f"solver.compile is false: {reason}")
    return out


def report(cfg: ExperimentConfig, out=None) -> bool:
    """Print the check of ``cfg`` (to ``out``, default stdout); returns whether the start is
    locally admissible."""
    out = sys.stdout if out is None else out
    graph = Graph.from_config(cfg)
    models = agent_dynamics(cfg)
    write = lambda text="": print(text, file=out)  # noqa: E731
    write(f"config {cfg.name!r}: {graph.n_agents} agents")
    fit_errors, used_lqr, basis_sizes = {}, False, []
    for i, agent in enumerate(cfg.agents):
        hood = graph.support(i)
        n = len(agent.x0)
        critic = agent_initial_weights(cfg, graph, i, "critic")
        actor = agent_initial_weights(cfg, graph, i, "actor")
        names = weight_names(agent.basis, hood, n, len(critic.weights))
        basis_sizes.append(len(critic.weights))
        pinned = f", pinned (a_{i + 1}0 = {graph.pinning[i]:g})" if graph.pinning[i] > 0 else ""
        write()
        write(f"agent {i + 1}: model {models[i].kind}{pinned}")
        spec = graph.support_specs[i]
        write(f"  in-neighbours N_{i + 1} = {[j + 1 for j in graph.in_neighbours(i)]}; "
              + ("neighbourhood " if spec == "neighbourhood" else f"support ({spec}) ")
              + f"{[j + 1 for j in hood]} (E_{i + 1} in this order); two-hop set "
              f"{[j + 1 for j in graph.two_hop(i)]}")
        cross = ""
        if agent.basis.kind in ("quadratic", "polynomial"):
            cross = ", cross terms" if agent.basis.cross_terms else ", no cross terms"
        write(f"  basis {agent.basis.kind}{cross}"
              f": M_{i + 1} = {len(names)}; initial weights critic: {critic.source}, actor: "
              f"{actor.source}")
        write(f"  {'k':>3}  {'monomial':<22} {'Wc(0)':>10} {'Wa(0)':>10}")
        for k, name in enumerate(names):
            write(f"  {k + 1:>3}  {name:<22} {critic.weights[k]:>10.4g} {actor.weights[k]:>10.4g}")
        for part, w in (("critic", critic), ("actor", actor)):
            if w.source == "lqr":
                used_lqr = True
                fit_errors[(i, part)] = w.fit_error
        solution = critic.lqr or actor.lqr
        if solution is not None:
            write(f"  lqr: e' = A e + (d + a_0) B u with A = {np.round(solution.A, 4).tolist()}, "
                  f"(d + a_0) B = {np.round(solution.B, 4).tolist()}; P = "
                  f"{np.round(solution.P, 4).tolist()}; own loop eigenvalues "
                  f"{_fmt(solution.closed_loop_eigenvalues)}")
    write()
    if used_lqr:
        write("initial weights from lqr: a deviation from the paper (whose weights start at 1). Each "
              "agent's LQR problem treats its neighbours as already at consensus; the coupled loop "
              "is tested below.")
    eig = linearised_eigenvalues(cfg)
    eig = eig[np.argsort(-eig.real)]
    worst = float(eig.real.max())
    admissible = worst < ADMISSIBLE_MARGIN
    write(f"linearised closed loop at the origin under the initial policies (no probe, no "
          f"learning): eigenvalues {_fmt(eig)}")
    write(f"largest real part {worst:+.4g}: "
          + ("locally admissible (a linearised test: it says nothing of large errors)"
             if admissible else "NOT admissible: the initial policies do not stabilise the "
             "linearised network (policy iteration assumes they do); change the initial weights "
             "(lqr, {own: [...]}), the pinning or the graph"))
    warnings = warnings_of(cfg, graph, fit_errors, basis_sizes)
    for w in warnings:
        write(f"warning: {w}")
    if not warnings:
        write("no warnings")
    return admissible


def _fmt(eig) -> str:
    return "[" + ", ".join(f"{z.real:+.4g}" + (f"{z.imag:+.4g}j" if abs(z.imag) > 1e-12 else "")
                           for z in eig) + "]"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aci.check", description=__doc__.splitlines()[0])
    p.add_argument("config", help="YAML experiment config")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, as for python -m aci.train (repeatable)")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as err:
        print(format_config_error(err, "aci.check"), file=sys.stderr)
        return 2
    return 0 if report(cfg) else 1


if __name__ == "__main__":
    sys.exit(main())
