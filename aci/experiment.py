"""From a validated config to a closed loop and its initial state."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .actor import Actor
from .basis import NetworkBasis, build_basis
from .closed_loop import ClosedLoop
from .config import ConfigError, ExperimentConfig, matrix, probe_amplitudes, weights_vector
from .critic import Critic
from .dynamics import LinearAgent, PaperAgent
from .graph import Graph
from .identifier import ConcurrentIdentifier, DynamicNeuralIdentifier, ExactIdentifier
from .probe import Probe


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


def _available_device(name: str) -> torch.device:
    """The config's device, or a ConfigError where this machine has no such device.

    Not part of :func:`aci.config.validate`: a config written on a GPU machine stays valid (and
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


def build(cfg: ExperimentConfig, *, batch_x0: np.ndarray | None = None,
          seeds: list[int] | None = None) -> Experiment:
    """Build the experiment of ``cfg``.

    ``batch_x0`` (B, N, n) and ``seeds`` (B) make a batch of scenarios; by default the batch of
    ``cfg.scenarios`` (:func:`scenario_initial_states`), which is one scenario with the
    configured ``x0`` and ``cfg.seed`` unless ``scenarios.count > 1``.
    """
    device = _available_device(cfg.device)
    dtype = getattr(torch, cfg.dtype)
    graph = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    N = graph.n_agents
    if cfg.dynamics.kind == "paper":
        dynamics = PaperAgent()
    else:
        dynamics = LinearAgent(cfg.dynamics.A, cfg.dynamics.B, dtype=dtype)
    n, m = dynamics.n_states, dynamics.n_inputs

    ic = cfg.identifier
    if ic.kind == "exact":
        identifier = ExactIdentifier(dynamics)
    elif ic.kind == "concurrent":
        identifier = ConcurrentIdentifier(
            dynamics, N, gain=ic.gain, gamma_theta=ic.gamma_theta, k_theta=ic.k_theta,
            stack_size=ic.stack_size, window=ic.window,
            initial_parameters=ic.initial_parameters, dtype=dtype)
    else:
        identifier = DynamicNeuralIdentifier(
            dynamics, N, n_hidden=ic.n_hidden, k_f=ic.k_f, alpha_f=ic.alpha_f,
            gamma_f=ic.gamma_f, beta_1f=ic.beta_1f, gamma_wf=ic.gamma_wf, gamma_vf=ic.gamma_vf,
            weight_bound=ic.weight_bound, init_range=ic.init_range, dtype=dtype)

    sizes = graph.neighbourhood_sizes
    bases = [build_basis(a.basis, int(sizes[i]), n, dtype) for i, a in enumerate(cfg.agents)]
    basis = NetworkBasis(bases, sizes, n, dtype=dtype)
    agents = cfg.agents
    col = lambda f: torch.tensor([f(a) for a in agents], dtype=dtype)  # noqa: E731
    critic = Critic(basis, eta_c=col(lambda a: a.critic.eta_c), nu=col(lambda a: a.critic.nu),
                    forgetting=col(lambda a: a.critic.forgetting),
                    initial_gain=col(lambda a: a.critic.initial_gain),
                    reset_floor=col(lambda a: a.critic.reset_floor),
                    reset_every=col(lambda a: a.critic.reset_every), dtype=dtype)
    actor = Actor(N, eta_a=col(lambda a: a.actor.eta_a), bound=col(lambda a: a.actor.bound),
                  eta_a1=col(lambda a: a.actor.eta_a1), dtype=dtype)

    K, M = graph.max_neighbourhood, basis.n_basis
    state_weights = torch.zeros(N, K, n, n, dtype=dtype)
    for i, a in enumerate(agents):
        for slot, j in enumerate(graph.neighbourhood(i)):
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
    loop = ClosedLoop(graph, dynamics, identifier, critic, actor, state_weights.to(dtype),
                      input_weights, probe)

    def padded(kind):
        w = torch.zeros(N, M, dtype=dtype)
        for i, a in enumerate(agents):
            size = basis.n_basis_per_agent[i]
            value = getattr(a, kind).initial_weights
            w[i, :size] = torch.as_tensor(weights_vector(value, size, kind))
        return w

    if batch_x0 is None:
        batch_x0, default_seeds = scenario_initial_states(cfg)
        seeds = default_seeds if seeds is None else seeds
    elif seeds is None:
        seeds = [cfg.seed] * len(batch_x0)
    x0 = torch.as_tensor(batch_x0, dtype=dtype)
    states = []
    for b, seed in enumerate(seeds):
        gen = torch.Generator().manual_seed(int(seed))
        states.append(loop.initial_state(x0[b:b + 1], critic_weights=padded("critic"),
                                         actor_weights=padded("actor"), generator=gen))
    y0 = torch.cat(states)
    return Experiment(cfg, graph, loop.to(device), y0.to(device))
