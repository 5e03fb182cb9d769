"""How optimal is a learnt policy: the optimality gauge (docs/method.md#gauge).

``python -m aci.gauge RUN_DIR`` (or :func:`gauge_run`; also of a :class:`aci.controller.Controller`
or its file) freezes a finished run's learnt policies,
``u_j(x) = -1/2 R_j^-1 g_j(x_j)' L_sigma_j Wa_j`` with the final ``Wa`` (no probe, no learning, the
true dynamics), and measures from the run's ``x(0)`` (every scenario of a batch that did not
diverge):

- ``J_i``: the integral of ``r_i`` (docs/method.md#cost) over ``[0, T]`` under the frozen policies, and the
  tail beyond ``T`` (below);
- ``J_i^BR``: agent ``i``'s best response with every other agent's frozen feedback inside, by
  direct shooting: ``u_i(t) = pi_i(x(t)) + v_i(t)`` with ``v_i`` piecewise constant on a grid of
  ``[0, T_v]`` and zero after it, optimised by L-BFGS from ``v_i = 0`` with gradients by autograd
  through a fixed-step RK4 of the frozen closed loop (states and cost accumulators). The response
  found is a feasible policy, so ``J_i^* <= J_i^BR <= J_i`` and ``gap_i = J_i - J_i^BR`` is a
  certified lower bound of agent ``i``'s true gap; ``eps-Nash = max_i gap_i``. All agents' best
  responses (and all scenarios) are one batch of one optimisation: the problems are separable,
  the objective is their sum;
- the HJB residual of each critic's greedy policy with the true drift, on a cloud of points
  around the frozen trajectory and the origin (docs/gauge.md defines it);
- for linear agents with quadratic bases, the exact answers of :mod:`aci.oracle` alongside.

Tail: the cost after ``T`` is estimated from the closed loop linearised at the origin,
``x(T)' P_i x(T)`` with ``A' P_i + P_i A + Q_i = 0`` (``A`` the jacobian of the frozen vector
field, ``Q_i`` half the hessian of ``r_i``, both by autograd at ``x = 0``); after ``T_v`` the best
response is the learnt policy again, so the same estimate applies to it. A frozen policy whose
state does not stay finite, or whose linearisation at the origin is not Hurwitz while ``x(T)`` is
not at the origin, does not stabilise: ``J = inf``.

Policies whose ``L_sigma Wa`` is linear in ``x`` (every quadratic basis) are evaluated through the
matrix ``G`` with ``L_sigma(Upsilon x) Wa = G x``, built from ``ClosedLoop.policy_terms`` at unit
vectors and checked against it at random points, agent by agent. The agents whose policies are
not linear (some or all) evaluate their basis at every stage, by the closed-form gradient of the
weighted basis (:func:`aci.basis.weighted_gradient`), checked against ``policy_terms`` at random
points.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass
from os import PathLike
from pathlib import Path

import numpy as np
import torch

from .shooting import (
    FrozenNetwork,
    GaugeError,
    Shooter,
    ShootingGrid,
    best_responses,
    linearised_tail,
    stabilised,
    step_halving_change,
    tail_costs,
    upstream_closure,
)

TAIL_TOLERANCE = 1e-6
"""The tail beyond the horizon must stay below this fraction of ``J_i`` (reported per agent)."""

STEP_TOLERANCE = 1e-4
"""The learnt costs ``J_i`` at the RK4 step and at half of it may differ by this much relative
to ``J_i`` before the report flags the step as too coarse (``step_check``)."""

HORIZON_STYLE = dict(color="tab:purple", ls=(0, (6, 2, 1, 2)), lw=1.2)
"""The gauge figure's ``T_v`` line: purple dash-dot, unlike the grey dotted probe-off line of
the run figures (:data:`aci.figures.PROBE_STYLE`)."""


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class GaugeSettings:
    """Everything the gauge does besides the run: grid, optimiser, HJB cloud, compilation.

    ``cloud_scale`` s: cloud points are ``x(t_k) + s xi`` around the frozen trajectory and
    ``s xi`` around the origin, ``xi`` uniform in [-1, 1] per component; ``cloud_points`` of each
    kind; ``max_iterations``: L-BFGS iterations; ``compile``: torch.compile the shooting's
    control pieces (docs/gauge.md has the measurements).
    """

    grid: ShootingGrid = ShootingGrid()
    max_iterations: int = 100
    cloud_scale: float = 0.5
    cloud_points: int = 500
    seed: int = 0
    compile: bool = True

    def __post_init__(self):
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise GaugeError(f"max_iterations must be a positive integer, got "
                             f"{self.max_iterations!r}")
        if not (math.isfinite(self.cloud_scale) and self.cloud_scale > 0):
            raise GaugeError(f"cloud_scale must be positive, got {self.cloud_scale!r}")
        if not (isinstance(self.cloud_points, int) and self.cloud_points >= 1):
            raise GaugeError(f"cloud_points must be a positive integer, got "
                             f"{self.cloud_points!r}")


# ----------------------------------------------------------------------------- HJB residual
def hjb_residual(loop, critic_weights: torch.Tensor, points: torch.Tensor) -> dict:
    """The HJB residual of the critics' greedy policies with the true drift, at ``points``.

    ``H_i(X) = r_i(E_i, u_i) + Wc_i' omega_i(X)``, ``omega_i = sum_k (d sigma_i / d e_k)
    Upsilon_k(F)``, ``F = f(X) + g(X) u`` with every agent on its own critic's greedy policy
    ``u_j = -1/2 R_j^-1 g_j' L_sigma_j Wc_j``. ``critic_weights`` (N, M); ``points`` (P, N, n).
    Returns ``H`` (P, N) and ``r`` (P, N).
    """
    with torch.no_grad():
        W = critic_weights.expand(points.shape[0], -1, -1)
        e = loop.ops.upsilon(points)
        E, _, jac, _, g, u = loop.policy_terms(e, points, W)
        F = loop.dynamics.drift(points) + (g @ u[..., None])[..., 0]
        omega = loop.regressor(E, jac, F)
        r = loop.running_cost(E, u)
        H = loop.critic.bellman_error(r, omega, W)
    return {"H": H, "r": r}


def cloud(trajectory: torch.Tensor, *, scale: float, count: int, seed: int) -> torch.Tensor:
    """``count`` points ``x(t_k) + s xi`` (``t_k`` drawn from the recorded ``trajectory``
    (T, N, n)) and ``count`` points ``s xi`` around the origin; (2 count, N, n)."""
    gen = torch.Generator().manual_seed(seed)
    T = trajectory.shape[0]
    dtype = trajectory.dtype
    index = torch.randint(T, (count,), generator=gen)
    xi = 2 * torch.rand(2 * count, *trajectory.shape[1:], generator=gen, dtype=dtype) - 1
    return torch.cat([trajectory[index] + scale * xi[:count], scale * xi[count:]])


# ----------------------------------------------------------------------------- the gauge
def _oracle(loop, actor_weights: torch.Tensor, x0: torch.Tensor):
    """The exact answers of :mod:`aci.oracle` for scenario weights, or None where it does not apply."""
    from .basis import QuadraticBasis
    from .dynamics import LinearAgent
    from .oracle import LinearNetwork, best_response, learnt_cost_matrices, quadratic_form

    bases = list(loop.critic.basis.bases)
    if not isinstance(loop.dynamics, LinearAgent) or not all(
            isinstance(b, QuadraticBasis) for b in bases):
        return None
    net = LinearNetwork.from_loop(loop)
    K = net.feedback_gains(bases, actor_weights.numpy())
    P = learnt_cost_matrices(net, K)
    x = x0.numpy().reshape(-1)
    out = []
    for i in range(net.n_agents):
        br = best_response(net, K, i)
        J = quadratic_form(P[i], x)
        J_BR = quadratic_form(br.P, x)
        out.append({"J": J, "J_BR": J_BR, "gap": J - J_BR if math.isfinite(J) else math.inf,
                    "reduced_agents": [a + 1 for a in br.agents],
                    "stabilisable": br.stabilisable, "detectable": br.detectable})
    return out


def gauge(loop, x0: torch.Tensor, actor_weights: torch.Tensor, critic_weights: torch.Tensor,
          settings: GaugeSettings = GaugeSettings(), *, scenarios=None, progress=None) -> dict:
    """The gauge of frozen policies from the initial states ``x0`` (S, N, n).

    ``actor_weights``/``critic_weights`` (S, N, M): per scenario the final learnt weights;
    ``scenarios``: the run's scenario numbers of the S rows (default 0..S-1); ``progress``: called
    with a line of text at each of the three phases and each evaluation of the best responses. Returns the
    report (the content of ``gauge.json``; module docstring), with the figure's arrays under ``"_arrays"``.
    """
    say = progress or (lambda message: None)
    clock = time.perf_counter()
    timing = {}
    S, N, n = x0.shape
    grid = settings.grid
    dtype = loop.input_weights.dtype
    scenarios = list(range(S)) if scenarios is None else list(scenarios)
    x0 = x0.detach().to(dtype)
    actor_weights = actor_weights.detach().to(dtype)
    critic_weights = critic_weights.detach().to(dtype)

    # 1. the learnt policies: the recorded trajectory of the whole network; then per (scenario,
    # agent) J_i, the tail and stability on agent i's closure alone (FrozenNetwork's ``active``),
    # so that an agent whose cost is finite is reported as such beside agents that diverge
    t = time.perf_counter()
    say(f"the learnt policies' costs: {S} scenario(s) x {N} agents, {grid.n_steps} RK4 steps")
    learnt = FrozenNetwork(loop, actor_weights, list(range(S)), [-1] * S)
    with torch.no_grad():
        _, _, traj = Shooter(learnt, grid).rollout(x0, record=True)
    closures = [upstream_closure(loop.graph, i) for i in range(N)]
    active = torch.zeros(N, N, dtype=dtype)
    for i, closure in enumerate(closures):
        active[i, closure] = 1.0
    every = [(s, i) for s in range(S) for i in range(N)]
    sc_all = torch.tensor([p[0] for p in every])
    ag_all = torch.tensor([p[1] for p in every])
    x0_own = x0[sc_all] * active[ag_all][..., None]  # states outside the closure start (and stay) at 0
    own = FrozenNetwork(loop, actor_weights, sc_all, [-1] * len(every), active=active[ag_all])
    with torch.no_grad():
        J_own, x_T_own, _ = Shooter(own, grid).rollout(x0_own)
    J = J_own[torch.arange(len(every)), ag_all].numpy().reshape(S, N)
    x_T = x_T_own.numpy().reshape(S, N, N, n)  # (scenario, agent, ...): agent i's closure run
    lin = [linearised_tail(learnt, s, closures) for s in range(S)]
    agent_stable = np.array([[np.isfinite(J[s, i]) and stabilised(x_T[s, i], lin[s][3][i])
                              for i in range(N)] for s in range(S)])
    stable = agent_stable.all(1)
    tails = np.stack([[tail_costs(lin[s][1], x_T[s, i])[i] for i in range(N)] for s in range(S)])
    # only where J is finite: an infinite J needs no second step size to be known
    change = step_halving_change(own, x0_own, grid, J_own.numpy())
    step_change = np.where(agent_stable, change[torch.arange(len(every)), ag_all].reshape(S, N),
                           math.nan)
    timing["learnt_rollout_s"] = time.perf_counter() - t

    # 2. the best responses, one batch over the (scenario, agent) pairs whose J is finite
    t = time.perf_counter()
    pairs = [(s, i) for s in range(S) for i in range(N) if agent_stable[s, i]]
    J_BR = np.full((S, N), math.nan)
    x_T_BR = np.full((S, N, N, n), math.nan)
    v_pieces = None
    shoot = None
    if pairs:
        sc = torch.tensor([p[0] for p in pairs])
        ag = torch.tensor([p[1] for p in pairs])
        x0_pairs = x0[sc] * active[ag][..., None]
        frozen = FrozenNetwork(loop, actor_weights, sc, ag, active=active[ag])
        shooter = Shooter(frozen, grid, compile=settings.compile)
        say(f"best responses: L-BFGS on {len(pairs)} (scenario, agent) pairs, {settings.max_iterations} "
            f"iterations at most")
        shoot = best_responses(shooter, x0_pairs, ag, max_iterations=settings.max_iterations, progress=say)
        v_pieces = np.full((S, N, grid.n_pieces, loop.n_inputs), math.nan)
        for b, (s, i) in enumerate(pairs):
            # Both the learnt policy (v = 0) and the correction found are feasible policies: the
            # best found is the smaller (the joint line search may raise one element a little).
            J_BR[s, i] = min(shoot.J_BR[b], J[s, i])
            x_T_BR[s, i] = shoot.x_T[b]
            v_pieces[s, i] = shoot.v[b].numpy()
    timing["best_responses_s"] = time.perf_counter() - t

    # 3. HJB residual on the cloud
    t = time.perf_counter()
    say(f"the HJB residual on {2 * settings.cloud_points} cloud points a scenario")
    hjb = []
    for s in range(S):
        finite = torch.isfinite(traj[:, s]).all(-1).all(-1)
        pts = cloud(traj[finite, s], scale=settings.cloud_scale, count=settings.cloud_points,
                    seed=settings.seed + s)
        res = hjb_residual(loop, critic_weights[s], pts)
        H, r = res["H"].numpy(), res["r"].numpy()
        hjb.append({"rms": np.sqrt((H**2).mean(0)), "max": np.abs(H).max(0),
                    "rms_cost": np.sqrt((r**2).mean(0))})
    timing["hjb_s"] = time.perf_counter() - t

    # 4. the oracle where it applies
    oracle = [_oracle(loop, actor_weights[s], x0[s]) for s in range(S)]

    report_scenarios = []
    for s in range(S):
        agents = []
        for i in range(N):
            ok = bool(agent_stable[s, i])
            Ji = float(J[s, i]) if ok else math.inf
            JBRi = float(J_BR[s, i]) if ok else math.nan
            gap = Ji - JBRi if ok else math.nan
            tail_br = (tail_costs(lin[s][1], x_T_BR[s, i])[i] if ok else math.nan)
            entry = {
                "agent": i + 1, "stabilised": ok, "closure": [j + 1 for j in closures[i]],
                "J": Ji, "J_BR": JBRi,
                "gap": gap, "relative_gap": gap / Ji if ok and Ji > 0 else math.nan,
                "tail": float(tails[s, i]), "tail_fraction": float(tails[s, i] / J[s, i])
                if ok and J[s, i] > 0 else math.nan,
                "tail_BR": float(tail_br),
                "hjb_residual_rms": float(hjb[s]["rms"][i]),
                "hjb_residual_max": float(hjb[s]["max"][i]),
                "hjb_cost_rms": float(hjb[s]["rms_cost"][i]),
            }
            if oracle[s] is not None:
                entry["oracle"] = oracle[s][i]
            agents.append(entry)
        kept_agents = [a for a in agents if a["stabilised"]]
        gaps = [a["gap"] for a in kept_agents]
        tail_fracs = [a["tail_fraction"] for a in kept_agents] + [
            a["tail_BR"] / a["J"] for a in kept_agents if a["J"] > 0]
        worst_change = float(np.nanmax(step_change[s])) if kept_agents else math.nan
        report_scenarios.append({
            "scenario": scenarios[s], "x0": x0[s].tolist(), "stabilised": bool(stable[s]),
            "failing_agents": [a["agent"] for a in agents if not a["stabilised"]],
            "linearised_max_real_part": lin[s][2],
            # eps-Nash is a max over every agent: infinite while one agent's J is
            "eps_nash": float(max(gaps)) if stable[s] else math.inf,
            "gap_sum": float(sum(gaps)) if stable[s] else math.inf,
            # the same over the agents whose J is finite (all of them when stabilised)
            "eps_nash_finite_agents": float(max(gaps)) if gaps else math.nan,
            "max_tail_fraction": float(max(tail_fracs)) if tail_fracs else math.nan,
            "tail_below_tolerance": bool(tail_fracs and max(tail_fracs) < TAIL_TOLERANCE),
            "step_check": {"max_relative_change_of_J_at_half_step": worst_change,
                           "over": "the agents whose J is finite",
                           "tolerance": STEP_TOLERANCE,
                           "ok": bool(not kept_agents or worst_change < STEP_TOLERANCE)},
            "agents": agents,
        })
        if oracle[s] is not None:
            report_scenarios[-1]["eps_nash_oracle"] = max(o["gap"] for o in oracle[s])
    timing["total_s"] = time.perf_counter() - clock
    kept = [r for r in report_scenarios if r["stabilised"]]
    report = {
        "settings": {**asdict(grid), "n_steps": grid.n_steps, "n_pieces": grid.n_pieces,
                     "max_iterations": settings.max_iterations, "compile": settings.compile,
                     "cloud": {"scale": settings.cloud_scale,
                               "points_around_trajectory": settings.cloud_points,
                               "points_around_origin": settings.cloud_points,
                               "seed": settings.seed},
                     "tail_tolerance": TAIL_TOLERANCE,
                     "policy_evaluation": "linear (G x)" if learnt.linear else (
                         f"the basis of agents {[j + 1 for j in learnt.nonlinear_agents]}"
                         + (", G x for the others" if len(learnt.nonlinear_agents) < learnt.n_agents else ""))},
        "costs": "integral of r_i (docs/method.md#cost)",
        # the max over every scenario, as each scenario's is over every agent
        "eps_nash": max(r["eps_nash"] for r in report_scenarios),
        "eps_nash_stabilised_scenarios": max((r["eps_nash"] for r in kept), default=math.nan),
        "failing_agents": {str(r["scenario"]): r["failing_agents"] for r in report_scenarios
                           if r["failing_agents"]},
        "n_stabilised": len(kept), "n_scenarios": S,
        "scenarios": report_scenarios,
        "optimiser": None if shoot is None else {
            "iterations": shoot.iterations, "evaluations": shoot.evaluations,
            "batch": len(pairs), "wall_s": shoot.wall_s},
        "timing": timing,
        "_arrays": {"learnt_trajectory": traj.numpy(),
                    "v": v_pieces, "pairs": pairs},
    }
    return report


def best_response_trajectory(loop, actor_weights, x0, agent: int, v: np.ndarray,
                             grid: ShootingGrid) -> np.ndarray:
    """The states (T, N, n) under agent ``agent``'s best response found (for the figure)."""
    frozen = FrozenNetwork(loop, actor_weights[None], [0], [agent])
    with torch.no_grad():
        _, _, rec = Shooter(frozen, grid).rollout(
            x0[None], torch.as_tensor(v, dtype=x0.dtype)[None], record=True)
    return rec[:, 0].numpy()


# ----------------------------------------------------------------------------- the run directory
@dataclass
class LoadedRun:
    """What the gauge needs of a run directory."""

    loop: object
    x0: torch.Tensor              # (S, N, n) of the scenarios kept
    actor_weights: torch.Tensor   # (S, N, M)
    critic_weights: torch.Tensor  # (S, N, M)
    scenarios: list               # the run's scenario numbers kept
    skipped: list                 # the diverged ones
    summary: dict


def load_run(run_dir) -> LoadedRun:
    """Read a finished run, or a :class:`aci.controller.Controller` (the object or its file);
    :class:`GaugeError` for anything the gauge cannot use."""
    from .config import ConfigError, from_dict, load_config
    from .controller import Controller, ControllerError
    from .experiment import build
    from .link_failures import refuse_failed_links
    from .rundir import finished_run_summary
    from .trajectory import Trajectory

    if not isinstance(run_dir, Controller) and Path(run_dir).is_file():
        try:
            run_dir = Controller.load(run_dir)
        except (ControllerError, ConfigError) as err:
            raise GaugeError(str(err)) from None
    if isinstance(run_dir, Controller):
        loop, x0, actor, critic = run_dir.gauge_inputs()
        return LoadedRun(loop, x0, actor, critic, [run_dir.source.scenario], [], {})
    run_dir = Path(run_dir)
    summary = finished_run_summary(
        run_dir, GaugeError,
        not_a_directory="is not a directory; give the run directory that `python -m aci.train "
                        "--out DIR` wrote",
        diverged="its learnt policies are not a result, and the gauge gauges nothing",
        require_complete=True)
    try:
        cfg = load_config(run_dir / "config.yaml", ["device=cpu"])
    except ConfigError as err:
        raise GaugeError(f"{run_dir / 'config.yaml'}: {err}") from None
    if cfg.dtype != "float64":
        cfg = load_config(run_dir / "config.yaml", ["device=cpu", "dtype=float64"])
    refuse_failed_links(cfg, GaugeError, "the gauge")
    if cfg.network.period is not None:  # the game is that of ideal channels (docs/gauge.md)
        cfg = from_dict({**cfg.to_dict(), "network": {}})
    experiment = build(cfg)
    traj = Trajectory.load(run_dir / "trajectory.npz")
    B = traj.x.shape[1]
    diverged = [False] * B
    if "scenarios" in summary:
        diverged = [bool(p["diverged"]) for p in summary["scenarios"]["per_scenario"]]
    kept = [b for b in range(B) if not diverged[b]]
    skipped = [b for b in range(B) if diverged[b]]
    as_tensor = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    return LoadedRun(experiment.loop, as_tensor(traj.first("x")[kept]),
                     as_tensor(traj.last("actor_weights")[kept]),
                     as_tensor(traj.last("critic_weights")[kept]), kept, skipped, summary)


def gauge_run(run_dir, settings: GaugeSettings = GaugeSettings(), *, figure: bool = True,
              tensorboard: bool = True, progress=None) -> dict:
    """Gauge the run in ``run_dir``; writes ``gauge.json``, ``gauge.png`` and TensorBoard
    scalars under ``gauge/`` there, and returns the report.

    ``run_dir`` may also be a :class:`aci.controller.Controller`, gauged from its ``x(0)`` and
    written nowhere, or its file (``Controller.save``), whose report goes to ``FILE.gauge.json``
    and ``FILE.gauge.png`` beside it (no TensorBoard). ``progress``: as :func:`gauge`'s."""
    from .trajectory import atomic_write, write_json

    clock = time.perf_counter()
    run = load_run(run_dir)
    report = gauge(run.loop, run.x0, run.actor_weights, run.critic_weights, settings,
                   scenarios=run.scenarios, progress=progress)
    arrays = report.pop("_arrays")
    if isinstance(run_dir, (str, PathLike)) and not Path(run_dir).is_file():  # a run directory
        run_dir = Path(run_dir)
        out = lambda name: run_dir / name  # noqa: E731
        report.update(run_dir=str(run_dir), diverged_scenarios_skipped=run.skipped,
                      main_job_wall_s=run.summary.get("wall_time_s"))
    elif isinstance(run_dir, (str, PathLike)):  # a controller's file: FILE.gauge.json beside it
        path, tensorboard = Path(run_dir), False
        out = lambda name: path.with_name(f"{path.name}.{name}")  # noqa: E731
        report["controller"] = str(path)
    else:  # a controller object: the report only
        report["timing"]["wall_s"] = time.perf_counter() - clock
        return report
    report["timing"]["wall_s"] = time.perf_counter() - clock
    if figure and report["scenarios"][0]["stabilised"]:
        t = time.perf_counter()
        fig = plot_gauge(report, arrays, run, settings.grid)
        atomic_write(out("gauge.png"), lambda f: fig.savefig(f, format="png", dpi=110),
                     binary=True)
        report["timing"]["figure_s"] = time.perf_counter() - t
    if tensorboard:
        log_tensorboard(run_dir, report)
    write_json(out("gauge.json"), _json_safe(report))
    return report


def _json_safe(obj):
    """Infinities and NaN as the strings "inf"/"nan" (JSON has neither)."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else ("inf" if obj > 0 else
                                                      "-inf" if obj < 0 else "nan")
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def plot_gauge(report: dict, arrays: dict, run: LoadedRun, grid: ShootingGrid):
    """Cost bars (J, J^BR) per agent, and the learnt and best-response trajectories of the agent
    with the largest gap (scenario 0 of the report)."""
    from .figures import plt

    sc = report["scenarios"][0]
    agents = sc["agents"]
    N = len(agents)
    worst = int(np.nanargmax([a["gap"] for a in agents]))
    br = best_response_trajectory(run.loop, run.actor_weights[0], run.x0[0], worst,
                                  arrays["v"][0, worst], grid)
    learnt = arrays["learnt_trajectory"][:, 0]
    times = np.arange(learnt.shape[0]) * grid.control_step
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8))
    idx = np.arange(N)
    ax0.bar(idx - 0.2, [a["J"] for a in agents], 0.4, label="$J_i$ (learnt, frozen)")
    ax0.bar(idx + 0.2, [a["J_BR"] for a in agents], 0.4, label=r"$J_i^{BR}$ (best response)")
    ax0.set_xticks(idx, [f"{a['agent']}\n{a['relative_gap']:.1%}" for a in agents])
    ax0.set_xlabel("agent (relative gap)")
    ax0.set_ylabel(r"cost $\int r_i\,dt$")
    ax0.set_title(f"eps-Nash = {sc['eps_nash']:.3g} (scenario {sc['scenario']})")
    ax0.legend(fontsize=8)
    for k in range(learnt.shape[-1]):
        line, = ax1.plot(times, learnt[:, worst, k], label=f"$x_{{{worst + 1},{k + 1}}}$ learnt")
        ax1.plot(times, br[:, worst, k], "--", color=line.get_color(),
                 label=f"$x_{{{worst + 1},{k + 1}}}$ best response")
    # T_v, where the best response's correction ends: labelled and drawn apart from the run
    # figures' grey dotted probe-off line, which it resembled
    ax1.axvline(grid.control_horizon, **HORIZON_STYLE,
                label=f"$T_v$ = {grid.control_horizon:g} s (correction ends)")
    ax1.set_xlim(0, min(times[-1], 2 * grid.control_horizon))
    ax1.set_xlabel("time t (s)")
    ax1.set_title(f"agent {worst + 1}: the largest gap ({agents[worst]['gap']:.3g})")
    ax1.legend(fontsize=8, ncol=2)
    ax1.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def log_tensorboard(run_dir: Path, report: dict) -> None:
    """Scalars under ``gauge/`` (step = the run's scenario number)."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(run_dir), filename_suffix=".gauge")
    try:
        for sc in report["scenarios"]:
            step = sc["scenario"]
            if not sc["stabilised"]:
                writer.add_scalar("gauge/stabilised", 0.0, step)
                continue
            writer.add_scalar("gauge/stabilised", 1.0, step)
            writer.add_scalar("gauge/eps_nash", sc["eps_nash"], step)
            writer.add_scalar("gauge/gap_sum", sc["gap_sum"], step)
            writer.add_scalar("gauge/max_tail_fraction", sc["max_tail_fraction"], step)
            for a in sc["agents"]:
                tag = f"agent_{a['agent']}"
                for key in ("J", "J_BR", "gap", "relative_gap", "hjb_residual_rms",
                            "hjb_residual_max"):
                    writer.add_scalar(f"gauge/{key}/{tag}", a[key], step)
    finally:
        writer.close()


# ----------------------------------------------------------------------------- CLI
def format_table(report: dict) -> str:
    lines = []
    for sc in report["scenarios"]:
        failing = sc.get("failing_agents", [])
        finite = [a["agent"] for a in sc["agents"] if a["agent"] not in failing]
        lines.append(f"scenario {sc['scenario']}: " + (
            f"eps-Nash = {sc['eps_nash']:.6g}, sum of gaps = {sc['gap_sum']:.6g}, max tail "
            f"fraction = {sc['max_tail_fraction']:.2g}" if sc["stabilised"] else
            f"eps-Nash = inf: the frozen policies of agent{'s' if len(failing) > 1 else ''} "
            f"{', '.join(map(str, failing)) or '?'} do not stabilise their own costs (J = inf)"
            + (f"; over agent{'s' if len(finite) > 1 else ''} {', '.join(map(str, finite))}, "
               f"whose J is finite, the largest gap is {sc['eps_nash_finite_agents']:.6g}"
               if finite else "")))
        check = sc.get("step_check")
        if check is not None and not check["ok"]:
            lines.append(f"WARNING: halving the RK4 step changes J by up to "
                         f"{check['max_relative_change_of_J_at_half_step']:.2g} of J (tolerance "
                         f"{check['tolerance']:g}): the step is too coarse for these policies; "
                         f"use a smaller --step")
        lines.append(f"{'agent':>5} {'J':>12} {'J_BR':>12} {'gap':>11} {'rel gap':>9} "
                     f"{'HJB rms':>10} {'HJB max':>10}")
        for a in sc["agents"]:
            lines.append(f"{a['agent']:>5} {a['J']:>12.6g} {a['J_BR']:>12.6g} {a['gap']:>11.4g} "
                         f"{a['relative_gap']:>9.2e} {a['hjb_residual_rms']:>10.3g} "
                         f"{a['hjb_residual_max']:>10.3g}")
    return "\n".join(lines)


def parse_args(argv=None):
    d, g = GaugeSettings(), ShootingGrid()
    p = argparse.ArgumentParser(prog="python -m aci.gauge", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", help="a finished run directory (python -m aci.train --out DIR), or "
                                   "a controller file (aci.Controller.save)")
    p.add_argument("--horizon", type=float, default=g.horizon, help="T (s): costs over [0, T]")
    p.add_argument("--step", type=float, default=g.step, help="RK4 step (s); divides everything")
    p.add_argument("--control-horizon", type=float, default=g.control_horizon,
                   help="T_v (s): the best response's correction is zero after it")
    p.add_argument("--control-step", type=float, default=g.control_step,
                   help="width (s) of the correction's constant pieces")
    p.add_argument("--max-iterations", type=int, default=d.max_iterations, help="L-BFGS iterations")
    p.add_argument("--cloud-scale", type=float, default=d.cloud_scale,
                   help="s: HJB cloud points x(t_k) + s xi and s xi, xi uniform in [-1, 1]")
    p.add_argument("--cloud-points", type=int, default=d.cloud_points,
                   help="cloud points around the trajectory (and as many around the origin)")
    p.add_argument("--no-compile", action="store_true",
                   help="run the shooting eager (by default its pieces are compiled)")
    p.add_argument("--no-figure", action="store_true", help="skip gauge.png")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        settings = GaugeSettings(
            ShootingGrid(args.horizon, args.step, args.control_horizon, args.control_step),
            max_iterations=args.max_iterations, cloud_scale=args.cloud_scale,
            cloud_points=args.cloud_points, compile=not args.no_compile)
        report = gauge_run(args.run_dir, settings, figure=not args.no_figure,  # progress on stderr
                           progress=lambda line: print(f"aci.gauge: {line}", file=sys.stderr, flush=True))
    except GaugeError as err:
        print(f"aci.gauge: {err}", file=sys.stderr)
        return 2
    print(format_table(report))
    t = report["timing"]
    path = Path(args.run_dir)
    written = path.with_name(path.name + ".gauge.json") if path.is_file() else path / "gauge.json"
    print(f"gauge wall time {t['wall_s']:.1f} s (best responses {t['best_responses_s']:.1f} s); "
          f"written {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
