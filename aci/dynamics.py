"""Agent dynamics ``x_i' = f_i(x_i) + g_i(x_i) u_i`` (paper Sec. III).

Every model acts on all agents at once: ``x`` has shape (..., N, n), ``drift(x)`` returns
(..., N, n) and ``input_gain(x)`` returns (..., N, n, m), for any number N of agents (a network
of several models evaluates each on its own agents, :class:`GroupedDynamics`). Per-agent
parameters carry the agent axis first, so heterogeneous networks of one model family stay
vectorised.

A config names a model by ``dynamics.kind``: a key of :data:`DYNAMICS` or a user class
``"module:Class"``, built as ``Class(**options)`` (:func:`build_dynamics`) and checked at load
time (:func:`check_dynamics`). docs/extending.md shows a complete user model (a pendulum).

A model may also offer a regressor: ``regressor(x)`` (..., N, n, p) and ``theta`` (p,), the true
parameters, with ``drift(x) = regressor(x) @ theta`` (docs/method.md#extrapolation; the extrapolation's
``concurrent`` identifier learns ``theta``).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from .control_affine import ControlAffine, DynamicsError
from .plugins import NOT_RELOADABLE, PythonObject, import_user_class, not_reloadable_message
from .values import ConfigError, as_array

__all__ = ["DYNAMICS", "ControlAffine", "DynamicsError", "FunctionDynamics", "GroupedDynamics", "LinearAgent",
           "PaperAgent", "build_dynamics", "check_dynamics", "check_regressor", "checked_dynamics",
           "dynamics_dimensions", "linearisation", "regressor_size"]


class PaperAgent(ControlAffine):
    """The two-state agent of the paper's example (docs/method.md#agent; Vamvoudakis and Lewis 2010).

    ``f(x) = [-x1 + x2, -0.5 x1 - 0.5 x2 (1 - (cos(2 x1) + 2)^2)]``, ``g(x) = [0, cos(2 x1) + 2]'``.
    Alone with ``Q = I, R = 1`` its optimal value is ``V* = 0.5 x1^2 + x2^2`` and
    ``u* = -(cos(2 x1) + 2) x2``. Regressor (docs/method.md#extrapolation): ``Y(x) = [[x1, x2, 0, 0], [0, 0, x1,
    x2 (1 - (cos(2 x1) + 2)^2)]]``, ``theta* = [-1, 1, -0.5, -0.5]``.
    """

    n_states = 2
    n_inputs = 1

    def __init__(self):
        super().__init__()
        self.register_buffer("theta", torch.tensor([-1.0, 1.0, -0.5, -0.5], dtype=torch.float64))

    def drift(self, x):
        x1, x2 = x[..., 0], x[..., 1]
        c = torch.cos(2 * x1) + 2
        return torch.stack([-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - c**2)], dim=-1)

    def input_gain(self, x):
        c = torch.cos(2 * x[..., 0]) + 2
        return torch.stack([torch.zeros_like(c), c], dim=-1)[..., None]

    n_parameters = 4

    def regressor(self, x):
        """``Y(x) = [[x1, x2, 0, 0], [0, 0, x1, x2 (1 - (cos(2 x1) + 2)^2)]]`` (..., 2, 4)."""
        x1, x2 = x[..., 0], x[..., 1]
        c = torch.cos(2 * x1) + 2
        zero = torch.zeros_like(x1)
        return torch.stack([torch.stack([x1, x2, zero, zero], dim=-1),
                            torch.stack([zero, zero, x1, x2 * (1 - c**2)], dim=-1)], dim=-2)

    def true_parameters(self):
        """``theta* = [-1, 1, -0.5, -0.5]`` (float64; cast it to the data's dtype)."""
        return torch.tensor([-1.0, 1.0, -0.5, -0.5], dtype=torch.float64)

    @staticmethod
    def optimal_value(x):
        """``V*(x) = 0.5 x1^2 + x2^2`` of the agent alone with ``Q = I, R = 1``."""
        return 0.5 * x[..., 0] ** 2 + x[..., 1] ** 2


class LinearAgent(ControlAffine):
    """``x' = A x + B u``; ``A`` (n, n) or (N, n, n), ``B`` (n, m) or (N, n, m).

    Regressor (docs/method.md#extrapolation): ``Y(x) = kron(I_n, x')`` (n, n^2), ``theta = vec(A)`` row by row.
    """

    def __init__(self, A, B, dtype=torch.float64):
        super().__init__()
        A = torch.as_tensor(A, dtype=dtype)
        B = torch.as_tensor(B, dtype=dtype)
        self.register_buffer("A", A)
        self.register_buffer("B", B)
        self.n_states = A.shape[-1]
        self.n_inputs = B.shape[-1]

    @property
    def theta(self) -> torch.Tensor:
        """``vec(A)`` row-major: (n^2,), or (N, n^2) for per-agent ``A``."""
        return self.A.flatten(-2)

    def drift(self, x):
        return (self.A @ x[..., None])[..., 0]

    def input_gain(self, x):
        return self.B.expand(*x.shape[:-1], self.n_states, self.n_inputs)

    @property
    def n_parameters(self) -> int:
        return self.n_states * self.n_states

    def regressor(self, x):
        """``Y(x) = kron(I_n, x')`` (..., n, n^2): row ``r`` holds ``x'`` in columns
        ``r n .. r n + n - 1``, so ``Y(x) theta = A x`` for ``theta`` = the rows of ``A``."""
        n = self.n_states
        eye = torch.eye(n, dtype=x.dtype, device=x.device)
        return (eye[:, :, None] * x[..., None, None, :]).flatten(-2)

    def true_parameters(self):
        """``theta*`` = the rows of ``A`` concatenated: (n^2,), or (N, n^2) for per-agent ``A``."""
        return self.A.flatten(-2)


class FunctionDynamics(ControlAffine):
    """A model given as a pair of functions ``(drift, input_gain)`` (``dynamics.kind`` from Python).

    The shape convention is :class:`ControlAffine`'s: each function takes a torch tensor ``x`` of
    shape (..., n), any leading axes (scenarios, agents), and acts on the last axis row by row:
    ``drift(x)`` returns ``f(x)`` (..., n) and ``input_gain(x)`` returns ``g(x)`` (..., n, m).
    ``n_states`` (n) is given, ``n_inputs`` (m) is read off ``input_gain`` at the origin unless
    given. The load-time checks are those of every model (:func:`check_dynamics`).
    """

    def __init__(self, drift, input_gain, *, n_states: int, n_inputs: int | None = None):
        super().__init__()
        if isinstance(n_states, bool) or not isinstance(n_states, int) or n_states < 1:
            raise ValueError(f"n_states must be a positive integer (the size of x), got {n_states!r}")
        self._drift, self._input_gain = drift, input_gain
        self.n_states = n_states
        if n_inputs is None:
            with torch.no_grad():
                g0 = input_gain(torch.zeros(n_states, dtype=torch.float64))
            if not isinstance(g0, torch.Tensor) or g0.ndim != 2:
                got = tuple(g0.shape) if isinstance(g0, torch.Tensor) else type(g0).__name__
                raise ValueError(f"input_gain(x) for x of shape ({n_states},) must have shape "
                                 f"({n_states}, m), got {got}")
            n_inputs = int(g0.shape[-1])
        self.n_inputs = n_inputs

    def drift(self, x):
        return self._drift(x)

    def input_gain(self, x):
        return self._input_gain(x)


def _model_of_object(obj, kind, options: dict) -> ControlAffine | type:
    """A model from a :class:`~aci.plugins.PythonObject`'s value: an instance (copied: the run's
    own), a pair of functions (:class:`FunctionDynamics`), or a class (returned, built by the caller)."""
    if isinstance(obj, type):
        return obj
    if isinstance(obj, ControlAffine):
        if options:
            raise DynamicsError("options", f"{kind!r} is an instance, already built; options are the "
                                           f"keyword arguments of a class, got {options!r}")
        return copy.deepcopy(obj)
    if isinstance(obj, (tuple, list)):
        if len(obj) != 2 or not all(callable(f) for f in obj):
            raise DynamicsError("kind", f"{kind!r}: a model given as functions is a pair (drift, "
                                        f"input_gain) of callables, f(x) (..., n) and g(x) (..., n, m)")
        try:
            return FunctionDynamics(*obj, **options)
        except Exception as err:
            raise DynamicsError("options", f"{kind!r} with options {options!r}: {type(err).__name__}: "
                                           f"{err} (give options: {{n_states: n}})") from None
    raise DynamicsError("kind", f"{kind!r} is not a model: give a subclass of "
                                f"aci.dynamics.ControlAffine, an instance of one, or a pair (drift, "
                                f"input_gain) of functions (docs/extending.md#python-objects)")


DYNAMICS = {
    "paper": PaperAgent,
    "linear": LinearAgent,
    "van_der_pol": "aci.models.van_der_pol:VanDerPol",
}
"""Registered models: ``name -> class``, or ``name -> "aci.models.FILE:Class"``, a model in its own
file under ``aci/models/``, imported when a config names it (docs/architecture.md#add-a-dynamics-model);
built as ``Class(**options)`` (``linear``: from the config's ``A`` and ``B``). A ``kind``
containing ``:`` is a user class ``"module:Class"``."""


def build_dynamics(cfg, dtype=torch.float64) -> ControlAffine:
    """The model of a :class:`~aci.config.DynamicsConfig` (kind, A, B, options), cast to
    ``dtype``. Raises :class:`DynamicsError` naming the field."""
    kind = cfg.kind
    if not isinstance(kind, (str, PythonObject)):
        raise DynamicsError("kind", f"expected a model name or 'module:Class', got {kind!r}")
    if isinstance(kind, str) and kind.startswith(NOT_RELOADABLE):
        raise DynamicsError("kind", not_reloadable_message(kind))
    options = {} if cfg.options is None else cfg.options
    if not isinstance(options, dict) or not all(isinstance(k, str) for k in options):
        raise DynamicsError("options", f"must be a mapping of keyword arguments for {kind}, got "
                                       f"{options!r}")
    if isinstance(kind, PythonObject):
        if cfg.A is not None or cfg.B is not None:
            raise DynamicsError("A", f"A and B are only for kind: linear (this is {kind!r})")
        cls = _model_of_object(kind.value, kind, options)
        if isinstance(cls, ControlAffine):
            return cls.to(dtype)
    elif kind == "linear":
        if cfg.A is None or cfg.B is None:
            raise DynamicsError("A" if cfg.A is None else "B", "missing (kind linear needs A and B)")
        options = {"A": cfg.A, "B": cfg.B, **options}
        cls = LinearAgent
    else:
        if cfg.A is not None or cfg.B is not None:
            raise DynamicsError("A", f"A and B are only for kind: linear (this is {kind!r}); give a "
                                     f"model's parameters under options")
        if ":" in kind:
            cls = import_user_class(kind, error=DynamicsError, noun="user model",
                                    label="model", example="mypkg.models:Pendulum")
        elif kind in DYNAMICS:
            cls = DYNAMICS[kind]
            if isinstance(cls, str):  # a registered file of aci/models/, imported on first use
                cls = import_user_class(cls, error=DynamicsError, noun="registered model", label="model",
                                        example="aci.models.van_der_pol:VanDerPol")
        else:
            raise DynamicsError("kind", f"unknown {kind!r}; valid: {', '.join(DYNAMICS)}, or a user "
                                        f"class 'module:Class'")
    if not (isinstance(cls, type) and issubclass(cls, ControlAffine)):
        raise DynamicsError("kind", f"{kind!r} is not a subclass of aci.dynamics.ControlAffine (got "
                                    f"{cls!r}); a model is control-affine: it implements drift(x) "
                                    f"and input_gain(x) (docs/extending.md)")
    try:
        model = cls(**options)
    except Exception as err:
        name = getattr(cls, "__name__", kind)
        raise DynamicsError("options", f"{name}(**{options!r}) failed: {type(err).__name__}: "
                                       f"{err}") from None
    return model.to(dtype)


def _check_states(n: int, dtype) -> torch.Tensor:
    """The load-time checks' states (3, 2, n): 3 scenarios of 2 agents, N(0, I), from a fixed
    generator (deterministic; the global RNG is untouched)."""
    return torch.randn(3, 2, n, generator=torch.Generator().manual_seed(0), dtype=dtype)


def check_dynamics(model: ControlAffine, kind: str, dtype=torch.float64) -> tuple[int, int]:
    """``(n, m)`` of ``model`` after checking it at random states: shapes, finiteness, the
    origin an equilibrium, and the same result for a row alone as in a batch.

    The states are drawn from a fixed generator (deterministic; the global RNG is untouched).
    """
    n, m = getattr(model, "n_states", None), getattr(model, "n_inputs", None)
    for name, value in (("n_states", n), ("n_inputs", m)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise DynamicsError("kind", f"{kind!r}: {name} must be a positive integer (set it in the "
                                        f"class or in __init__), got {value!r}")
    x = _check_states(n, dtype)
    with torch.no_grad():
        try:
            f, g = model.drift(x), model.input_gain(x)
            f0 = model.drift(torch.zeros(1, 1, n, dtype=dtype))
            f_row, g_row = model.drift(x[1, 1]), model.input_gain(x[1, 1])
        except Exception as err:
            raise DynamicsError("kind", f"{kind!r} fails on states of shape (3, 2, {n}) (scenarios, "
                                        f"agents, n): {type(err).__name__}: {err}") from None
    for name, value, shape in (("drift", f, (3, 2, n)), ("input_gain", g, (3, 2, n, m))):
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != shape:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise DynamicsError("kind", f"{kind!r}: {name}(x) for x of shape (3, 2, {n}) must have "
                                        f"shape {shape} (..., N, n{', m' if name == 'input_gain' else ''}), "
                                        f"got {got}")
        if not bool(torch.isfinite(value).all()):
            raise DynamicsError("kind", f"{kind!r}: {name}(x) is not finite at x ~ N(0, I)")
    if not (torch.allclose(f_row, f[1, 1], rtol=1e-10, atol=1e-12)
            and torch.allclose(g_row, g[1, 1], rtol=1e-10, atol=1e-12)):
        raise DynamicsError("kind", f"{kind!r} must act on the last axis, row by row: drift and "
                                    f"input_gain of one state (n,) must equal that row of a batch")
    # The leader sits at the origin; consensus to it needs the origin to be an equilibrium.
    if float(f0.abs().max()) > 1e-12:
        raise DynamicsError("kind", f"{kind!r}: drift(0) = {f0.flatten().tolist()} is not zero; the "
                                    f"leader sits at the origin, which must be an equilibrium "
                                    f"(shift the state so that it is)")
    return n, m


def check_regressor(model: ControlAffine, kind: str, dtype=torch.float64) -> int:
    """``p``, the number of parameters of ``model``'s regressor, after checking it at random
    states (the states of :func:`check_dynamics`): ``regressor(x)`` for ``x`` (3, 2, n) has
    shape (3, 2, n, p) and is finite, and where the model knows its true parameters (``theta``
    (p,)), ``regressor(x) @ theta`` is its drift. Raises :class:`DynamicsError` naming what is
    wrong (no regressor, its shape, or the identity)."""
    n = model.n_states
    x = _check_states(n, dtype)
    with torch.no_grad():
        try:
            Y = model.regressor(x)
        except NotImplementedError as err:
            raise DynamicsError("kind", f"{kind!r}: {err}") from None
        except Exception as err:
            raise DynamicsError("kind", f"{kind!r}: regressor fails on states of shape (3, 2, {n}): "
                                        f"{type(err).__name__}: {err}") from None
        got = tuple(Y.shape) if isinstance(Y, torch.Tensor) else type(Y).__name__
        if not isinstance(Y, torch.Tensor) or Y.ndim != 4 or tuple(Y.shape[:3]) != (3, 2, n) \
                or Y.shape[3] < 1:
            raise DynamicsError("kind", f"{kind!r}: regressor(x) for x of shape (3, 2, {n}) must have "
                                        f"shape (3, 2, {n}, p) (..., N, n, p: one row per state "
                                        f"component), got {got}")
        if not bool(torch.isfinite(Y).all()):
            raise DynamicsError("kind", f"{kind!r}: regressor(x) is not finite at x ~ N(0, I)")
        p = int(Y.shape[3])
        try:
            theta = model.true_parameters()
        except NotImplementedError:
            return p
        theta = torch.as_tensor(theta, dtype=dtype)
        if theta.ndim == 1:
            if theta.shape[0] != p:
                raise DynamicsError("kind", f"{kind!r}: theta has {theta.shape[0]} entries but the "
                                            f"regressor has p = {p} columns")
            model_drift = (Y @ theta[:, None])[..., 0]
            if not torch.allclose(model_drift, model.drift(x), rtol=1e-10, atol=1e-12):
                raise DynamicsError("kind", f"{kind!r}: regressor(x) @ theta differs from drift(x) "
                                            f"(by up to {float((model_drift - model.drift(x)).abs().max()):.3g}); "
                                            f"the drift must be Y(x) theta exactly")
    return p


def linearisation(model: ControlAffine, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """``A = df/dx (0)`` (n, n) and ``B = g(0)`` (n, m): the model linearised at the origin.

    ``x' = f(x) + g(x) u`` at ``(x, u) = (0, 0)`` with ``f(0) = 0``: the jacobian in ``u`` is
    ``g(0)`` and the one in ``x`` is ``df/dx(0)`` (the term ``dg/dx u`` vanishes at ``u = 0``).
    By autograd (``torch.func.jacrev``) on one agent.
    """
    n = model.n_states
    zero = torch.zeros(1, 1, n, dtype=dtype)  # one scenario, one agent
    A = torch.func.jacrev(lambda x: model.drift(x[None, None])[0, 0])(zero[0, 0])
    B = model.input_gain(zero)[0, 0]
    return A.detach(), B.detach()


class GroupedDynamics(ControlAffine):
    """A network of several models: ``models[k]`` drives the agents ``groups[k]`` (0-based).

    Each model is evaluated once on its own agents, (..., N_k, n), and the results are put back
    in agent order: one call per model, as the bases are grouped (:class:`aci.basis.NetworkBasis`).
    Every model has the same ``n`` and ``m``.
    """

    def __init__(self, models, groups, n_agents: int):
        super().__init__()
        self.models = nn.ModuleList(models)
        self.n_states = models[0].n_states
        self.n_inputs = models[0].n_inputs
        if any((mdl.n_states, mdl.n_inputs) != (self.n_states, self.n_inputs) for mdl in models):
            raise ValueError("every model of a network needs the same n_states and n_inputs")
        flat = [i for g in groups for i in g]
        if sorted(flat) != list(range(n_agents)):
            raise ValueError(f"groups must cover agents 0..{n_agents - 1} once each, got {groups}")
        self.groups = [list(g) for g in groups]
        for k, g in enumerate(groups):
            self.register_buffer(f"agents_{k}", torch.tensor(g, dtype=torch.long))
        # position of agent i in the concatenation of the groups
        self.register_buffer("order", torch.argsort(torch.tensor(flat, dtype=torch.long)))

    def _agents(self, k):
        return getattr(self, f"agents_{k}")

    def _each(self, name, x, axis):
        parts = [getattr(mdl, name)(x.index_select(-2, self._agents(k)))
                 for k, mdl in enumerate(self.models)]
        return torch.cat(parts, dim=axis).index_select(axis % parts[0].ndim, self.order)

    def drift(self, x):
        return self._each("drift", x, -2)

    def input_gain(self, x):
        return self._each("input_gain", x, -3)

    @property
    def has_regressor(self) -> bool:
        sizes = {mdl.theta.shape[-1] for mdl in self.models if hasattr(mdl, "regressor")}
        return all(hasattr(mdl, "regressor") for mdl in self.models) and len(sizes) == 1

    def regressor(self, x):
        """The agents' regressors, (..., N, n, p), where every model has one of the same ``p``."""
        if not self.has_regressor:
            raise NotImplementedError("not every model of this network has a regressor of one size")
        return self._each("regressor", x, -3)

    @property
    def theta(self) -> torch.Tensor:
        """Per-agent true parameters (N, p)."""
        if not self.has_regressor:
            raise NotImplementedError("not every model of this network has a regressor of one size")
        rows = [None] * sum(len(g) for g in self.groups)
        for mdl, g in zip(self.models, self.groups, strict=True):
            for pos, i in enumerate(g):
                rows[i] = mdl.theta if mdl.theta.ndim == 1 else mdl.theta[pos]
        return torch.stack(rows)

    def true_parameters(self) -> torch.Tensor:
        """:attr:`theta`, under the name the concurrent identifier uses: (N, p)."""
        return self.theta

    @property
    def n_parameters(self) -> int:
        return int(self.theta.shape[-1])


# ---------------------------------------------------------------------------- config checks
def dynamics_dimensions(d, where: str = "dynamics") -> tuple[int, int]:
    """``(n, m)`` of the configured model, after building and checking it
    (:func:`checked_dynamics`)."""
    return checked_dynamics(d, where)[1:]


def checked_dynamics(d, where: str = "dynamics") -> tuple[ControlAffine, int, int]:
    """The configured model in float64 and its ``(n, m)``, after building and checking it
    (:func:`build_dynamics`, :func:`check_dynamics`). Raises :class:`ConfigError` naming
    ``where``'s field."""
    if d.kind == "linear":
        A = as_array(d.A, f"{where}.A", ndim=2)
        B = as_array(d.B, f"{where}.B", ndim=2)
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
        model = build_dynamics(d)
        return (model, *check_dynamics(model, d.kind))
    except DynamicsError as err:
        raise ConfigError(f"{where}.{err.field}: {err}") from None


def regressor_size(cfg) -> int:
    """``p`` of every agent's model regressor (:func:`check_regressor`), one for
    the network; a ConfigError where a model has none, a malformed one, or sizes differ."""
    sizes = {}
    for i, d in enumerate(cfg.agent_dynamics()):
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
