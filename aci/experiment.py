"""From a validated config to a closed loop and its initial state."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .actor import Actor
from .basis import NetworkBasis, build_basis
from .channels import Channels
from .closed_loop import ClosedLoop
from .config import ExperimentConfig
from .critic import Critic
from .dynamics import ControlAffine, GroupedDynamics, build_dynamics
from .extrapolation import Extrapolation
from .graph import Graph
from .identifier import build_identifier
from .link_failures import LinkFailures, failures_of
from .probe import Probe
from .solver import SimulationResult, run_simulation
from .stability_gate import StabilityGate
from .validate import plan_of
from .values import ConfigError, matrix, probe_amplitudes

COMPILE_THRESHOLD_STEPS = 2_500
"""``solver.compile: auto`` compiles a run of more steps than this (after the startup
layer): there the compile pays for itself. Measured by benchmarks/compile_threshold.py on the
default five-agent config (split_rk4, dt = 5e-4, one thread, eager and compiled intervals timed
in turn in one process) on the 2-core development machine: compile cost / (eager - compiled time
per step) = 6.1 s / 4.0 ms = 1509 steps with inductor's cache warm (a user's second run on), and
about 17 s / 4.0 ms = 4200 steps on a fresh cache (docs/extending.md). 2500 lies between; a run
near the threshold loses little either way."""


def compile_choice(cfg: ExperimentConfig) -> tuple[bool, str]:
    """Whether the run of ``cfg`` compiles, and why (for the log).

    ``solver.compile`` true or false decides; ``auto`` compiles when the steps after the
    startup layer exceed :data:`COMPILE_THRESHOLD_STEPS`.
    """
    s = cfg.solver
    steps = round((s.duration - s.startup_duration) / s.step_size)
    pays = steps > COMPILE_THRESHOLD_STEPS
    if s.compile is True:
        return True, "solver.compile: true"
    if s.compile is False:
        why = (f"; with {steps} steps (> {COMPILE_THRESHOLD_STEPS}) compiling would pay for itself"
               if pays else "")
        return False, f"solver.compile: false{why}"
    if pays:
        return True, (f"solver.compile: auto, {steps} steps > {COMPILE_THRESHOLD_STEPS}, where the "
                      f"compile pays for itself (benchmarks/compile_threshold.py)")
    return False, (f"solver.compile: auto, {steps} steps <= {COMPILE_THRESHOLD_STEPS}: compiling "
                   f"would cost more than it saves (benchmarks/compile_threshold.py)")


@dataclass
class Experiment:
    """A built experiment: the closed loop, its initial state and what describes it."""

    config: ExperimentConfig
    graph: Graph
    loop: ClosedLoop
    initial_state: torch.Tensor  # (B, D)

    @property
    def n_basis_per_agent(self) -> list[int]:
        return self.loop.critic.basis.n_basis_per_agent

    def simulate(self, *, duration: float | None = None, **kwargs) -> SimulationResult:
        """Integrate from the initial state with ``cfg.solver``'s settings (method, step,
        recording, startup layer, divergence bound, compile choice), as ``python -m aci.train``
        does, without writing anything.

        ``duration`` (s) replaces ``solver.duration``; other keyword arguments go to
        :func:`aci.solver.run_simulation` (e.g. ``on_chunk``). Returns its
        :class:`~aci.solver.SimulationResult` (``times`` (T,), ``states`` (T, B, D), divergence);
        ``aci.trajectory.Trajectory.from_states(self.loop, r.times, r.states)`` splits the states.
        """
        s = self.config.solver
        settings = dict(duration=s.duration if duration is None else duration, method=s.method,
                        step_size=s.step_size, record_every=s.record_every, chunk=s.chunk,
                        compile=compile_choice(self.config)[0],
                        divergence_bound=s.divergence_bound,
                        startup_duration=min(s.startup_duration,
                                             s.duration if duration is None else duration),
                        startup_substeps=s.startup_substeps)
        settings.update(kwargs)
        return run_simulation(self.loop, self.initial_state, **settings)


def _available_device(name: str) -> torch.device:
    """The config's device, or a ConfigError where this machine has no such device.

    Not part of :func:`aci.validate.validate`: a config written on a GPU machine stays valid (and
    plottable) on a CPU one.
    """
    device = torch.device(name)
    try:
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as err:
        raise ConfigError(f"device: {name!r} is not available on this machine ({err}); use cpu "
                          f"or --device cpu") from None
    return device


def scenario_initial_states(cfg: ExperimentConfig) -> tuple[np.ndarray, list[int]]:
    """The batch of ``cfg.scenarios``: initial states (B, N, n) and identifier seeds (B).

    Scenario 0 is the configured one; the others draw ``x_i(0)`` from a NumPy generator seeded
    with ``scenarios.seed`` (:class:`~aci.config.ScenariosConfig`), the same batch every time.
    """
    sc = cfg.scenarios
    configured = np.array([a.x0 for a in cfg.agents], dtype=float)  # (N, n)
    rng = np.random.default_rng(sc.seed)
    draws = rng.uniform(-sc.spread, sc.spread, size=(sc.count - 1, *configured.shape))
    if sc.initial_state == "perturb":
        draws = configured + draws
    x0 = np.concatenate([configured[None], draws])
    return x0, [cfg.seed + b for b in range(sc.count)]


def network_dynamics(cfg: ExperimentConfig, dtype=torch.float64) -> ControlAffine:
    """The network's plant: one model, or a :class:`~aci.dynamics.GroupedDynamics` of the
    distinct models of the agents' ``dynamics`` blocks (agents with equal blocks share one)."""
    models, groups, index = [], [], {}
    for i, d in enumerate(cfg.agent_dynamics()):
        key = repr(d)
        if key not in index:
            index[key] = len(models)
            models.append(build_dynamics(d, dtype))
            groups.append([])
        groups[index[key]].append(i)
    if len(models) == 1:
        return models[0]
    return GroupedDynamics(models, groups, cfg.n_agents)


def build(cfg: ExperimentConfig, *, batch_x0: np.ndarray | None = None,
          seeds: list[int] | None = None) -> Experiment:
    """Build the experiment of ``cfg``.

    ``batch_x0`` (B, N, n) and ``seeds`` (B) make a batch of scenarios; by default the batch of
    ``cfg.scenarios`` (:func:`scenario_initial_states`), which is one scenario with the
    configured ``x0`` and ``cfg.seed`` unless ``scenarios.count > 1``.

    The graph and the starting weights are the check pass' (:func:`aci.validate.plan_of`), not
    resolved again; the modules are built here, in ``cfg.dtype``.
    """
    device = _available_device(cfg.device)
    dtype = getattr(torch, cfg.dtype)
    plan = plan_of(cfg)
    graph = plan.graph
    N = graph.n_agents
    dynamics = network_dynamics(cfg, dtype)
    n, m = dynamics.n_states, dynamics.n_inputs

    identifier = build_identifier(cfg.identifier, dynamics, N, dtype)

    sizes = graph.neighbourhood_sizes
    bases = [build_basis(a.basis, int(sizes[i]), n, dtype) for i, a in enumerate(cfg.agents)]
    basis = NetworkBasis(bases, sizes, n, dtype=dtype)
    agents = cfg.agents
    col = lambda f: torch.tensor([f(a) for a in agents], dtype=dtype)  # noqa: E731
    critic = Critic(basis, eta_c=col(lambda a: a.critic.eta_c), nu=col(lambda a: a.critic.nu),
                    forgetting=col(lambda a: a.critic.forgetting),
                    initial_gain=col(lambda a: a.critic.initial_gain),
                    reset_floor=col(lambda a: a.critic.reset_floor),
                    reset_every=[float(a.critic.reset_every) for a in agents],
                    eta_c2=col(lambda a: a.critic.eta_c2),
                    gain_law=[a.critic.gain_law for a in agents],
                    beta=col(lambda a: a.critic.beta), gamma_bar=col(lambda a: a.critic.gamma_bar),
                    flows=not (cfg.extrapolation.enabled
                               and cfg.extrapolation.update == "evaluation"),
                    dtype=dtype)
    actor = Actor(N, eta_a=col(lambda a: a.actor.eta_a), bound=col(lambda a: a.actor.bound),
                  eta_a1=col(lambda a: a.actor.eta_a1), eta_a2=col(lambda a: a.actor.eta_a2),
                  dtype=dtype)

    K, M = graph.max_neighbourhood, basis.n_basis
    state_weights = torch.zeros(N, K, n, n, dtype=dtype)
    for i, a in enumerate(agents):
        # r_i weighs {i} | N_i only (docs/method.md#cost); a wider support's other slots stay 0.
        for slot, j in enumerate(graph.support(i)):
            if j == i:
                state_weights[i, slot] = torch.as_tensor(matrix(a.Q, n, "Q"))
            elif (j + 1) in a.Q_neighbours:
                q = matrix(a.Q_neighbours[j + 1], n, "Q_neighbours")
                state_weights[i, slot] = graph.adjacency[i, j] * torch.as_tensor(q)
    input_weights = torch.stack([torch.as_tensor(matrix(a.R, m, "R"), dtype=dtype)
                                 for a in agents])
    pc = cfg.probe
    probe = Probe(N, m, amplitude=probe_amplitudes(pc.amplitude, N), decay=pc.decay, off_after=pc.off_after,
                  shift=pc.shift, dtype=dtype)
    xc = cfg.extrapolation
    extrapolation = Extrapolation(N, n, n_points=xc.n_points, box=xc.box, points=xc.points,
                                  update=xc.update, redraw_every=xc.redraw_every, seed=xc.seed,
                                  ridge=xc.ridge, dtype=dtype) if xc.enabled else None
    gate = (StabilityGate(xc.gate_margin, xc.gate_halvings)
            if xc.enabled and xc.update == "evaluation" and xc.stability_gate else None)
    channels = Channels.from_config(cfg, graph, n, M, dtype)  # None: ideal channels
    loop = ClosedLoop(graph, dynamics, identifier, critic, actor, state_weights.to(dtype),
                      input_weights, probe, extrapolation, gate, channels)
    if cfg.network.failures:  # the epochs' graphs; the one of t = 0 before the initial state
        loop.link_failures = LinkFailures(graph, failures_of(cfg.network.failures),
                                          loop.state_weights, basis, dtype)
        loop.at_time(0.0)

    def padded(resolved):
        w = torch.zeros(N, M, dtype=dtype)
        for i in range(N):
            size = basis.n_basis_per_agent[i]
            w[i, :size] = torch.as_tensor(resolved[i].weights)
        return w

    if batch_x0 is None:
        batch_x0, default_seeds = scenario_initial_states(cfg)
        seeds = default_seeds if seeds is None else seeds
    elif seeds is None:
        seeds = [cfg.seed] * len(batch_x0)
    x0 = torch.as_tensor(batch_x0, dtype=dtype)
    states = []
    critic_weights, actor_weights = padded(plan.critic_weights), padded(plan.actor_weights)  # every scenario's
    for b, seed in enumerate(seeds):
        gen = torch.Generator().manual_seed(int(seed))
        states.append(loop.initial_state(x0[b:b + 1], critic_weights=critic_weights,
                                         actor_weights=actor_weights, generator=gen,
                                         scenario=b))
    y0 = torch.cat(states)
    return Experiment(cfg, graph, loop.to(device), y0.to(device))
