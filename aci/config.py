"""Experiment configuration: frozen dataclasses loaded from YAML, validated once, here.

A YAML file mirrors :class:`ExperimentConfig`. Per-agent settings live under ``agents``, a
mapping from the agent's number (1..N, as in the paper) to an :class:`AgentConfig`; keys under
``agent_defaults`` apply to every agent unless the agent sets them. Matrices are nested lists, or
a scalar meaning that multiple of the identity.

Every check happens in :func:`load_config` / :func:`from_dict`; an error is a :class:`ConfigError`
that names the field, the bad value and what would be valid. Code after the boundary assumes a
valid config. This module holds the schema and the loading; the checks that need a concept's
code (a graph, a model, a basis) are that concept's, run in one pass by :func:`aci.validate.validate`
(docs/architecture.md).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import Any

import yaml

from .network_config import NetworkConfig
from .raw import (
    apply_overrides,
    apply_settings,
    build_dataclass,
    load_raw,
    merge,
    python_objects,
    set_in,
    to_plain,
    yaml_data,
)
from .values import ConfigError, format_config_error, matrix, probe_amplitudes, spd_matrix, weights_vector
from .values import Errors as _Errors

__all__ = ["ConfigError", "ExperimentConfig", "apply_overrides", "apply_settings", "format_config_error",
           "from_dict", "load_config", "load_raw", "matrix", "probe_amplitudes", "spd_matrix",
           "weights_vector"]


# ---------------------------------------------------------------------------- the dataclasses
@dataclass(frozen=True)
class GraphConfig:
    """The pinned digraph (docs/method.md#graph)."""

    adjacency: list = field(default_factory=lambda: [[0.0]])
    """``a_ij`` (N x N): row ``i`` hears column ``j``; zero diagonal. From Python also a NumPy
    array or a ``networkx.DiGraph`` (an edge ``j -> i``: ``i`` hears ``j``, ``a_ij`` its
    ``weight``; the agents in sorted node order)."""
    pinning: list = field(default_factory=lambda: [1.0])
    """Pinning gains ``a_i0`` (N)."""


@dataclass(frozen=True)
class DynamicsConfig:
    """The agents' true dynamics (the plant), :mod:`aci.dynamics`.

    The network's model; an agent's own ``dynamics`` block overrides it for that agent (same n
    and m). Checked at load time: the class, the shapes of ``drift`` and ``input_gain``, their
    finiteness and ``drift(0) = 0`` (:func:`aci.dynamics.check_dynamics`).
    """

    kind: str = "paper"
    """``paper`` (docs/method.md#agent), ``linear``, another key of :data:`aci.dynamics.DYNAMICS`, or
    a user class ``"module:Class"`` (a :class:`aci.dynamics.ControlAffine` subclass). From Python
    also the class itself, an instance, or a pair ``(drift, input_gain)`` of functions
    (:class:`aci.dynamics.FunctionDynamics`; docs/extending.md#python-objects)."""
    A: Any = None
    """``linear`` only: ``A`` (n x n)."""
    B: Any = None
    """``linear`` only: ``B`` (n x m)."""
    options: dict | None = None
    """Keyword arguments of the model's class, ``Class(**options)``."""


@dataclass(frozen=True)
class IdentifierConfig:
    """The DNN state-derivative estimator with RISE feedback (docs/method.md#identifier)."""

    kind: str = "dnn"
    """``dnn`` (the paper's identifier), ``exact`` (true drift; for ablations and tests) or
    ``concurrent`` (``Y(x) theta_hat`` learnt from a history stack; docs/method.md#extrapolation)."""
    n_hidden: int = 5
    """``M_f``, hidden units."""
    k_f: float = 600.0
    """``k_f``, the RISE feedback gain on ``xtilde_i(t) - xtilde_i(0)``."""
    alpha_f: float = 300.0
    """``alpha_f`` in ``v_i' = (k_f alpha_f + gamma_f) xtilde_i + beta_1f sgn(xtilde_i)``."""
    gamma_f: float = 5.0
    """``gamma_f`` in the same law."""
    beta_1f: float = 0.2
    """``beta_1f``, the gain of the ``sgn`` term in the same law."""
    gamma_wf: float = 0.1
    """``Gamma_wf = gamma_wf I``."""
    gamma_vf: float = 0.1
    """``Gamma_vf = gamma_vf I`` (not given by the paper)."""
    weight_bound: float = math.inf
    """Projection bound on the Frobenius norm of each identifier weight matrix."""
    init_range: float = 1.0
    """Initial identifier weights uniform in ``[-init_range, init_range]``."""
    gain: float = 10.0
    """``concurrent``: ``k``, the feedback gain on ``xtilde``."""
    gamma_theta: float = 20.0
    """``concurrent``: ``Gamma_theta = gamma_theta I``."""
    k_theta: float = 30.0
    """``concurrent``: the weight of the history stack's term."""
    stack_size: int = 30
    """``concurrent``: ``M``, entries in the history stack."""
    window: float = 0.1
    """``concurrent``: ``Delta`` (s), the integration window of each stack entry; a whole
    multiple of ``solver.step_size``."""
    initial_parameters: Any = 0.0
    """``concurrent``: ``theta_hat(0)``, a scalar or a list of ``p`` numbers (paper: 4, linear:
    n^2, the rows of A)."""
    ready_eigenvalue: float = 0.0
    """``concurrent``: extrapolation uses an agent's model only once its stack is full and
    ``lambda_min(sum_j Yint_j' Yint_j)`` is at least this (0: full is enough). Until then the
    agent keeps its policy (its critic is set to its actor's weights)."""
    parameter_update: str = "gradient"
    """``concurrent``: how ``theta_hat`` learns from the stack. ``gradient``: the law of docs/method.md#extrapolation
    (its rate ``k_theta gamma_theta lambda_min / M``, slow where a damped transient leaves the
    stack nearly singular). ``authors``: the authors' code (no ``Gamma_theta Y' xtilde`` term, the
    stack's sum over the filled entries divided by their number, the entries read as window means;
    :class:`aci.identifier.ConcurrentIdentifier`). ``least_squares``: at every window end
    ``theta_hat`` is set to the stack's least-squares solution and holds between window ends
    (docs/method.md#extrapolation)."""


@dataclass(frozen=True)
class BasisConfig:
    """The critic's basis ``sigma_i(E_i)`` for one agent (:mod:`aci.basis`).

    Fields a kind does not use must stay unset (``null``); ``cross_terms`` is ignored by ``mlp``
    and user classes.
    """

    kind: str = "quadratic"
    """``quadratic``, ``polynomial``, ``mlp`` (:data:`aci.basis.BASES`), or a user class
    ``"module:Class"``; from Python also the class itself or an ``nn.Module`` instance."""
    cross_terms: bool = True
    """``quadratic``, ``polynomial``: include products between different agents' errors."""
    degree: int | None = None
    """``polynomial``: highest total degree (>= 2); monomials of degree 2..degree."""
    hidden: list | None = None
    """``mlp``: hidden widths, e.g. ``[16, 16]``; the last one is the number of features."""
    activation: str | None = None
    """``mlp``: ``softplus`` (default), ``tanh``, ``sigmoid``, ``silu`` or ``gelu``."""
    seed: int | None = None
    """``mlp``: seeds the fixed hidden layers (default 0; the same for every agent)."""
    options: dict | None = None
    """User class: keyword arguments, ``Class(n_blocks, n_states, **options)``."""
    support: Any = "neighbourhood"
    """The agents whose errors make up ``E_i`` (docs/method.md#critic-support): ``neighbourhood``
    (``{i} | N_i``, the paper's), ``extended`` (every agent with a directed path to ``i``, and
    ``i``) or a number of hops ``h >= 1`` (the agents within ``h`` hops upstream; 1 is the
    neighbourhood)."""


@dataclass(frozen=True)
class CriticConfig:
    """Least-squares critic with forgetting (docs/method.md#critic-and-actor)."""

    eta_c: float = 20.0
    """``eta_c`` (the paper's ``phi_c``)."""
    nu: float = 0.005
    """Normalisation gain ``nu``."""
    forgetting: float = 0.0
    """Forgetting factor ``lambda`` in ``[0, 1)``."""
    initial_gain: float = 5000.0
    """``gamma(0) = initial_gain * I``."""
    reset_floor: float = 0.0
    """Gain reset: ``gamma <- gamma(0)`` when ``lambda_min(gamma) < reset_floor`` (0: off)."""
    reset_every: float = 0.01
    """Seconds between two checks of the gain reset, a whole number of ``solver.step_size``
    steps (from ``t = 0``, on the step grid). The reset is state-triggered, so this interval is
    part of the algorithm: changing it changes the results. It is independent of
    ``solver.record_every``."""
    initial_weights: Any = 1.0
    """``Wc(0)``: a scalar for every entry, a list of length ``M_i``, ``lqr`` (the value of the
    agent's LQR problem at the origin, a deviation from the paper), ``cooperative`` (the cooperative
    regulator's ``c / (d_i + a_i0) P_i``, also a deviation), ``nash`` (the agent's value in the Nash
    equilibrium of the network linearised at the origin, projected onto its basis; quadratic or
    polynomial bases; also a deviation), ``{own: [...]}`` (the own-error block's quadratic
    weights, the rest 0): :mod:`aci.admissible`; or ``{from_run: DIR}`` (a warm start: the
    agent's final weights in the run in ``DIR``, scenario 0, or ``{from_run: DIR, scenario: k}``;
    the agent's basis must match the run's: :mod:`aci.warm_start`)."""
    eta_c2: float = 0.0
    """Extrapolation's ``flow`` update: gain of the points' term (the authors' ``eta_c2``)."""
    gain_law: str = "seed"
    """``seed`` (section 4's law, with the points' term when extrapolating); the authors' laws
    ``authors_2016`` (their single-agent code: no points' term) and ``authors_2018`` (their
    network code: the points' sum inside, no gain factors); or ``scaled_forgetting`` (the specification's
    line with ``eta_c``, ``eta_c2`` factors, not the authors' code). All but ``seed`` grow at rate
    ``beta``, normalise by ``rho^2``, freeze while ``||gamma|| > gamma_bar`` and need no reset
    (:meth:`aci.critic.Critic.extrapolated_derivatives`). Only with extrapolation's ``flow``
    update."""
    beta: float = 0.0
    """The gain's growth rate, 1/s, of every ``gain_law`` but ``seed`` (not section 4's
    forgetting factor)."""
    gamma_bar: float = math.inf
    """Every ``gain_law`` but ``seed``: the gain freezes while its spectral norm exceeds this."""


@dataclass(frozen=True)
class ActorConfig:
    """Actor update (docs/method.md#critic-and-actor)."""

    eta_a: float = 10.0
    """``eta_a`` (the paper's ``phi_a2``)."""
    eta_a1: float = 0.0
    """Bhasin et al.'s optional extra term (0: off, as in the paper)."""
    bound: float = math.inf
    """Projection bound on ``||Wa||``."""
    eta_a2: float = 0.0
    """Extrapolation's ``flow`` update: leakage ``-eta_a2 Wa`` (the authors' ``eta_a2``)."""
    initial_weights: Any = 1.0
    """``Wa(0)``: as ``critic.initial_weights``."""


@dataclass(frozen=True)
class AgentConfig:
    """One agent: initial state, cost, basis, critic and actor."""

    x0: Any = None
    """Initial state ``x_i(0)`` (n); required."""
    Q: Any = 1.0
    """``Q_ii`` (n x n), symmetric positive definite."""
    Q_neighbours: dict = field(default_factory=dict)
    """``{j: Q_ij}`` for in-neighbours ``j`` (agent numbers); missing ones are zero."""
    R: Any = 1.0
    """``R_i`` (m x m), symmetric positive definite."""
    basis: BasisConfig = field(default_factory=BasisConfig)
    """The critic's features ``sigma_i``."""
    critic: CriticConfig = field(default_factory=CriticConfig)
    """The critic's update law."""
    actor: ActorConfig = field(default_factory=ActorConfig)
    """The actor's update law."""
    dynamics: DynamicsConfig | None = None
    """This agent's model, if not the network's ``dynamics``. A block without ``kind`` is the
    network's model with these fields changed (e.g. other ``options``)."""


@dataclass(frozen=True)
class ProbeConfig:
    """Probing signal for persistence of excitation (:mod:`aci.probe`).

    The defaults are ``configs/five_agents.yaml``'s probe (that file gives agent 2, whose critic
    starts at ``gamma(0) = 5000 I``, amplitude 1).
    """

    amplitude: Any = 0.3
    """A scalar for every agent, or one amplitude per agent (in agent order)."""
    decay: float = 0.0
    """Exponential decay rate of the amplitude, 1/s."""
    off_after: float = 10.0
    """Switched off from this time on, s."""
    shift: float = 1.0
    """Agent ``i`` receives the signal at ``t + shift * i``."""


@dataclass(frozen=True)
class SolverConfig:
    """Time integration (:mod:`aci.solver`).

    The defaults of the method, step, startup layer and duration are ``configs/five_agents.yaml``'s
    (docs/results/stiffness.md).
    """

    method: str = "split_rk4"
    """``split_rk4`` (:mod:`aci.split`), ``rk4_fused`` (torchdiffeq's ``rk4`` as one compiled
    step, :class:`aci.solvers.rk4_fused.FusedRK4`) or a fixed-grid torchdiffeq method (``rk4``, ...)."""
    step_size: float = 5e-4
    """``dt``, the fixed integration step, s."""
    duration: float = 30.0
    """Simulated time, s. ``python -m aci.train --resume DIR --extend SECONDS`` lengthens a
    finished run by SECONDS, bitwise as if it had been that long."""
    record_every: float = 0.01
    """Interval of the saved trajectory; a multiple of ``step_size``. Only observes: the results
    do not depend on it (events such as the gain reset have intervals of their own)."""
    chunk: float = 1.0
    """Interval between progress updates, logs and checkpoints; a multiple of ``record_every``."""
    compile: bool | str = "auto"
    """``torch.compile`` the right-hand side or split step: ``true``, ``false`` or ``auto``
    (compile when the run has more steps than :data:`aci.experiment.COMPILE_THRESHOLD_STEPS`,
    where the compile pays for itself; the choice and its reason are logged)."""
    divergence_bound: float = 1e6
    """A scenario whose ``|x|`` exceeds this, whose state is non-finite or whose critic gain
    ``gamma_i`` is no longer positive definite, has diverged."""
    startup_duration: float = 0.02
    """The first seconds, integrated at ``step_size / startup_substeps`` (a multiple of
    ``step_size``; 0: none). At the start the critic collapses the initial Bellman error and
    the identifier's RISE loop settles, both within milliseconds: there the splitting error of
    ``split_rk4`` is largest, and without forgetting the critic keeps it (docs/results/stiffness.md)."""
    startup_substeps: int = 16
    """Steps per ``step_size`` during ``startup_duration`` (a compiled run integrates them
    through its main step's compiled loop, the step size being an input of it; see
    :func:`aci.solver.run_simulation`)."""
    checkpoint_every: int = 5
    """Write ``checkpoint.pt`` every this many chunks (0: only at the end, on divergence and on
    Ctrl-C or SIGTERM); ``python -m aci.train --resume RUN_DIR`` continues from it."""


@dataclass(frozen=True)
class LogConfig:
    """TensorBoard logging of a run (:mod:`aci.logger`); written between chunks."""

    tensorboard: bool = True
    """Write an event file into the run directory."""
    every: int = 3
    """Log every this many records (3: every 30 ms at the default ``solver.record_every``, the
    default 30 s in 1001 points per tag, as many as TensorBoard shows by default). The global step
    is simulated time in milliseconds, microseconds when ``solver.record_every`` is not a whole
    number of milliseconds (:func:`aci.logger.step_unit`), whatever ``every`` is."""


@dataclass(frozen=True)
class RecordConfig:
    """What the run directory keeps of each record (:mod:`aci.records`, docs/guide.md#recording).

    Every agent's first and last record (states, weights, costs) are kept whatever this says: the
    gauge, warm starts and ``aci.check`` read them. The defaults keep every record of every agent of
    a network of up to :data:`aci.records.AUTO_ALL_AGENTS` agents, as ``trajectory.npz`` always did;
    above that, quantiles over the agents and the full records of ``sample`` agents.
    """

    agents: str | list = "auto"
    """Agents whose every quantity is kept at every record: ``all``, a list of agent numbers (from
    1), or ``auto``: ``all`` up to :data:`aci.records.AUTO_ALL_AGENTS` agents, else ``sample``
    agents spread evenly over the agent numbers (the first and the last among them). TensorBoard's
    per-agent tags are these agents' (:mod:`aci.logger`)."""
    sample: int = 8
    """How many agents ``agents: auto`` keeps in full on a network of more than
    :data:`aci.records.AUTO_ALL_AGENTS` agents."""
    statistics: bool | str = "auto"
    """Quantiles over the agents, at every record and per scenario, of ``||x_i||``, ``||e_i||``,
    ``|delta_i|``, ``||x_i - xhat_i||``, ``||theta_hat_i - theta*||`` (where known) and the weight
    changes since the previous record ``||Wc_i(t_k) - Wc_i(t_k-1)||`` and
    ``||Wa_i(t_k) - Wa_i(t_k-1)||``: ``true``, ``false`` or ``auto`` (when ``agents`` does not
    keep every agent)."""
    quantiles: list = field(default_factory=lambda: [0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0])
    """The quantiles of ``statistics``, each in ``[0, 1]`` (0: the smallest agent's value, 1: the
    largest); the figures draw bands between the outermost pairs and the median."""


@dataclass(frozen=True)
class ExtrapolationConfig:
    """Bellman-error extrapolation at hypothetical network states (:mod:`aci.extrapolation`).

    Off by default: the paper's method learns on the trajectory only, with the probe.
    """

    enabled: bool = False
    """Evaluate the Bellman error at ``n_points`` hypothetical states per scenario too."""
    points: str = "around_state"
    """``around_state`` (``x(t) + box * xi``, redrawn every ``redraw_every``) or ``fixed``
    (``box * xi``, drawn once), ``xi`` uniform in ``[-1, 1]`` per component; or ``grid``
    (``box * xi``, ``xi`` the nodes of a regular grid on ``[-1, 1]`` in each of the ``N n``
    components, ``n_points = g^(N n)``: 25 with ``box: 2`` is the authors' 5 x 5 grid on
    ``[-2, 2]^2``)."""
    n_points: int = 50
    """``P``, points per scenario, shared by its agents."""
    box: float = 1.0
    """``s``: half-width of the draws, in state units."""
    redraw_every: float = 0.1
    """Seconds between redraws and least-squares evaluations; a whole number of steps."""
    update: str = "evaluation"
    """``evaluation``: at every redraw each critic is the least-squares fit of the Bellman error
    at the points (policy evaluation), and the actor follows; ``flow``: the authors' laws with
    ``critic.eta_c2``, ``critic.gain_law`` and ``actor.eta_a2`` (an RK4 method)."""
    seed: int = 0
    """Keys the draws with the scenario and the redraw index."""
    ridge: float = 1e-10
    """Relative ridge of the least-squares fit (times ``trace / M_i``)."""
    stability_gate: bool = False
    """``evaluation`` only: move each actor towards its evaluated critic only as far as the
    network's loop linearised at the origin stays stable (a backtracking line search at every
    evaluation, :mod:`aci.stability_gate`); the critic weights then hold the gated target."""
    gate_margin: float = 0.05
    """``stability_gate``: a target may give the linearised loop a largest real part of at
    most ``-gate_margin`` (or no worse than the actors' own weights, where those do worse)."""
    gate_halvings: int = 6
    """``stability_gate``: the steps tried are ``1, 1/2, ..., 2^-gate_halvings`` of the way to
    the critic; none passing, the actor stands still."""
    gate_joint_above: int = 20
    """``stability_gate``: the agents of an SCC of more agents take one common step (docs/method.md#stability-gate)."""
    gate_sparse_above: int = 200
    """``stability_gate``: an SCC of more agents gets its rightmost eigenvalue from a sparse solver (ARPACK)."""


@dataclass(frozen=True)
class ScenariosConfig:
    """A batch of ``count`` independent scenarios, integrated together as one (B, D) state.

    Scenario 0 is the configured run: each agent's ``x0`` and identifier seed ``seed`` (the
    experiment's). Scenario ``b >= 1`` draws its initial states (see ``initial_state``) and seeds
    its identifier's initial weights with ``seed + b``. The summary and figures then report
    statistics across scenarios (docs/guide.md#batches).
    """

    count: int = 1
    """``B``, the number of scenarios; 1 runs the configured scenario alone."""
    initial_state: str = "perturb"
    """How scenarios ``1..B-1`` draw ``x_i(0)``: ``perturb``, the configured ``x0`` plus
    ``U[-spread, spread]`` per component; ``uniform``, ``U[-spread, spread]`` per component."""
    spread: float = 1.0
    """Half-width of the uniform draws, in state units."""
    seed: int = 1
    """Seeds the draws of the initial states (NumPy ``default_rng``)."""
    consensus_tolerance: float = 0.01
    """A scenario reaches consensus when it never diverged and every ``||x_i(T)||`` is below this."""


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment."""

    name: str = "experiment"
    """Names the run directory, ``runs/<name>__<seed>__<time>``; no path separators."""
    seed: int = 0
    """Seeds the identifier's initial weights."""
    dtype: str = "float64"
    """Floating-point type of every tensor: ``float64`` or ``float32``."""
    device: str = "cpu"
    """Torch device, e.g. ``cpu`` or ``cuda`` (``--device`` overrides it)."""
    graph: GraphConfig = field(default_factory=GraphConfig)
    """The communication graph."""
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    """The agents' true dynamics."""
    identifier: IdentifierConfig = field(default_factory=IdentifierConfig)
    """Each agent's state-derivative estimator (the same settings for every agent)."""
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    """The probing signal added to the policy."""
    solver: SolverConfig = field(default_factory=SolverConfig)
    """Time integration, records, chunks and checkpoints."""
    log: LogConfig = field(default_factory=LogConfig)
    """TensorBoard logging."""
    scenarios: ScenariosConfig = field(default_factory=ScenariosConfig)
    """A batch of independent scenarios."""
    extrapolation: ExtrapolationConfig = field(default_factory=ExtrapolationConfig)
    """Learning without a probe: the Bellman error at hypothetical states (off by default)."""
    record: RecordConfig = field(default_factory=RecordConfig)
    """What the run directory keeps of each record (summary statistics over agents, selected
    agents in full)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Messages between the agents and the network's faults (ideal channels by default)."""
    agents: tuple = ()
    """One :class:`AgentConfig` per agent, in agent order."""

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    def agent_dynamics(self) -> list[DynamicsConfig]:
        """Each agent's model: its own ``dynamics`` block, else the network's."""
        return [a.dynamics if a.dynamics is not None else self.dynamics for a in self.agents]

    def to_dict(self) -> dict:
        """Plain data (for YAML); ``agents`` as a mapping from agent number."""
        d = to_plain(self)
        d["agents"] = {i + 1: a for i, a in enumerate(d["agents"])}
        return d

    def to_yaml(self) -> str:
        """The config as YAML; a Python object without a ``module:Class`` name is written as
        ``<not reloadable: ...>``, with a comment saying so (docs/extending.md#python-objects)."""
        data, markers = yaml_data(self.to_dict())
        text = yaml.dump(data, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper), sort_keys=False)
        if markers:
            text = ("# Not reloadable: this config held Python objects that YAML cannot record\n"
                    f"# ({', '.join(sorted(set(markers)))}); to continue or gauge the run, pass the config\n"
                    "# holding them again, e.g. aci.run(cfg, RUN_DIR, resume=True).\n" + text)
        return text


# ---------------------------------------------------------------------------- loading
def from_dict(data: dict) -> ExperimentConfig:
    """Build and validate an :class:`ExperimentConfig` from plain data.

    Independent errors are reported together (one :class:`ConfigError`, one message each). A
    value that an agent inherits from ``agent_defaults`` is reported there, with the agents
    that use it, not as a key of an agent that does not set it.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"the config must be a mapping, got {type(data).__name__}")
    data = copy.deepcopy(python_objects(data))
    errors = _Errors()
    defaults = data.pop("agent_defaults", None) or {}
    agents_raw = data.pop("agents", None)
    if not isinstance(defaults, dict):
        errors.messages.append(f"agent_defaults: expected a mapping, got {defaults!r}")
        defaults = {}
    build_dataclass(AgentConfig, defaults, "agent_defaults", errors)
    cfg = build_dataclass(ExperimentConfig, data, "", errors, extra_keys=("agent_defaults",))
    from .graph import graph_arrays

    n = None
    with errors.check():
        # The graph fixes N, so its shapes are checked before the agents are matched against it.
        n = graph_arrays(cfg.graph)[0].shape[0]
    agents = None
    if n is not None:
        with errors.check():
            agents = _agent_entries(agents_raw, n)
    built = []
    for i, raw in enumerate(agents or []):
        if not isinstance(raw, dict):
            errors.messages.append(f"agents.{i + 1}: expected a mapping of settings (x0, Q, ...), "
                                   f"got {raw!r}")
            agents = None  # nothing to validate the others against
            continue
        build_dataclass(AgentConfig, raw, f"agents.{i + 1}", errors)  # the agent's own keys, as its own
        merged = merge(defaults, raw)
        own_model = merged.get("dynamics")
        if isinstance(own_model, dict) and "kind" not in own_model:
            network_model = data.get("dynamics") or {}
            merged["dynamics"] = merge(network_model if isinstance(network_model, dict) else {},
                                        own_model)
        # The merged entry's errors are those above or agent_defaults' (reported as such).
        built.append(build_dataclass(AgentConfig, merged, f"agents.{i + 1}", _Errors()))
    if agents is None:
        errors.raise_any()
    cfg = dataclasses.replace(cfg, agents=tuple(built))
    from .validate import validate  # the pass over the concept modules, which import torch

    try:
        validate(cfg)
    except ConfigError as err:
        # a block whose kind did not load was checked as the default kind: its errors would mislead
        failed = tuple(m.split(".kind:")[0] + "." for m in errors.messages if re.match(r"^[\w.]+\.kind:", m))
        errors.messages += [m for m in _attribute_to_defaults(err.messages, agents, defaults)
                            if m not in errors.messages and not m.startswith(failed)]
    errors.raise_any()
    return cfg


_AGENT_FIELD = re.compile(r"^agents\.(\d+)\.([\w.]+)(:.*)$", re.S)


def _attribute_to_defaults(messages, agents, defaults) -> list[str]:
    """Messages about ``agents.i.path`` whose value agent i inherits from ``agent_defaults``,
    rewritten as ``agent_defaults.path (used by agents ...)``, once for all those agents."""
    out: dict[str, list[int]] = {}
    for msg in messages:
        match = _AGENT_FIELD.match(msg)
        if match and agents is not None:
            i, path, rest = int(match[1]), match[2], match[3]
            parts = path.split(".")
            if not set_in(agents[i - 1], parts) and set_in(defaults, parts):
                out.setdefault(f"agent_defaults.{path}{{used}}{rest}", []).append(i)
                continue
        out.setdefault(msg, [])
    lines = []
    for msg, users in out.items():
        if "{used}" in msg:
            listed = ", ".join(map(str, users))
            msg = msg.replace("{used}", f" (used by agent{'s' if len(users) > 1 else ''} {listed})")
        lines.append(msg)
    return lines


def _agent_entries(raw, n):
    if raw is None:
        raise ConfigError("agents: missing; give one entry per agent (at least x0)")
    if isinstance(raw, list):
        raw = {i + 1: a for i, a in enumerate(raw)}
    if not isinstance(raw, dict):
        raise ConfigError(f"agents: expected a mapping from agent number to settings, got {raw!r}")
    keys = []
    for k in raw:
        # int(1.5) or int(True) would quietly become agent 1; only whole numbers name an agent.
        if isinstance(k, bool) or not (isinstance(k, int) or (isinstance(k, str) and k.isdigit())):
            raise ConfigError(f"agents: keys are agent numbers 1..{n}, got {k!r}")
        keys.append(int(k))
    if sorted(keys) != list(range(1, n + 1)):
        raise ConfigError(
            f"agents: the graph has {n} agents, so agents must list exactly 1..{n}; got "
            f"{sorted(keys)}"
        )
    by_number = {int(k): v if v is not None else {} for k, v in raw.items()}
    return [by_number[i] for i in range(1, n + 1)]


def load_config(path, overrides: list[str] | None = None) -> ExperimentConfig:
    """Load, override and validate a YAML config."""
    return from_dict(apply_overrides(load_raw(path), overrides or []))


# ---------------------------------------------------------------------------- validation
def agent_dynamics(cfg: ExperimentConfig) -> list[DynamicsConfig]:
    """Each agent's model: its own ``dynamics`` block, else the network's
    (:meth:`ExperimentConfig.agent_dynamics`)."""
    return cfg.agent_dynamics()


