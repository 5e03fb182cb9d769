"""Experiment configuration: frozen dataclasses loaded from YAML, validated once, here.

A YAML file mirrors :class:`ExperimentConfig`. Per-agent settings live under ``agents``, a
mapping from the agent's number (1..N, as in the paper) to an :class:`AgentConfig`; keys under
``agent_defaults`` apply to every agent unless the agent sets them. Matrices are nested lists, or
a scalar meaning that multiple of the identity.

Every check happens in :func:`load_config` / :func:`from_dict`; an error is a :class:`ConfigError`
that names the field, the bad value and what would be valid. Code after the boundary assumes a
valid config.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml


class ConfigError(ValueError):
    """An invalid configuration. Each message names the field and what is wrong.

    One error carries one message; a config with several independent errors raises one
    ``ConfigError`` whose ``messages`` lists them all (its text is one message per line), so that
    a user fixes them in one round, not one per run.
    """

    def __init__(self, *messages: str):
        self.messages = [m for msg in messages for m in str(msg).split("\n") if m]
        super().__init__("\n".join(self.messages))


def format_config_error(err: ConfigError, prog: str) -> str:
    """``prog: invalid config: ...``, one line per independent error."""
    if len(err.messages) == 1:
        return f"{prog}: invalid config: {err.messages[0]}"
    return f"{prog}: invalid config ({len(err.messages)} errors):\n" + "\n".join(
        f"  {m}" for m in err.messages)


class _Errors:
    """Collects the :class:`ConfigError` messages of independent checks.

    ``with errors.check(): ...`` runs one check and keeps its messages; later checks still run.
    ``raise_any()`` raises them all as one :class:`ConfigError`.
    """

    def __init__(self):
        self.messages: list[str] = []

    @contextlib.contextmanager
    def check(self):
        try:
            yield
        except ConfigError as err:
            self.messages.extend(m for m in err.messages if m not in self.messages)

    def __bool__(self) -> bool:
        return bool(self.messages)

    def raise_any(self) -> None:
        if self.messages:
            raise ConfigError(*self.messages)


MAX_SCENARIOS = 1_000_000
"""Scenarios per batch: a bound that catches a typo before it allocates the batch."""
MAX_HIDDEN = 1000
"""Hidden units per identifier: far beyond any use for these agents, and far below sizes that
exhaust memory or overflow torch's size arguments."""


# ---------------------------------------------------------------------------- the dataclasses
@dataclass(frozen=True)
class GraphConfig:
    """The pinned digraph (docs/method.md#graph)."""

    adjacency: list = field(default_factory=lambda: [[0.0]])
    """``a_ij`` (N x N): row ``i`` hears column ``j``; zero diagonal."""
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
    a user class ``"module:Class"`` (a :class:`aci.dynamics.ControlAffine` subclass)."""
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
    ``"module:Class"``."""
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
    polynomial bases; also a deviation) or ``{own: [...]}`` (the own-error block's quadratic
    weights, the rest 0): :mod:`aci.admissible`."""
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
    step, :class:`aci.solver.FusedRK4`) or a fixed-grid torchdiffeq method (``rk4``, ...)."""
    step_size: float = 5e-4
    """``dt``, the fixed integration step, s."""
    duration: float = 30.0
    """Simulated time, s."""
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


SCENARIO_DRAWS = ("perturb", "uniform")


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
    agents: tuple = ()
    """One :class:`AgentConfig` per agent, in agent order."""

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    def to_dict(self) -> dict:
        """Plain data (for YAML); ``agents`` as a mapping from agent number."""
        d = _to_plain(self)
        d["agents"] = {i + 1: a for i, a in enumerate(d["agents"])}
        return d

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


# ---------------------------------------------------------------------------- loading
def _to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and math.isinf(obj):
        return ".inf" if obj > 0 else "-.inf"
    return obj


def _is_dataclass_type(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value, tp, where):
    """Convert a YAML scalar to the declared type, or raise ConfigError."""
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and value.strip().lower() in (".inf", "inf", "infinity"):
            return math.inf
        if isinstance(value, str):
            # PyYAML follows YAML 1.1, which reads 1e-3 (no dot) as a string.
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(f"{where}: {value} is too large for a float") from None
        if math.isnan(value):
            raise ConfigError(f"{where}: NaN is not a valid value")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def _build(cls, data, where, errors: _Errors | None = None):
    """``cls`` from a mapping, each value coerced to its field's type.

    With ``errors``, the messages go there and the result keeps the defaults of the fields in
    error (so that the rest can still be validated); without, they are raised together.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        message = f"{where or 'config'}: expected a mapping, got {data!r}"
        if errors is None:
            raise ConfigError(message)
        errors.messages.append(message)
        return cls()
    fields = {f.name: f for f in dataclasses.fields(cls)}
    collect = errors is not None
    errors = _Errors() if errors is None else errors
    # agent_defaults is read by from_dict before the rest reaches here, but is valid all the same
    valid = [*fields, "agent_defaults"] if cls is ExperimentConfig else list(fields)
    errors.messages += [f"unknown key {k!r} in {where or 'the config'}; valid keys: "
                        f"{', '.join(valid)}" for k in data if k not in fields]
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        if name not in fields:
            continue
        tp = hints[name]
        sub = f"{where}.{name}" if where else name
        optional = _optional_dataclass(tp)
        with errors.check():
            if _is_dataclass_type(tp):
                kwargs[name] = _build(tp, value, sub, errors if collect else None)
            elif optional is not None and value is not None:
                kwargs[name] = _build(optional, value, sub, errors if collect else None)
            elif tp in (bool, int, float, str):
                kwargs[name] = _coerce(value, tp, sub)
            else:
                kwargs[name] = copy.deepcopy(value)
    if not collect:
        errors.raise_any()
    return cls(**kwargs)


def _optional_dataclass(tp):
    """``D`` for a field typed ``D | None`` with ``D`` a dataclass, else None."""
    args = typing.get_args(tp)
    if len(args) == 2 and type(None) in args:
        inner = next(a for a in args if a is not type(None))
        if _is_dataclass_type(inner):
            return inner
    return None


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "Q_neighbours":
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def from_dict(data: dict) -> ExperimentConfig:
    """Build and validate an :class:`ExperimentConfig` from plain data.

    Independent errors are reported together (one :class:`ConfigError`, one message each). A
    value that an agent inherits from ``agent_defaults`` is reported there, with the agents
    that use it, not as a key of an agent that does not set it.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"the config must be a mapping, got {type(data).__name__}")
    data = copy.deepcopy(data)
    errors = _Errors()
    defaults = data.pop("agent_defaults", None) or {}
    agents_raw = data.pop("agents", None)
    if not isinstance(defaults, dict):
        errors.messages.append(f"agent_defaults: expected a mapping, got {defaults!r}")
        defaults = {}
    _build(AgentConfig, defaults, "agent_defaults", errors)
    cfg = _build(ExperimentConfig, data, "", errors)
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
        _build(AgentConfig, raw, f"agents.{i + 1}", errors)  # the agent's own keys, as its own
        merged = _merge(defaults, raw)
        own_model = merged.get("dynamics")
        if isinstance(own_model, dict) and "kind" not in own_model:
            network_model = data.get("dynamics") or {}
            merged["dynamics"] = _merge(network_model if isinstance(network_model, dict) else {},
                                        own_model)
        # The merged entry's errors are those above or agent_defaults' (reported as such).
        built.append(_build(AgentConfig, merged, f"agents.{i + 1}", _Errors()))
    if agents is None:
        errors.raise_any()
    cfg = dataclasses.replace(cfg, agents=tuple(built))
    try:
        validate(cfg)
    except ConfigError as err:
        errors.messages += [m for m in _attribute_to_defaults(err.messages, agents, defaults)
                            if m not in errors.messages]
    errors.raise_any()
    return cfg


_AGENT_FIELD = re.compile(r"^agents\.(\d+)\.([\w.]+)(:.*)$", re.S)


def _set_in(raw, parts) -> bool:
    """Whether the dotted path ``parts`` (or a leaf on its way) is set in the raw mapping."""
    node = raw
    for p in parts:
        if not isinstance(node, dict):
            return True  # a leaf value on the way: the path's value comes from here
        key = _key(node, p)
        if key not in node:
            return False
        node = node[key]
    return True


def _attribute_to_defaults(messages, agents, defaults) -> list[str]:
    """Messages about ``agents.i.path`` whose value agent i inherits from ``agent_defaults``,
    rewritten as ``agent_defaults.path (used by agents ...)``, once for all those agents."""
    out: dict[str, list[int]] = {}
    for msg in messages:
        match = _AGENT_FIELD.match(msg)
        if match and agents is not None:
            i, path, rest = int(match[1]), match[2], match[3]
            parts = path.split(".")
            if not _set_in(agents[i - 1], parts) and _set_in(defaults, parts):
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


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``a.b.c=value`` overrides (value parsed as YAML) to raw config data.

    Every malformed override is reported, together, as a :class:`ConfigError`.
    """
    errors = _Errors()
    settings = []
    for item in overrides:
        with errors.check():
            if "=" not in item:
                raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. solver.step_size=1e-3")
            key, text = item.split("=", 1)
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError as err:
                raise ConfigError(f"--set {item!r}: the value {text!r} is not valid YAML "
                                  f"({_yaml_problem(err)}); quote a string, close brackets: "
                                  f"e.g. [1, 2]") from None
            settings.append((key, value))
    errors.raise_any()
    return apply_settings(data, settings)


def apply_settings(data: dict, settings) -> dict:
    """Set dotted keys to values (``{"solver.duration": 2.0}`` or pairs) in raw config data.

    The Python form of ``--set``: values are Python objects, not YAML text. A new key that is a
    number (``agents.5.Q_neighbours.2``) is the integer, as YAML would read it in a file.
    """
    data = copy.deepcopy(data)
    items = settings.items() if isinstance(settings, dict) else settings
    errors = _Errors()
    for key, value in items:
        with errors.check():
            if not isinstance(key, str) or not key.strip():
                raise ConfigError(f"override {key!r}: expected a dotted key such as solver.step_size")
            node = data
            parts = key.strip().split(".")
            for part in parts[:-1]:
                k = _key(node, part)
                if node.get(k) is None:
                    node[k] = {}
                node = node[k]
                if not isinstance(node, dict):
                    raise ConfigError(f"--set {key}: {part!r} is not a section")
            node[_key(node, parts[-1])] = copy.deepcopy(value)
    errors.raise_any()
    return data


def _key(node, part):
    """The key of ``node`` that the dotted-path part ``part`` names: an existing key as written,
    else a whole number as an int (YAML reads the key ``2:`` of a file as the integer 2)."""
    if part in node:
        return part
    if part.isdigit():
        return int(part)
    return part


def _yaml_problem(err: yaml.YAMLError) -> str:
    """PyYAML's error without its ``"<unicode string>"`` source lines: the problem and where."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err).splitlines()[0]
    context = getattr(err, "context", None)
    text = f"{context}, {problem}" if context else problem
    if mark is not None:
        text += f" at line {mark.line + 1}, column {mark.column + 1}"
    return text


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, except that a key given twice in one mapping is an error.

    PyYAML keeps the last value silently, so a setting edited in one place and left in another
    would quietly lose the edit.
    """

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor`, expanded by PyYAML
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: construct_mapping reports it
                break
            if duplicate:
                raise ConfigError(
                    f"line {key_node.start_mark.line + 1}: the key {key!r} appears twice in one "
                    f"mapping (first on line {seen[key] + 1}); keep one"
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def load_raw(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)  # noqa: S506 - a safe loader
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{path}{at}: not valid YAML: {_yaml_problem(err)}") from None
    return data or {}


def load_config(path, overrides: list[str] | None = None) -> ExperimentConfig:
    """Load, override and validate a YAML config."""
    return from_dict(apply_overrides(load_raw(path), overrides or []))


# ---------------------------------------------------------------------------- validation
def dynamics_dimensions(d: DynamicsConfig, where: str = "dynamics") -> tuple[int, int]:
    """``(n, m)`` of the configured model, after building and checking it
    (:func:`aci.dynamics.build_dynamics`, :func:`aci.dynamics.check_dynamics`)."""
    from .dynamics import DynamicsError, build_dynamics, check_dynamics

    if d.kind == "linear":
        A = _array(d.A, f"{where}.A", ndim=2)
        B = _array(d.B, f"{where}.B", ndim=2)
        if A.shape[0] != A.shape[1] or A.shape[0] == 0:
            raise ConfigError(f"{where}.A: must be square n x n with n >= 1, got shape {A.shape}")
        if B.shape[0] != A.shape[0]:
            raise ConfigError(f"{where}.B: must have {A.shape[0]} rows (n, as A), got {B.shape}")
        if B.shape[1] == 0:
            raise ConfigError(f"{where}.B: needs at least one column (one input), got {B.shape}")
    elif d.A is not None or d.B is not None:
        raise ConfigError(f"{where}: A and B are only for kind: linear; give the parameters of "
                          f"{d.kind!r} under options")
    try:
        return check_dynamics(build_dynamics(d), d.kind)
    except DynamicsError as err:
        raise ConfigError(f"{where}.{err.field}: {err}") from None


def agent_dynamics(cfg: ExperimentConfig) -> list[DynamicsConfig]:
    """Each agent's model: its own ``dynamics`` block, else the network's."""
    return [a.dynamics if a.dynamics is not None else cfg.dynamics for a in cfg.agents]


def _array(value, where, ndim):
    if value is None:
        raise ConfigError(f"{where}: missing")
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{where}: expected a matrix of numbers, got {value!r}") from None
    if a.ndim != ndim:
        raise ConfigError(f"{where}: expected a {ndim}-d array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: entries must be finite, got {value!r}")
    return a


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number_text(value):
    """``"1e-3"`` as 0.001: PyYAML (YAML 1.1) reads a number without a dot as a string."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def matrix(value, size: int, where: str) -> np.ndarray:
    """A scalar (times the identity) or a nested list, as a (size, size) array."""
    value = _number_text(value)
    if _is_number(value):
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        a = float(value) * np.eye(size)
    else:
        a = _array(value, where, 2)
    if a.shape != (size, size):
        raise ConfigError(f"{where}: expected a {size} x {size} matrix, got shape {a.shape}")
    return a


def spd_matrix(value, size: int, where: str) -> np.ndarray:
    a = matrix(value, size, where)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ConfigError(f"{where}: must be symmetric, got {a.tolist()}")
    eig = np.linalg.eigvalsh(a)
    if eig.min() <= 0:
        raise ConfigError(
            f"{where}: must be positive definite; got {a.tolist()}, whose smallest eigenvalue is "
            f"{eig.min():.4g}"
        )
    return a


def _positive(value, where, allow_zero=False, allow_inf=False):
    """``value > 0`` (or ``>= 0``), finite unless ``allow_inf``: gains the theory needs positive."""
    need = "non-negative" if allow_zero else "positive"
    if not allow_inf and math.isinf(value):
        raise ConfigError(f"{where}: must be finite and {need}, got {value!r}")
    if not (value > 0 or (allow_zero and value == 0)) or math.isnan(value):
        raise ConfigError(f"{where}: must be {need}, got {value!r}")


def _finite(value, where):
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")


def graph_arrays(g: GraphConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(adjacency (N, N), pinning (N,))`` with shapes, signs and the diagonal checked.

    Reachability from the leader is checked by :class:`aci.graph.Graph` in :func:`validate`.
    """
    from .graph import ragged_rows

    ragged = ragged_rows(g.adjacency)
    if ragged:
        raise ConfigError(f"graph.adjacency: {ragged}")
    A = _array(g.adjacency, "graph.adjacency", 2)
    if A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise ConfigError(
            f"graph.adjacency: must be a square N x N matrix with N >= 1 (a_ij: agent i hears "
            f"agent j), got shape {A.shape}"
        )
    a0 = _array(g.pinning, "graph.pinning", 1)
    if a0.shape != (A.shape[0],):
        raise ConfigError(
            f"graph.pinning: needs one gain a_i0 per agent ({A.shape[0]}, the size of "
            f"graph.adjacency), got {a0.size}: {a0.tolist()}"
        )
    loops = [(i + 1, A[i, i]) for i in range(A.shape[0]) if A[i, i] != 0]
    if loops:
        listed = ", ".join(f"a_{i}{i} = {w:g}" for i, w in loops)
        raise ConfigError(
            f"graph.adjacency: self-loops are not allowed ({listed}); the diagonal must be zero"
        )
    negative = np.argwhere(A < 0)
    if negative.size:
        listed = ", ".join(f"a_{i + 1}{j + 1} = {A[i, j]:g}" for i, j in negative)
        raise ConfigError(
            f"graph.adjacency: edge weights must be non-negative (> 0: an edge, 0: none); got "
            f"{listed}"
        )
    negative = np.flatnonzero(a0 < 0)
    if negative.size:
        listed = ", ".join(f"a_{i + 1}0 = {a0[i]:g}" for i in negative)
        raise ConfigError(
            f"graph.pinning: pinning gains must be non-negative (> 0: hears the leader); got "
            f"{listed}"
        )
    return A, a0


def _regressor_size(cfg: ExperimentConfig) -> int:
    """``p`` of every agent's model regressor (:func:`aci.dynamics.check_regressor`), one for
    the network; a ConfigError where a model has none, a malformed one, or sizes differ."""
    from .dynamics import DynamicsError, build_dynamics, check_regressor

    sizes = {}
    for i, d in enumerate(agent_dynamics(cfg)):
        where = "dynamics" if d is cfg.dynamics else f"agents.{i + 1}.dynamics"
        try:
            sizes.setdefault(check_regressor(build_dynamics(d), d.kind), where)
        except DynamicsError as err:
            raise ConfigError(f"identifier.kind: concurrent needs a regressor Y(x) for every "
                              f"agent's model ({where}.{err.field}: {err})") from None
    if len(sizes) > 1:
        raise ConfigError(f"identifier.kind: concurrent needs one regressor size p for the "
                          f"network, got {', '.join(f'p = {p} ({w})' for p, w in sizes.items())}")
    return next(iter(sizes))


def _validate_concurrent(ident: IdentifierConfig, cfg: ExperimentConfig, n: int,
                         step_size: float) -> None:
    """The ``concurrent`` identifier's fields (docs/method.md#extrapolation)."""
    from .identifier import PARAMETER_UPDATES

    p = _regressor_size(cfg)
    for name in ("gain", "gamma_theta", "k_theta", "window"):
        _positive(getattr(ident, name), f"identifier.{name}")
    _positive(ident.ready_eigenvalue, "identifier.ready_eigenvalue", allow_zero=True)
    if ident.parameter_update not in PARAMETER_UPDATES:
        raise ConfigError(f"identifier.parameter_update: expected one of "
                          f"{', '.join(PARAMETER_UPDATES)}, got {ident.parameter_update!r}")
    if ident.stack_size < 1:
        raise ConfigError(f"identifier.stack_size: must be an integer >= 1, got "
                          f"{ident.stack_size}")
    ratio = ident.window / step_size
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ConfigError(f"identifier.window: must be a whole multiple of solver.step_size "
                          f"({step_size:g}), got {ident.window:g}")
    theta0 = _array(ident.initial_parameters, "identifier.initial_parameters", 1) \
        if isinstance(ident.initial_parameters, (list, tuple)) \
        else _array(ident.initial_parameters, "identifier.initial_parameters", 0)
    if theta0.ndim == 1 and theta0.size != p:
        raise ConfigError(f"identifier.initial_parameters: expected a scalar or {p} numbers (the "
                          f"parameters of Y(x) for dynamics {cfg.dynamics.kind}), got {theta0.size}")


def validate(cfg: ExperimentConfig) -> None:
    """Every check of a config; raises one :class:`ConfigError` with every independent error.

    Checks that need the graph (N) or the dynamics (n, m) are skipped when those are invalid:
    their errors would only repeat the first one.
    """
    from .graph import Graph, GraphError

    errors = _Errors()
    n = m = graph = None
    with errors.check():
        n, m = dynamics_dimensions(cfg.dynamics)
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
    with errors.check():
        if cfg.dtype not in ("float64", "float32"):
            raise ConfigError(f"dtype: must be float64 or float32, got {cfg.dtype!r}")
    with errors.check():
        _validate_run_fields(cfg)
    with errors.check():
        _validate_solver(cfg.solver)
    with errors.check():
        _validate_scenarios(cfg)
    with errors.check():
        _validate_identifier(cfg, n)
    if graph is not None:
        with errors.check():
            p = cfg.probe
            amplitudes = probe_amplitudes(p.amplitude, graph.n_agents)
            if (amplitudes < 0).any():
                raise ConfigError(f"probe.amplitude: must be non-negative, got {p.amplitude!r}")
    with errors.check():
        _positive(cfg.probe.decay, "probe.decay", allow_zero=True)
    with errors.check():
        _finite(cfg.probe.shift, "probe.shift")
    if graph is None or n is None:
        errors.raise_any()
        return
    checked, before = {}, len(errors.messages)
    for i, agent in enumerate(cfg.agents):
        if agent.dynamics is None:
            continue
        with errors.check():
            key = repr(agent.dynamics)
            if key not in checked:
                checked[key] = dynamics_dimensions(agent.dynamics, f"agents.{i + 1}.dynamics")
            if checked[key] != (n, m):
                raise ConfigError(
                    f"agents.{i + 1}.dynamics: {agent.dynamics.kind!r} has n = {checked[key][0]} "
                    f"states and m = {checked[key][1]} inputs, the network's model "
                    f"{cfg.dynamics.kind!r} n = {n}, m = {m}; every agent of a network needs the "
                    f"same n and m"
                )
    if len(errors.messages) > before:  # the agents' other checks assume one n and m
        errors.raise_any()
    for i, agent in enumerate(cfg.agents):
        _validate_agent(cfg, i, agent, graph, n, m, errors)
    errors.raise_any()
    basis_sizes = [basis_size(a.basis, len(graph.support(i)), n, f"agents.{i + 1}.basis")
                   for i, a in enumerate(cfg.agents)]
    _validate_extrapolation(cfg, basis_sizes, n)


def _validate_solver(s: SolverConfig) -> None:
    errors = _Errors()
    for name, allow_inf in (("step_size", False), ("duration", False), ("record_every", False),
                            ("chunk", False), ("divergence_bound", True)):
        with errors.check():
            _positive(getattr(s, name), f"solver.{name}", allow_inf=allow_inf)
    errors.raise_any()
    for name, value, unit in (("record_every", s.record_every, s.step_size),
                              ("chunk", s.chunk, s.record_every),
                              ("duration", s.duration, s.record_every)):
        ratio = value / unit
        with errors.check():
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
                raise ConfigError(
                    f"solver.{name}: must be a whole multiple of "
                    f"{'step_size' if name == 'record_every' else 'record_every'} ({unit:g}), "
                    f"got {value:g}"
                )
    with errors.check():
        _positive(s.startup_duration, "solver.startup_duration", allow_zero=True)
        if s.startup_duration > s.duration:
            raise ConfigError(f"solver.startup_duration: must not exceed duration ({s.duration:g}), "
                              f"got {s.startup_duration:g}")
        ratio = s.startup_duration / s.step_size
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise ConfigError(f"solver.startup_duration: must be a whole multiple of step_size "
                              f"({s.step_size:g}), got {s.startup_duration:g}")
    with errors.check():
        if not 1 <= s.startup_substeps <= 1_000_000:
            raise ConfigError(f"solver.startup_substeps: must be an integer in [1, 1e6] (1: the "
                              f"normal step), got {s.startup_substeps}")
    with errors.check():
        if s.checkpoint_every < 0:
            raise ConfigError(
                f"solver.checkpoint_every: must be a number of chunks >= 0 (0: only at the end), "
                f"got {s.checkpoint_every}"
            )
    with errors.check():
        if not (s.compile is True or s.compile is False or s.compile == "auto"):
            raise ConfigError(f"solver.compile: must be true, false or auto (compile when the run "
                              f"is long enough to repay it), got {s.compile!r}")
    with errors.check():
        from .solver import METHODS

        if s.method not in METHODS:
            raise ConfigError(f"solver.method: unknown {s.method!r}; valid: {', '.join(METHODS)}")
    errors.raise_any()


def _validate_scenarios(cfg: ExperimentConfig) -> None:
    if cfg.log.every < 1:
        raise ConfigError(f"log.every: must be a number of records >= 1, got {cfg.log.every}")
    sc = cfg.scenarios
    if not 1 <= sc.count <= MAX_SCENARIOS:
        raise ConfigError(f"scenarios.count: must lie in [1, {MAX_SCENARIOS}] (1: the configured "
                          f"scenario alone), got {sc.count}")
    if sc.initial_state not in SCENARIO_DRAWS:
        raise ConfigError(f"scenarios.initial_state: unknown {sc.initial_state!r}; valid: "
                          f"{', '.join(SCENARIO_DRAWS)}")
    _positive(sc.spread, "scenarios.spread", allow_zero=True)
    if sc.seed < 0:
        raise ConfigError(f"scenarios.seed: must be a non-negative integer, got {sc.seed}")
    if cfg.seed + sc.count - 1 >= 2**64:
        raise ConfigError(f"scenarios.count: the identifier seeds seed + b of scenarios "
                          f"b < {sc.count} must stay below 2**64; lower seed ({cfg.seed})")
    _positive(sc.consensus_tolerance, "scenarios.consensus_tolerance")


def identifier_initial_norm(ident: IdentifierConfig, n: int) -> float:
    """The largest Frobenius norm an initial identifier weight matrix can have.

    ``What_f`` is (M_f + 1) x n and ``Vhat_f`` is n x M_f, entries uniform in
    ``[-init_range, init_range]``: the worst draw, every entry at +-init_range, has norm
    ``sqrt((M_f + 1) n) init_range`` (``What_f``, the larger).
    """
    return math.sqrt((ident.n_hidden + 1) * n) * ident.init_range


def _validate_identifier(cfg: ExperimentConfig, n: int | None) -> None:
    ident = cfg.identifier
    if ident.kind not in ("dnn", "exact", "concurrent"):
        raise ConfigError(f"identifier.kind: must be dnn, exact or concurrent, got {ident.kind!r}")
    if ident.kind == "concurrent" and n is not None:
        _validate_concurrent(ident, cfg, n, cfg.solver.step_size)
    if not 1 <= ident.n_hidden <= MAX_HIDDEN:
        raise ConfigError(f"identifier.n_hidden: must lie in [1, {MAX_HIDDEN}], got "
                          f"{ident.n_hidden}")
    for name in ("k_f", "alpha_f", "gamma_f", "beta_1f", "gamma_wf", "gamma_vf"):
        _positive(getattr(ident, name), f"identifier.{name}")
    _positive(ident.weight_bound, "identifier.weight_bound", allow_inf=True)
    _positive(ident.init_range, "identifier.init_range", allow_zero=True)
    if ident.kind == "dnn" and n is not None:
        # The projection keeps ||W||_F <= bound only from inside the ball: a draw that starts
        # outside it is never brought back (its outward rate is removed, the rest is not).
        worst = identifier_initial_norm(ident, n)
        if ident.weight_bound < worst:
            raise ConfigError(
                f"identifier.weight_bound: {ident.weight_bound:g} is below the largest Frobenius "
                f"norm of an initial weight matrix, sqrt((n_hidden + 1) n) init_range = "
                f"sqrt({ident.n_hidden + 1} * {n}) * {ident.init_range:g} = {worst:.4g}; the "
                f"projection would start outside its ball. Raise weight_bound to >= {worst:.4g} "
                f"or lower init_range"
            )


def _validate_agent(cfg, i, agent, graph, n, m, errors: _Errors) -> None:
    where = f"agents.{i + 1}"
    with errors.check():
        x0 = _array(agent.x0, f"{where}.x0", 1)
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
            _positive(value, f"{where}.{name}", **kw)
    with errors.check():
        if not 0 <= c.forgetting < 1:
            raise ConfigError(f"{where}.critic.forgetting: must lie in [0, 1), got {c.forgetting}")
    with errors.check():
        _positive(c.reset_every, f"{where}.critic.reset_every")
        step = cfg.solver.step_size
        ratio = c.reset_every / step if _is_number(step) and step > 0 else 1.0
        # only a reset that can happen needs the step grid
        if c.reset_floor > 0 and (abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio)
                                  or round(ratio) < 1):
            raise ConfigError(
                f"{where}.critic.reset_every: must be a whole multiple of solver.step_size "
                f"({cfg.solver.step_size:g}), got {c.reset_every:g}; the reset runs on the step "
                f"grid")
    with errors.check():
        _validate_extrapolation_gains(cfg, c, a, where)
    with errors.check():
        if c.reset_floor >= c.initial_gain:
            raise ConfigError(
                f"{where}.critic.reset_floor: must be below initial_gain ({c.initial_gain:g}), "
                f"got {c.reset_floor:g}"
            )
    n_basis = None
    with errors.check():
        n_basis = basis_size(agent.basis, len(graph.support(i)), n, f"{where}.basis")
    if n_basis is None:
        return
    from .admissible import agent_initial_weights

    with errors.check():
        agent_initial_weights(cfg, graph, i, "critic")
    with errors.check():
        wa = agent_initial_weights(cfg, graph, i, "actor").weights
        if np.linalg.norm(wa) > a.bound:
            raise ConfigError(
                f"{where}.actor.initial_weights: ||Wa(0)|| = {np.linalg.norm(wa):.4g} lies outside "
                f"the projection ball ||Wa|| <= actor.bound = {a.bound:g}; start inside it"
            )


RENAMED_GAIN_LAWS = {"bounded_forgetting": "scaled_forgetting"}
"""Old ``critic.gain_law`` names and what they became: ``bounded_forgetting`` was the specification's line,
which is not the authors' code (their laws are ``authors_2016`` and ``authors_2018``)."""


def _validate_extrapolation_gains(cfg: ExperimentConfig, c: CriticConfig, a: ActorConfig,
                                  where: str) -> None:
    from .critic import GAIN_LAWS

    _positive(c.eta_c2, f"{where}.critic.eta_c2", allow_zero=True)
    _positive(c.beta, f"{where}.critic.beta", allow_zero=True)
    _positive(c.gamma_bar, f"{where}.critic.gamma_bar", allow_inf=True)
    _positive(a.eta_a2, f"{where}.actor.eta_a2", allow_zero=True)
    if c.gain_law in RENAMED_GAIN_LAWS:
        raise ConfigError(f"{where}.critic.gain_law: {c.gain_law!r} is now called "
                          f"{RENAMED_GAIN_LAWS[c.gain_law]!r} (the same law: the specification's line with eta_c and "
                          f"eta_c2 factors, which is not the authors' code); the authors' laws are "
                          f"'authors_2016' and 'authors_2018'")
    if c.gain_law not in GAIN_LAWS:
        raise ConfigError(f"{where}.critic.gain_law: must be one of {', '.join(GAIN_LAWS)}, got "
                          f"{c.gain_law!r}")
    flow = cfg.extrapolation.enabled and cfg.extrapolation.update == "flow"
    if not flow:
        for name, value, default in (("critic.eta_c2", c.eta_c2, 0.0),
                                     ("critic.gain_law", c.gain_law, "seed"),
                                     ("actor.eta_a2", a.eta_a2, 0.0)):
            if value != default:
                raise ConfigError(f"{where}.{name}: only used by extrapolation's flow update "
                                  f"(extrapolation.enabled: true, extrapolation.update: flow); "
                                  f"got {value!r}")
    if c.gain_law != "seed" and c.reset_floor > 0:
        raise ConfigError(f"{where}.critic.reset_floor: the {c.gain_law} gain law is bounded by "
                          f"gamma_bar and needs no reset; set reset_floor: 0 (got {c.reset_floor:g})")


def _validate_extrapolation(cfg: ExperimentConfig, basis_sizes: list[int], n_states: int) -> None:
    from .extrapolation import POINT_SETS, UPDATES, grid_nodes

    e = cfg.extrapolation
    if not e.enabled:
        return
    if e.points not in POINT_SETS:
        raise ConfigError(f"extrapolation.points: must be one of {', '.join(POINT_SETS)}, got "
                          f"{e.points!r}")
    if e.update not in UPDATES:
        raise ConfigError(f"extrapolation.update: must be one of {', '.join(UPDATES)}, got "
                          f"{e.update!r}")
    if isinstance(e.n_points, bool) or not isinstance(e.n_points, int) or e.n_points < 1:
        raise ConfigError(f"extrapolation.n_points: must be a positive integer, got {e.n_points!r}")
    _positive(e.box, "extrapolation.box")
    _positive(e.ridge, "extrapolation.ridge", allow_zero=True)
    _positive(e.redraw_every, "extrapolation.redraw_every")
    ratio = e.redraw_every / cfg.solver.step_size
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ConfigError(f"extrapolation.redraw_every: must be a whole multiple of "
                          f"solver.step_size ({cfg.solver.step_size:g}), got {e.redraw_every:g}")
    if e.points == "grid":
        try:
            grid_nodes(e.n_points, len(basis_sizes) * n_states)
        except ValueError as err:
            raise ConfigError(f"extrapolation.n_points: {err}") from None
    if e.points in ("fixed", "grid"):
        for i, size in enumerate(basis_sizes):
            if e.n_points < size:
                raise ConfigError(
                    f"extrapolation.n_points: {e.n_points} fixed points can never satisfy the "
                    f"rank condition of agent {i + 1}, which has {size} features; use at least "
                    f"{max(basis_sizes)} points, or around_state points")
    if e.update == "flow" and cfg.solver.method == "split_rk4":
        raise ConfigError("solver.method: split_rk4 integrates one rank-one critic term exactly; "
                          "extrapolation's flow update needs rk4_fused (or another RK4 method)")


def _validate_run_fields(cfg: ExperimentConfig) -> None:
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


BASIS_SAMPLES = 64
"""At least this many random points ``E ~ N(0, I)`` for the load-time checks of a basis."""
BASIS_RANK_RTOL = 1e-12
"""A singular value of the sampled features below this fraction of the largest counts as zero:
exactly dependent features leave ~1e-16 (rounding); genuinely independent ones, far more."""


def basis_size(basis: BasisConfig, n_blocks: int, n: int, where: str) -> int:
    """``M_i`` of an agent's basis, after checking what the theory needs of it.

    The critic ``Vhat_i = Wc_i' sigma_i(E_i)`` must vanish at the origin (``sigma(0) = 0``, so
    ``V_i(0) = 0``), its policy ``u_i = -1/2 R^-1 g' grad Vhat_i`` must vanish there too
    (``d sigma / d E (0) = 0``: the origin stays an equilibrium), ``sigma`` must be
    differentiable by forward-mode autograd (the actor and the regressor use its jacobian),
    act row by row on batches, and its features must be linearly independent (otherwise the
    least-squares critic has a direction no data can excite). The points are drawn from a fixed
    generator: the check is deterministic and leaves the global RNG alone.
    """
    import torch

    from .autodiff import value_and_jacobian
    from .basis import BasisError, build_basis

    try:
        module = build_basis(basis, n_blocks, n, torch.float64)
    except BasisError as err:
        raise ConfigError(f"{where}.{err.field}: {err}") from None
    kind = basis.kind
    D = n_blocks * n
    with torch.no_grad():
        try:
            at_zero, jac_zero = value_and_jacobian(module, torch.zeros(D, dtype=torch.float64))
            at_zero = module(torch.zeros(D, dtype=torch.float64))
        except Exception as err:
            raise ConfigError(f"{where}.kind: the basis {kind!r} cannot be evaluated with its jacobian "
                              f"by forward-mode autograd on E_i of size {D}: {type(err).__name__}: "
                              f"{err}") from None
    if at_zero.ndim != 1 or at_zero.shape[0] < 1:
        raise ConfigError(f"{where}.kind: {kind!r} must map E_i to a non-empty vector of "
                          f"features, got shape {tuple(at_zero.shape)}")
    M = at_zero.shape[0]
    # A feature that is not zero at e = 0 gives V_i(0) != 0 for generic weights, and Wc' omega
    # never sees a constant; 1e-12 is far above the rounding of any basis evaluated at exact zeros.
    if not bool((at_zero.abs() <= 1e-12).all()):
        raise ConfigError(
            f"{where}.kind: the basis {kind!r} is not zero at the origin: sigma(0) = "
            f"{at_zero.tolist()}; every feature must vanish at E_i = 0 so that V_i(0) = 0"
        )
    if not bool((jac_zero.abs() <= 1e-12).all()):
        raise ConfigError(
            f"{where}.kind: the basis {kind!r} has a non-zero gradient at the origin (max |d sigma / "
            f"d E (0)| = {jac_zero.abs().max().item():.3g}); then u_i(0) != 0 for generic weights and "
            f"e = 0 is not an equilibrium: remove the linear part (aci.basis.Centered)"
        )
    gen = torch.Generator().manual_seed(0)
    points = torch.randn(max(BASIS_SAMPLES, 2 * M), D, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        try:
            sampled = module(points)
            rows = torch.stack([module(p) for p in points[:3]])
            nested = module(points[:6].reshape(2, 3, D))
        except Exception as err:
            raise ConfigError(f"{where}.kind: the basis {kind!r} fails on a batch of E_i of shape "
                              f"(..., {D}): {type(err).__name__}: {err}") from None
    if sampled.shape != (points.shape[0], M) or nested.shape != (2, 3, M) or not torch.allclose(
            sampled[:3], rows, rtol=1e-10, atol=1e-12) or not torch.allclose(
            nested.reshape(6, M), sampled[:6], rtol=1e-10, atol=1e-12):
        raise ConfigError(f"{where}.kind: the basis {kind!r} must act on the last axis, row by row: "
                          f"(..., {D}) -> (..., {M}), the same for a row alone as in a batch")
    if not bool(torch.isfinite(sampled).all()):
        raise ConfigError(f"{where}.kind: the basis {kind!r} is not finite at E_i ~ N(0, I)")
    s = torch.linalg.svdvals(sampled)
    rank = int((s > BASIS_RANK_RTOL * s[0]).sum()) if s[0] > 0 else 0
    if rank < M:
        raise ConfigError(
            f"{where}.kind: the basis {kind!r} has linearly dependent features: rank {rank} of "
            f"{M} on {points.shape[0]} random points E_i ~ N(0, I) (smallest singular value "
            f"{(s[-1] / s[0]).item() if s[0] > 0 else 0.0:.2e} of the largest); the least-squares "
            f"critic cannot tell them apart: drop features or make them independent"
        )
    return M


def probe_amplitudes(value, n_agents: int) -> np.ndarray:
    """``probe.amplitude`` as one amplitude per agent (a scalar applies to every agent)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        a = np.full(n_agents, float(value))
    else:
        a = _array(value, "probe.amplitude", 1)
        if a.shape != (n_agents,):
            raise ConfigError(f"probe.amplitude: give one scalar or {n_agents} amplitudes (one per "
                              f"agent), got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"probe.amplitude: must be finite, got {value!r}")
    return a


def weights_vector(value, size: int, where: str) -> np.ndarray:
    """A scalar (every entry) or a list of exactly ``size`` numbers."""
    value = _number_text(value)
    if _is_number(value):
        _finite(value, where)
        return np.full(size, float(value))
    a = _array(value, where, 1)
    if a.shape != (size,):
        raise ConfigError(
            f"{where}: the basis has {size} functions, so give {size} weights or one scalar; "
            f"got {a.size}"
        )
    return a
