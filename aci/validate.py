"""The one pass that checks a loaded config: its values, then each concept's own checks.

:func:`aci.config.from_dict` calls :func:`validate` on the config it built. The checks of a value
alone (a seed, a name, a gain's sign) are here; those that need a concept's code are that
concept's, next to it: :func:`aci.graph.graph_arrays`, :func:`aci.dynamics.checked_dynamics`,
:func:`aci.identifier.check_identifier_config`, :func:`aci.basis.checked_basis`,
:func:`aci.admissible.check_initial_weights`, :func:`aci.critic.check_gain_config`,
:func:`aci.extrapolation.check_extrapolation_config`, :func:`aci.solver.check_solver_config`,
:func:`aci.records.check_record_config`, :func:`aci.channels.check_network_config`.
Each raises :class:`aci.values.ConfigError` with the key path; this pass collects every
independent error (:class:`aci.values.Errors`) and raises them as one.

The checks build what they check (the graph, each model, each basis, the starting weights), so
the pass returns what it resolved as a :class:`Plan` of values, and :func:`aci.experiment.build`
takes them from :func:`plan_of` instead of resolving them again. Modules are not kept: a run
builds its own in its dtype and moves them to its device.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from .admissible import InitialWeights, check_initial_weights
from .basis import checked_basis
from .channels import check_network_config
from .critic import check_gain_config
from .dynamics import checked_dynamics
from .extrapolation import check_extrapolation_config
from .graph import Graph, GraphError, graph_arrays
from .identifier import check_identifier_config
from .link_failures import check_link_failures
from .records import check_record_config
from .solver import check_solver_config
from .values import ConfigError, Errors, as_array, finite, is_number, positive, probe_amplitudes, spd_matrix

MAX_SCENARIOS = 1_000_000
"""Scenarios per batch: a bound that catches a typo before it allocates the batch."""


SCENARIO_DRAWS = ("perturb", "uniform")
"""``scenarios.initial_state``: how the scenarios after the first draw x(0)."""


@dataclass(frozen=True)
class Plan:
    """What the check pass resolved from a valid config: values, no modules.

    ``graph``: the :class:`~aci.graph.Graph` with every agent's support (NumPy arrays only);
    ``n_states``, ``n_inputs``: ``n`` and ``m`` of every agent; ``basis_sizes``: ``M_i`` per
    agent; ``critic_weights``, ``actor_weights``: each agent's resolved
    :class:`~aci.admissible.InitialWeights` (float64, unpadded, length ``M_i``). They depend
    on the config's ``graph``, ``dynamics`` and ``agents`` sections only.
    """

    graph: Graph
    n_states: int
    n_inputs: int
    basis_sizes: tuple[int, ...]
    critic_weights: tuple[InitialWeights, ...]
    actor_weights: tuple[InitialWeights, ...]


PLANS_KEPT = 8
"""How many configs' plans :func:`plan_of` keeps (the newest first): a run's config, the copy
``aci.check`` makes of it, a sweep's recent trials."""

_PLANS: list = []  # (the sections, a deep copy of them, Plan), newest first


def _sections(cfg) -> tuple:
    """The sections a :class:`Plan` depends on."""
    return cfg.graph, cfg.dynamics, cfg.agents


def _remember(cfg, plan: Plan) -> None:
    sections = _sections(cfg)
    _PLANS[:] = [(sections, copy.deepcopy(sections), plan), *_PLANS[:PLANS_KEPT - 1]]


def plan_of(cfg) -> Plan:
    """The :class:`Plan` of ``cfg``: the one :func:`validate` made for these very ``graph``,
    ``dynamics`` and ``agents`` sections (``dataclasses.replace`` of other fields keeps them),
    unless they were changed in place since; else :func:`validate` runs now (a
    :class:`ConfigError` for an invalid config)."""
    sections = _sections(cfg)
    for kept, snapshot, plan in _PLANS:
        if all(a is b for a, b in zip(kept, sections, strict=True)):
            try:
                unchanged = bool(snapshot == sections)
            except (TypeError, ValueError):  # e.g. NumPy arrays in the config: compare by validating again
                unchanged = False
            if unchanged:
                return plan
    return validate(cfg)


def validate(cfg) -> Plan:
    """Every check of a config; raises one :class:`ConfigError` with every independent error.
    Returns the :class:`Plan` of what it resolved (and keeps it for :func:`plan_of`).

    Checks that need the graph (N) or the dynamics (n, m) are skipped when those are invalid:
    their errors would only repeat the first one.
    """
    errors = Errors()
    n = m = graph = network_model = None
    with errors.check():
        network_model, n, m = checked_dynamics(cfg.dynamics)
    with errors.check():
        adjacency, pinning = graph_arrays(cfg.graph)
        try:
            graph = Graph(adjacency, pinning)
        except GraphError as err:
            raise ConfigError(f"graph: {err}") from None
    if graph is not None and len(cfg.agents) == graph.n_agents:
        before = len(errors.messages)
        for i, agent in enumerate(cfg.agents):
            with errors.check():
                try:
                    graph.support_of(i, agent.basis.support)
                except GraphError as err:
                    raise ConfigError(f"agents.{i + 1}.basis.{err}") from None
        if len(errors.messages) > before:
            graph = None
        else:
            graph = Graph(adjacency, pinning, supports=[a.basis.support for a in cfg.agents])
    if graph is not None:
        check_link_failures(cfg, graph.adjacency, graph.pinning, errors)
    with errors.check():
        if cfg.dtype not in ("float64", "float32"):
            raise ConfigError(f"dtype: must be float64 or float32, got {cfg.dtype!r}")
    with errors.check():
        _validate_run_fields(cfg)
    with errors.check():
        check_solver_config(cfg.solver)
    with errors.check():
        _validate_scenarios(cfg)
    with errors.check():
        check_record_config(cfg.record, None if graph is None else graph.n_agents)
    with errors.check():
        check_identifier_config(cfg, n)
    if graph is not None:
        with errors.check():
            p = cfg.probe
            amplitudes = probe_amplitudes(p.amplitude, graph.n_agents)
            if (amplitudes < 0).any():
                raise ConfigError(f"probe.amplitude: must be non-negative, got {p.amplitude!r}")
    with errors.check():
        positive(cfg.probe.decay, "probe.decay", allow_zero=True)
    with errors.check():
        finite(cfg.probe.shift, "probe.shift")
    if graph is None or n is None:
        errors.raise_any()
        return None
    checked, before = {}, len(errors.messages)
    models = [network_model] * len(cfg.agents)  # float64, for the starting weights' linearisations
    for i, agent in enumerate(cfg.agents):
        if agent.dynamics is None:
            continue
        with errors.check():
            key = repr(agent.dynamics)
            if key not in checked:
                model, *dims = checked_dynamics(agent.dynamics, f"agents.{i + 1}.dynamics")
                checked[key] = model, tuple(dims)
            models[i] = checked[key][0]
            if checked[key][1] != (n, m):
                raise ConfigError(
                    f"agents.{i + 1}.dynamics: {agent.dynamics.kind!r} has n = {checked[key][1][0]} "
                    f"states and m = {checked[key][1][1]} inputs, the network's model "
                    f"{cfg.dynamics.kind!r} n = {n}, m = {m}; every agent of a network needs the "
                    f"same n and m"
                )
    if len(errors.messages) > before:  # the agents' other checks assume one n and m
        errors.raise_any()
    sizes: dict = {}  # agents of the same basis and support size: one check (N agents, few kinds)
    resolved = [_validate_agent(cfg, i, agent, graph, n, m, models[i], errors, sizes)
                for i, agent in enumerate(cfg.agents)]
    errors.raise_any()
    basis_sizes, critic_weights, actor_weights = (tuple(column) for column in zip(*resolved, strict=True))
    check_extrapolation_config(cfg, basis_sizes, n)
    check_network_config(cfg)
    plan = Plan(graph, n, m, basis_sizes, critic_weights, actor_weights)
    _remember(cfg, plan)
    return plan


def _validate_run_fields(cfg) -> None:
    if not 0 <= cfg.seed < 2**64:
        raise ConfigError(f"seed: must be an integer in [0, 2**64), got {cfg.seed}")
    if not cfg.name or any(c in cfg.name for c in "/\\") or cfg.name in (".", ".."):
        raise ConfigError(
            f"name: must be a non-empty file name without path separators (it names the run "
            f"directory), got {cfg.name!r}"
        )
    import torch

    try:
        torch.device(cfg.device)
    except (RuntimeError, ValueError):
        raise ConfigError(f"device: not a torch device, got {cfg.device!r}; e.g. cpu, cuda, "
                          f"cuda:1") from None


def _validate_scenarios(cfg) -> None:
    if cfg.log.every < 1:
        raise ConfigError(f"log.every: must be a number of records >= 1, got {cfg.log.every}")
    sc = cfg.scenarios
    if not 1 <= sc.count <= MAX_SCENARIOS:
        raise ConfigError(f"scenarios.count: must lie in [1, {MAX_SCENARIOS}] (1: the configured "
                          f"scenario alone), got {sc.count}")
    if sc.initial_state not in SCENARIO_DRAWS:
        raise ConfigError(f"scenarios.initial_state: unknown {sc.initial_state!r}; valid: "
                          f"{', '.join(SCENARIO_DRAWS)}")
    positive(sc.spread, "scenarios.spread", allow_zero=True)
    if sc.seed < 0:
        raise ConfigError(f"scenarios.seed: must be a non-negative integer, got {sc.seed}")
    if cfg.seed + sc.count - 1 >= 2**64:
        raise ConfigError(f"scenarios.count: the identifier seeds seed + b of scenarios "
                          f"b < {sc.count} must stay below 2**64; lower seed ({cfg.seed})")
    positive(sc.consensus_tolerance, "scenarios.consensus_tolerance")


def _checked_basis(basis, n_blocks: int, n: int, where: str, sizes: dict) -> tuple:
    """:func:`aci.basis.checked_basis` ``(module, M)``, once per basis config and support size
    (``sizes`` holds the checked ones, shared read-only by the agents of that kind; a failing
    check is not kept, so every agent that has it reports it)."""
    key = (repr(basis), n_blocks)
    if key not in sizes:
        sizes[key] = checked_basis(basis, n_blocks, n, where)
    return sizes[key]


def _validate_agent(cfg, i, agent, graph, n, m, model, errors: Errors, sizes: dict) -> tuple:
    """Agent i's checks; returns ``(M_i, critic weights, actor weights)``, None for what failed."""
    where = f"agents.{i + 1}"
    with errors.check():
        x0 = as_array(agent.x0, f"{where}.x0", 1)
        if x0.shape != (n,):
            raise ConfigError(f"{where}.x0: expected {n} entries (the state size), got {x0.size}")
    with errors.check():
        spd_matrix(agent.Q, n, f"{where}.Q")
    with errors.check():
        spd_matrix(agent.R, m, f"{where}.R")
    with errors.check():
        if not isinstance(agent.Q_neighbours, dict):
            raise ConfigError(f"{where}.Q_neighbours: expected a mapping agent -> matrix, got "
                              f"{agent.Q_neighbours!r}")
        hood = [j + 1 for j in graph.in_neighbours(i)]
        for j, q in agent.Q_neighbours.items():
            with errors.check():
                if isinstance(j, bool) or not isinstance(j, int) or j not in hood:
                    raise ConfigError(
                        f"{where}.Q_neighbours: key {j!r} is not an in-neighbour of agent "
                        f"{i + 1}; its in-neighbours are {hood}"
                    )
                spd_matrix(q, n, f"{where}.Q_neighbours.{j}")
    c, a = agent.critic, agent.actor
    for value, name, kw in ((c.eta_c, "critic.eta_c", {}), (c.nu, "critic.nu", {}),
                            (c.initial_gain, "critic.initial_gain", {}),
                            (c.reset_floor, "critic.reset_floor", {"allow_zero": True}),
                            (a.eta_a, "actor.eta_a", {}),
                            (a.eta_a1, "actor.eta_a1", {"allow_zero": True}),
                            (a.bound, "actor.bound", {"allow_inf": True})):
        with errors.check():
            positive(value, f"{where}.{name}", **kw)
    with errors.check():
        if not 0 <= c.forgetting < 1:
            raise ConfigError(f"{where}.critic.forgetting: must lie in [0, 1), got {c.forgetting}")
    with errors.check():
        positive(c.reset_every, f"{where}.critic.reset_every")
        step = cfg.solver.step_size
        ratio = c.reset_every / step if is_number(step) and step > 0 else 1.0
        # only a reset that can happen needs the step grid
        if c.reset_floor > 0 and (abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio)
                                  or round(ratio) < 1):
            raise ConfigError(
                f"{where}.critic.reset_every: must be a whole multiple of solver.step_size "
                f"({cfg.solver.step_size:g}), got {c.reset_every:g}; the reset runs on the step "
                f"grid")
    with errors.check():
        check_gain_config(cfg, c, a, where)
    with errors.check():
        if c.reset_floor >= c.initial_gain:
            raise ConfigError(
                f"{where}.critic.reset_floor: must be below initial_gain ({c.initial_gain:g}), "
                f"got {c.reset_floor:g}"
            )
    module = n_basis = None
    with errors.check():
        module, n_basis = _checked_basis(agent.basis, len(graph.support(i)), n, f"{where}.basis", sizes)
    if n_basis is None:
        return None, None, None
    return (n_basis, *check_initial_weights(cfg, graph, i, errors, model=model, basis=module))
