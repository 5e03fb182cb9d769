"""Check a config before running it: ``python -m aci.check CONFIG [--set a.b=value ...]``.

Prints, per agent, the neighbourhood ``{i} | N_i`` (or the critic support) and the two-hop set,
the basis and its size ``M_i``, the weight layout (which weight multiplies which monomial, with
the initial critic and actor weights), and, for ``initial_weights: lqr`` or ``cooperative``, the
Riccati problem solved (and the coupling gain c); for ``nash``, each value's support, its
projection residual onto the basis, and whether the projected start is admissible. Then the
eigenvalues of the closed loop linearised at the origin under the initial policies (no probe, no
learning): a linearised test, so "locally admissible" at best, and warnings (a probe that outlasts
the run, a fitted LQR value that fits badly, too few extrapolation points for the features, ...).

Exit status: 0 the start is locally admissible; 1 it is not (an eigenvalue with a non-negative
real part); 2 the config is invalid (one error per line, no traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections import Counter

import numpy as np
import torch

from .config import (
    ConfigError,
    ExperimentConfig,
    agent_dynamics,
    apply_overrides,
    format_config_error,
    from_dict,
    load_raw,
    probe_amplitudes,
)
from .experiment import build
from .graph import Graph
from .solver import method_class
from .validate import plan_of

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
    """Eigenvalues of ``d x' / d x`` at ``x = 0`` for the initial policies, no probe
    (:func:`linearised_jacobian`)."""
    return np.linalg.eigvals(linearised_jacobian(cfg))


def linearised_jacobian(cfg: ExperimentConfig) -> np.ndarray:
    """``d x' / d x`` (N n, N n) at ``x = 0`` for the initial policies, no probe.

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
    return J[0, :, 0, :].numpy()


def warnings_of(cfg: ExperimentConfig, graph: Graph, fit_errors: dict,
                basis_sizes: list[int] | None = None, start_eigenvalues=None) -> list[str]:
    """Things that are valid but probably not what the user wants; ``basis_sizes``: ``M_i``;
    ``start_eigenvalues``: complex (N n,), the linearised loop's at the start
    (:func:`linearised_eigenvalues`)."""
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
    if all(a == 0 for a in amplitudes) and not cfg.extrapolation.enabled:
        # with extrapolation the points, not a probe, excite the critics (docs/method.md#extrapolation)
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
    out += stiffness_warnings(cfg)
    if start_eigenvalues is not None:
        out += start_step_warnings(cfg, start_eigenvalues)
    from .experiment import compile_choice

    chosen, reason = compile_choice(cfg)
    if s.compile is False and "would pay" in reason:
        out.append(f"solver.compile is false: {reason}")
    return out


def critic_rates(cfg: ExperimentConfig) -> list[float]:
    """Per agent, the fastest rate (1/s) the critic's flow can reach: ``eta_c / nu``
    (docs/method.md#numerics: ``Wc' = -eta_c gamma omega delta / (1 + nu omega' gamma omega)``
    is linear in ``Wc`` with rate ``eta_c s / (1 + nu s) < eta_c / nu`` along omega, ``s =
    omega' gamma omega``), plus ``eta_c2 / nu`` for the points' term of extrapolation's
    ``flow`` update (docs/method.md#extrapolation). 0 where the critic does not flow
    (extrapolation's ``evaluation`` update sets it by least squares at the points)."""
    e = cfg.extrapolation
    if e.enabled and e.update == "evaluation":
        return [0.0] * len(cfg.agents)
    flow = e.enabled and e.update == "flow"
    return [(a.critic.eta_c + (a.critic.eta_c2 if flow else 0.0)) / a.critic.nu
            if a.critic.nu > 0 else math.inf for a in cfg.agents]


def stiffness_warnings(cfg: ExperimentConfig) -> list[str]:
    """A warning per agent whose critic's fastest rate ``lambda`` (:func:`critic_rates`) puts
    ``h lambda`` outside the explicit method's stability interval (its class's
    :attr:`aci.solvers.Method.stability_interval`; ``split_rk4`` integrates the critic exactly
    and has none): the run then diverges or gives step-size artefacts once ``omega' gamma omega >> 1/nu``."""
    s = cfg.solver
    bound = method_class(s.method).stability_interval
    if bound is None:
        return []
    e = cfg.extrapolation
    flow = e.enabled and e.update == "flow"
    name = "(eta_c + eta_c2) / nu" if flow else "eta_c / nu"
    out = []
    for i, rate in enumerate(critic_rates(cfg)):
        if rate * s.step_size > bound:
            out.append(f"agent {i + 1}: the critic's rate can reach {name} = {rate:.4g} /s "
                       f"(docs/results/stiffness.md); at solver.step_size = {s.step_size:g} s, "
                       f"h lambda = {rate * s.step_size:.3g} lies outside {s.method}'s stability "
                       f"interval ({bound:g}): the run may diverge. Use solver.step_size <= "
                       f"{bound / rate:.3g}" + ("" if flow else " or solver.method = split_rk4"))
    return out


def _known_polynomial(stages) -> None:
    """Refuses a stage count whose stability polynomial is not ``sum_{k <= s} z^k / k!``."""
    if stages not in (1, 2, 3, 4):
        raise ValueError(f"the stability polynomial sum z^k / k! is that of s-stage methods of order s "
                         f"for s = 1..4 only, got stages = {stages!r}")


def amplification(stages: int, z) -> np.ndarray:
    """``|R(z)|``, ``R(z) = sum_{k <= stages} z^k / k!``: the factor by which an explicit
    ``stages``-stage method of order ``stages`` (``stages <= 4``) multiplies a linear mode of
    eigenvalue ``lambda`` at each step, ``z = h lambda`` (:attr:`aci.solvers.Method.state_stages`)."""
    _known_polynomial(stages)
    z = np.asarray(z, dtype=complex)
    term, total = np.ones_like(z), np.ones_like(z)
    for k in range(1, stages + 1):
        term = term * z / k
        total = total + term
    return np.abs(total)


def largest_stable_step(stages: int, eigenvalues) -> float:
    """The largest step ``h`` with ``|R(h lambda)| <= 1`` (:func:`amplification`) for every
    ``lambda`` of ``eigenvalues`` with a negative real part (``inf`` when there is none).

    Per eigenvalue, the first ``h`` along the ray ``h lambda`` where the amplification exceeds 1,
    found on a grid of 1/1000 of ``3 / |lambda|`` (the stability regions of these methods lie in
    ``|z| < 3``) and refined by bisection to 1e-12 relative."""
    _known_polynomial(stages)
    best = math.inf
    for lam in np.asarray(eigenvalues, dtype=complex):
        if not lam.real < 0:
            continue
        grid = np.linspace(0.0, 3.0 / abs(lam), 1001)[1:]
        bad = np.flatnonzero(amplification(stages, grid * lam) > 1.0)
        if bad.size == 0:
            continue
        lo = grid[bad[0] - 1] if bad[0] > 0 else 0.0
        hi = grid[bad[0]]
        while hi - lo > 1e-12 * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if amplification(stages, mid * lam) <= 1.0 else (lo, mid)
        best = min(best, lo)
    return best


def start_step_warnings(cfg: ExperimentConfig, eigenvalues) -> list[str]:
    """A warning where ``solver.step_size`` puts a mode of the start's linearised loop
    (``eigenvalues``, :func:`linearised_eigenvalues`) outside the method's stability region: the
    states then grow from the first steps, however admissible the start. A large coupling gain
    (the cooperative start on a graph with a small ``min Re lambda(L + G)``) makes such modes."""
    s = cfg.solver
    stages = method_class(s.method).state_stages
    eig = np.asarray(eigenvalues, dtype=complex)
    # the stable modes only: a growing mode is the admissibility test's to report, and it must
    # not hide a stable mode the step destabilises (nor must a NaN)
    eig = eig[np.isfinite(eig) & (eig.real < 0)]
    if stages is None or eig.size == 0:
        return []
    amp = amplification(stages, s.step_size * eig)
    worst = int(np.argmax(amp))
    if not amp[worst] > 1.0 + 1e-9:  # rounding, not growth, within 1e-9 of a unit factor
        return []
    h_max = _round_down(largest_stable_step(stages, eig))
    lam = eig[worst]
    n_steps = max(1, round(s.duration / s.step_size))
    growth = n_steps * math.log10(amp[worst])
    return [f"the start's linearised loop has a mode lambda = {lam.real:.4g}{lam.imag:+.4g}j "
            f"(|lambda| = {abs(lam):.4g} /s): at solver.step_size = {s.step_size:g} s, {s.method} "
            f"multiplies it by |R(h lambda)| = {amp[worst]:.6g} at every step, a factor of "
            f"10^{growth:.3g} over the run's {n_steps} steps, however admissible the start. Every "
            f"mode of the start is stable for steps up to {h_max:.3g} s: use solver.step_size <= "
            f"{h_max:.3g}, with a margin (the learnt policies' modes can be faster; "
            f"docs/method.md#numerics)"]


def _round_down(x: float, digits: int = 3) -> float:
    """``x`` rounded down to ``digits`` significant digits, so that a step printed from it holds."""
    if not math.isfinite(x) or x <= 0:
        return x
    unit = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return math.floor(x / unit) * unit


def given_initial_weights(raw: dict, n_agents: int) -> set[tuple[int, str]]:
    """The ``(agent, part)`` pairs (agent 0-based, part ``critic``/``actor``) whose
    ``initial_weights`` the raw config data (after overrides) sets, in the agent's entry or in
    ``agent_defaults``; the others take the default of :class:`aci.config.CriticConfig`."""
    from .config import _agent_entries
    from .raw import set_in

    defaults = raw.get("agent_defaults") or {}
    entries = _agent_entries(raw.get("agents"), n_agents)
    return {(i, part) for i, entry in enumerate(entries) for part in ("critic", "actor")
            if set_in(entry or {}, [part, "initial_weights"])
            or set_in(defaults, [part, "initial_weights"])}


def _source(w, given: bool | None, value) -> str:
    """How the initial weights were made, for the report: ``default (1 each)`` where the config
    does not set them (``given`` False), else :class:`aci.admissible.InitialWeights`' source."""
    if w.source == "given" and given is False:
        return f"default ({value:g} each)"
    return w.source


def report(cfg: ExperimentConfig, out=None, raw: dict | None = None) -> bool:
    """Print the check of ``cfg`` (to ``out``, default stdout); returns whether the start is
    locally admissible. ``raw``: the config data ``cfg`` was built from (after overrides); with
    it, weights the config does not set are reported as the default, not as given."""
    out = sys.stdout if out is None else out
    plan = plan_of(cfg)  # the starting weights the load resolved
    graph = plan.graph
    models = agent_dynamics(cfg)
    write = lambda text="": print(text, file=out)  # noqa: E731
    write(f"config {cfg.name!r}: {graph.n_agents} agents")
    net = cfg.network
    if net.period is not None:  # messages (aci.channels)
        write(f"network: a message every {net.period:g} s on each edge, loss {net.loss:g}, delay "
              f"{net.delay:g} s ({round(net.delay / net.period)} periods); each agent reads the "
              f"others through its view (docs/method.md#messages-and-faults)")
    fit_errors, used_lqr, cooperative, basis_sizes = {}, False, None, []
    nash = None
    given = None if raw is None else given_initial_weights(raw, graph.n_agents)
    for i, agent in enumerate(cfg.agents):
        hood = graph.support(i)
        n = len(agent.x0)
        critic, actor = plan.critic_weights[i], plan.actor_weights[i]
        names = weight_names(agent.basis, hood, n, len(critic.weights))
        evaluated = (" (the critic's are replaced by the first evaluation at the points at t = 0)"
                     if cfg.extrapolation.enabled and cfg.extrapolation.update == "evaluation" else "")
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
              f": M_{i + 1} = {len(names)}; initial weights critic: "
              + ", actor: ".join(_source(w, None if given is None else (i, part) in given,
                                         getattr(agent, part).initial_weights)
                                 for part, w in (("critic", critic), ("actor", actor)))
              + evaluated)
        write(f"  {'k':>3}  {'monomial':<22} {'Wc(0)':>10} {'Wa(0)':>10}")
        for k, name in enumerate(names):
            write(f"  {k + 1:>3}  {name:<22} {critic.weights[k]:>10.4g} {actor.weights[k]:>10.4g}")
        for part, w in (("critic", critic), ("actor", actor)):
            if w.source in ("lqr", "cooperative"):
                used_lqr = used_lqr or w.source == "lqr"
                fit_errors[(i, part)] = w.fit_error
        share = critic.cooperative or actor.cooperative
        if share is not None:
            cooperative = share.network
            r = share.riccati
            write(f"  cooperative: Riccati of A = {np.round(r.A, 4).tolist()}, B = g(0) = "
                  f"{np.round(r.B, 4).tolist()}: P = {np.round(r.P, 4).tolist()}; own block "
                  f"c / (d + a_0) P = {np.round(share.P, 4).tolist()}, so u = -c K e near the origin")
        nash_share = critic.nash or actor.nash
        if nash_share is not None:
            nash = nash_share.network
            proj = nash_share.projection
            lost = ", ".join(f"{name} {c:+.4g}" for name, c in proj.missing[:3])
            write(f"  nash: value support {[k + 1 for k in nash.support(i)]} (its errors), policy "
                  f"support {[k + 1 for k in nash.policy_support(i)]}; projection onto this basis: "
                  f"residual {proj.residual:.3g}"
                  + (" (the basis holds the value exactly)" if not proj.missing else
                     f", largest missing {lost}: the start is not the Nash policy"))
        solution = critic.lqr if critic.source == "lqr" else actor.lqr if actor.source == "lqr" else None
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
    if cooperative is not None:
        k = cooperative.doublings
        doubled = (f" x {2**k} (doubled {k} time{'s' * (k > 1)}: the agents differ, and the linearised network "
                   f"was not Hurwitz below it)" if k else "")
        write(f"initial weights from cooperative (Zhang, Lewis, Das 2011): a deviation from the paper (whose "
              f"weights start at 1). Coupling gain c = {cooperative.c:.4g} = 1.05 c_min{doubled}, c_min = "
              f"1 / (2 min Re lambda(L + G)) = {cooperative.c_min:.4g}; u_i = -c K_i e_i.")
    eig = linearised_eigenvalues(cfg)
    eig = eig[np.argsort(-eig.real)]
    worst = float(eig.real.max())
    admissible = worst < ADMISSIBLE_MARGIN
    if nash is not None:
        write(f"initial weights from nash: a deviation from the paper (whose weights start at 1). The "
              f"feedback Nash equilibrium of the network linearised at the origin ({nash.scheme}, "
              f"{nash.iterations} iterations from the cooperative regulator c = {nash.coupling:.4g}; "
              f"best-response residual {nash.residual:.2g}; its loop's largest real part "
              f"{nash.max_real_part:+.4g}), each value projected onto the agent's basis. The projected "
              f"start's linearised loop has largest real part {worst:+.4g}: "
              + ("admissible" if admissible else "NOT admissible: the projection onto these bases "
                 "loses what keeps the Nash loop stable (the residuals above); cover the values' "
                 "support (basis.support: extended) or use cooperative"))
    write(f"linearised closed loop at the origin under the initial policies (no probe, no "
          f"learning): eigenvalues {_fmt(eig)}")
    write(f"largest real part {worst:+.4g}: "
          + ("locally admissible (a linearised test: it says nothing of large errors)"
             if admissible else "NOT admissible: the initial policies do not stabilise the "
             "linearised network (policy iteration assumes they do); change the initial weights "
             "(cooperative, lqr, {own: [...]}), the pinning or the graph"))
    warnings = warnings_of(cfg, graph, fit_errors, basis_sizes, start_eigenvalues=eig)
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
        raw = apply_overrides(load_raw(args.config), args.overrides)
        cfg = from_dict(raw)
    except ConfigError as err:
        print(format_config_error(err, "aci.check"), file=sys.stderr)
        return 2
    return 0 if report(cfg, raw=raw) else 1


if __name__ == "__main__":
    sys.exit(main())
