"""State-derivative estimators (paper Sec. IV-A, docs/method.md#identifier).

:class:`DynamicNeuralIdentifier` is the dynamic neural network with RISE feedback of Bhasin et al.
(2013), one per agent, all agents vectorised. :class:`ExactIdentifier` returns the true closed-loop
derivative instead; it is for ablations and for tests against known answers.
:class:`ConcurrentIdentifier` learns a model linear in its parameters from a history stack
(docs/method.md#extrapolation).

All expose ``initial_state(x0, generator)`` and ``derivatives(x, u, u_applied, state)``, which
returns ``Fhat`` (B, N, n) and the time derivative of the identifier's own state (a dict of tensors
whose keys are ODE state components; empty for the exact identifier), and
``drift_model(X, state)``, the off-trajectory model of the drift at points ``X`` (B, P, N, n) for
Bellman-error extrapolation (docs/method.md#extrapolation). The concurrent identifier also has ``events(layout)``:
its stack update, a discrete event on the step grid.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .autodiff import value_and_derivative, value_and_jacobian
from .dynamics import ControlAffine, regressor_size
from .events import Event
from .linalg import eigh, eigvalsh
from .values import ConfigError, as_array, positive

PARAMETER_UPDATES = ("gradient", "least_squares", "authors")
"""How :class:`ConcurrentIdentifier` learns ``theta_hat`` from its stack."""

ELEMENTWISE_ACTIVATIONS = (nn.Sigmoid, nn.Tanh, nn.ReLU, nn.LeakyReLU, nn.ELU, nn.SiLU, nn.GELU,
                           nn.Softplus, nn.Identity)
"""Activations applied entry by entry: their jacobian is diagonal (one forward-mode pass)."""


def _per_agent(value, n_agents, dtype):
    t = torch.as_tensor(value, dtype=dtype)
    return t.expand(n_agents).clone() if t.ndim == 0 else t


class ExactIdentifier(nn.Module):
    """``Fhat_i = f_i(x_i) + g_i(x_i) u_i``: the identifier replaced by the true drift."""

    state_shapes: dict = {}

    def __init__(self, dynamics: ControlAffine):
        super().__init__()
        self.dynamics = dynamics

    def initial_state(self, x0, generator=None):
        return {}

    def derivatives(self, x, u, u_applied, state, g=None):
        g = self.dynamics.input_gain(x) if g is None else g
        return self.dynamics.drift(x) + (g @ u[..., None])[..., 0], {}

    def model_ready(self, state):
        """(B, N) bool: whether the off-trajectory model may be used (always: it is exact)."""
        return torch.ones(state["x"].shape[:2], dtype=torch.bool, device=state["x"].device)

    def drift_model(self, X, state):
        """The off-trajectory model: the true drift ``f(X)`` (B, P, N, n) at ``X`` (B, P, N, n)."""
        return self.dynamics.drift(X)


class DynamicNeuralIdentifier(nn.Module):
    """DNN state-derivative estimator with RISE feedback (docs/method.md#identifier).

    ``xhat' = Wf' s(Vf' xhat) + g(x) u_applied + mu``,
    ``mu = k_f (xtilde - xtilde(0)) + v``, ``v' = (k_f alpha_f + gamma_f) xtilde + beta_1f sgn(xtilde)``,
    ``Wf' = proj(Gamma_wf s' Vf' xhat' xtilde')``, ``Vf' = proj(Gamma_vf xhat' xtilde' Wf' s')``,
    with ``xtilde = x - xhat`` and ``s(z) = [act(z); 1]``. ``s'`` is the jacobian of the activation,
    from autograd, with a zero bias row. The estimate under the policy (no probe) is
    ``Fhat = Wf' s(Vf' xhat) + g(x) u + mu``.

    State components (per scenario ``B`` and agent ``N``): ``xhat`` (B, N, n), ``identifier_W``
    (B, N, M_f + 1, n), ``identifier_V`` (B, N, n, M_f), ``rise_v`` (B, N, n) and ``xtilde0``
    (B, N, n), constant, kept in the state so that a batch of scenarios and a resumed run carry it.

    Gains are scalars or per-agent tensors (N,). ``weight_bound`` bounds the Frobenius norm of each
    weight matrix by projection (``inf``: inactive, and not evaluated). ``s'`` comes from one
    forward-mode pass when the activation is elementwise (``elementwise``; by default, when it is
    one of :data:`ELEMENTWISE_ACTIVATIONS`), else from one pass per hidden unit. An elementwise
    ``s'`` is diagonal and is kept as its diagonal: its products with vectors are entrywise.
    """

    def __init__(self, dynamics: ControlAffine, n_agents: int, *, n_hidden: int = 5,
                 k_f=600.0, alpha_f=300.0, gamma_f=5.0, beta_1f=0.2, gamma_wf=0.1,
                 gamma_vf=0.1, weight_bound=float("inf"), init_range: float = 1.0,
                 activation: nn.Module | None = None, elementwise: bool | None = None,
                 dtype=torch.float64):
        super().__init__()
        self.dynamics = dynamics
        self.n_agents, self.n_hidden = n_agents, n_hidden
        self.n_states = dynamics.n_states
        self.init_range = init_range
        self.activation = nn.Sigmoid() if activation is None else activation
        if elementwise is None:
            elementwise = isinstance(self.activation, ELEMENTWISE_ACTIVATIONS)
        self.elementwise = elementwise
        for name, value in dict(k_f=k_f, alpha_f=alpha_f, gamma_f=gamma_f, beta_1f=beta_1f,
                                gamma_wf=gamma_wf, gamma_vf=gamma_vf,
                                weight_bound=weight_bound).items():
            self.register_buffer(name, _per_agent(value, n_agents, dtype))
        self.has_bound = bool(torch.isfinite(self.weight_bound).any())
        n, m = self.n_states, n_hidden
        self.state_shapes = {"xhat": (n,), "identifier_W": (m + 1, n),
                             "identifier_V": (n, m), "rise_v": (n,), "xtilde0": (n,)}

    def initial_state(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """``xhat(0) = x(0)`` (so ``xtilde(0) = 0``), weights uniform in ``[-r, r]``, ``v(0) = 0``."""
        B, N, n = x0.shape
        m, r = self.n_hidden, self.init_range

        def uniform(*shape):
            u = torch.rand(*shape, generator=generator, dtype=x0.dtype, device="cpu")
            return ((2 * u - 1) * r).to(x0.device)

        xhat = x0.clone()
        return {"xhat": xhat, "identifier_W": uniform(B, N, m + 1, n),
                "identifier_V": uniform(B, N, n, m), "rise_v": torch.zeros_like(x0),
                "xtilde0": x0 - xhat}

    def _features(self, z):
        """``s(z)`` (..., M_f + 1) and ``s'(z)``: (..., M_f), its diagonal, for an elementwise
        activation, else (..., M_f + 1, M_f) with a zero bias row. ``s'`` from autograd."""
        if self.elementwise:
            a, slope = value_and_derivative(self.activation, z)
            return torch.cat([a, torch.ones_like(a[..., :1])], dim=-1), slope
        a, jac = value_and_jacobian(self.activation, z)
        s = torch.cat([a, torch.ones_like(a[..., :1])], dim=-1)
        ds = torch.cat([jac, torch.zeros_like(jac[..., :1, :])], dim=-2)
        return s, ds

    def _weight_rates(self, W, V, ds, xhat_dot, xtilde):
        """``Wf' = Gamma_wf s' Vf' xhat' xtilde'`` (M_f+1, n), ``Vf' = Gamma_vf xhat' xtilde' Wf' s'``
        (n, M_f), per scenario and agent, before projection."""
        V_xhat_dot = (V.transpose(-1, -2) @ xhat_dot[..., None])[..., 0]  # (B, N, M_f)
        W_xtilde = (W @ xtilde[..., None])[..., 0]  # (B, N, M_f + 1)
        if self.elementwise:  # s' = [diag(slope); 0]
            a = torch.cat([ds * V_xhat_dot, torch.zeros_like(V_xhat_dot[..., :1])], dim=-1)
            b = W_xtilde[..., :-1] * ds
        else:
            a = (ds @ V_xhat_dot[..., None])[..., 0]
            b = (W_xtilde[..., None, :] @ ds)[..., 0, :]
        W_dot = self.gamma_wf[:, None, None] * (a[..., :, None] * xtilde[..., None, :])
        V_dot = self.gamma_vf[:, None, None] * (xhat_dot[..., :, None] * b[..., None, :])
        return W_dot, V_dot

    @staticmethod
    def _project(weights, rate, bound):
        """Keep ``||weights||_F <= bound``: drop the outward radial part of ``rate`` on the boundary."""
        flat_w = weights.flatten(-2)
        flat_r = rate.flatten(-2)
        norm2 = (flat_w * flat_w).sum(-1)
        outward = (flat_w * flat_r).sum(-1)
        active = (norm2 >= bound**2) & (outward > 0)
        radial = torch.where(active, outward / norm2.clamp_min(1e-300), torch.zeros_like(norm2))
        return rate - radial[..., None, None] * weights

    def derivatives(self, x, u, u_applied, state, g=None):
        """``Fhat`` (B, N, n) and the identifier's state derivatives (docs/method.md#identifier)."""
        g = self.dynamics.input_gain(x) if g is None else g
        xhat, W, V, v = state["xhat"], state["identifier_W"], state["identifier_V"], state["rise_v"]
        xtilde = x - xhat
        z = (V.transpose(-1, -2) @ xhat[..., None])[..., 0]  # Vf' xhat, (B, N, M_f)
        s, ds = self._features(z)
        fhat = (W.transpose(-1, -2) @ s[..., None])[..., 0]
        k = self.k_f[:, None]
        mu = k * (xtilde - state["xtilde0"]) + v
        g_u = (g @ u[..., None])[..., 0]
        g_u_applied = (g @ u_applied[..., None])[..., 0]
        xhat_dot = fhat + g_u_applied + mu
        F_hat = fhat + g_u + mu
        v_dot = (k * self.alpha_f[:, None] + self.gamma_f[:, None]) * xtilde \
            + self.beta_1f[:, None] * torch.sign(xtilde)
        W_dot, V_dot = self._weight_rates(W, V, ds, xhat_dot, xtilde)
        if self.has_bound:
            W_dot = self._project(W, W_dot, self.weight_bound)
            V_dot = self._project(V, V_dot, self.weight_bound)
        return F_hat, {"xhat": xhat_dot, "identifier_W": W_dot, "identifier_V": V_dot,
                       "rise_v": v_dot, "xtilde0": torch.zeros_like(xtilde)}

    def model_ready(self, state):
        """(B, N) bool: always; the network part is a model from the start (a poor one at
        first: docs/method.md#extrapolation)."""
        return torch.ones(state["x"].shape[:2], dtype=torch.bool, device=state["x"].device)

    def drift_model(self, X, state):
        """The off-trajectory model ``Wf' s(Vf' X)`` (B, P, N, n) at ``X`` (B, P, N, n): the
        network part only, as the RISE term lives on the trajectory (docs/method.md#extrapolation). The weights
        (B, N, ...) are shared by the ``P`` points."""
        W, V = state["identifier_W"][:, None], state["identifier_V"][:, None]
        z = (V.transpose(-1, -2) @ X[..., None])[..., 0]  # (B, P, N, M_f)
        a = self.activation(z)
        s = torch.cat([a, torch.ones_like(a[..., :1])], dim=-1)
        return (W.transpose(-1, -2) @ s[..., None])[..., 0]


class ConcurrentIdentifier(nn.Module):
    """Concurrent learning of a model linear in its parameters (kind ``concurrent``;
    docs/method.md#extrapolation).

    ``f_hat(x) = Y(x) theta_hat`` with the known regressor ``Y`` of the dynamics
    (:meth:`~aci.dynamics.ControlAffine.regressor`, (..., n, p)), and

    ``xhat' = Y(x) theta_hat + g(x) u_applied + k xtilde``, ``xtilde = x - xhat``,
    ``theta_hat' = Gamma_theta Y(x)' xtilde
    + k_theta Gamma_theta (1/M) sum_j Yint_j' (dint_j - Yint_j theta_hat)``,

    with ``Gamma_theta = gamma_theta I`` and the sum over the filled entries of a history stack of
    ``M`` entries. The stack's data come from integral concurrent learning (ICL): over a window
    ``[t - Delta, t]``, ``x(t) - x(t - Delta) - int g u_applied = (int Y) theta*`` exactly, so an
    entry is ``Yint = int Y`` (n, p) and ``dint = x(t) - x(t - Delta) - int g u_applied`` (n),
    and no derivative of ``x`` is estimated. The integrals are ODE states (``icl_regressor``,
    ``icl_input``, with ``icl_start = x(t - Delta)``), integrated with the rest of the state, so
    an entry's error is the integrator's. At each window end, an :class:`~aci.events.Event` every
    ``Delta`` seconds on the step grid (:meth:`events`), the entry is offered to the stack
    (:meth:`offer`) and the accumulators restart.

    The stack fills with the first ``M`` entries; after that a new entry replaces the one whose
    replacement most increases ``lambda_min(sum_j Yint_j' Yint_j)``, or is dropped if none does.

    ``parameter_update = "authors"`` is the authors' code (docs/concurrent_identifier.md): no ``Gamma_theta Y' xtilde``
    term, the stack's sum divided by the number of filled entries ``c`` (not ``M``; no term while
    the stack is empty), and the stack's entries read as window means, ``Yint / Delta`` and ``dint /
    Delta``: ``theta_hat' = k_theta Gamma_theta (1/c) sum_j (Yint_j / Delta)' (dint_j - Yint_j
    theta_hat) / Delta``. A window mean is derivative-scale data without a derivative estimate
    (``dint / Delta`` is the mean of ``x' - g u_applied`` over the window, equal to ``(Yint / Delta)
    theta*``), so the authors' gains learn at their rate, where the raw integrals would scale the
    term by ``Delta^2``. The authors' stack holds samples of ``Y(x)`` and ``x'`` at instants; with
    a smooth state over ``Delta`` the two differ by ``O(Delta)`` in the regressor, not in the
    fixed point (every entry still satisfies the data equation at ``theta*``).

    ``parameter_update = "least_squares"`` replaces the ``theta_hat`` flow by the stack's
    least-squares solution, set at every window end right after the stack update and held in
    between (``theta_hat' = 0``): ``theta_hat <- theta_hat + S^+ (sum_j Yint_j' dint_j - S
    theta_hat)``, ``S = sum_j Yint_j' Yint_j`` and ``S^+`` its pseudo-inverse
    (:meth:`least_squares`; directions the stack leaves undetermined keep the estimate). Its
    accuracy does not depend on ``lambda_min(S)`` the way the flow's rate does: an RK4 step
    advances ``x`` and the ICL integrals with the same stages, and the true drift is ``Y theta*``
    exactly, so every entry satisfies ``dint = Yint theta*`` up to rounding, and the solution is
    ``theta*`` to rounding over ``lambda_min(S)``.

    State components per scenario ``B`` and agent ``N``: ``xhat`` (B, N, n), ``theta_hat``
    (B, N, p), ``icl_regressor`` (B, N, n, p), ``icl_input`` (B, N, n), ``icl_start`` (B, N, n),
    ``stack_regressor`` (B, N, M, n, p), ``stack_data`` (B, N, M, n) and ``stack_count`` (B, N),
    the number of filled entries (a float). Only ``xhat``, ``theta_hat`` and the accumulators
    move between events; the stack is constant there and is part of the checkpoint like any
    state. With per-agent stack sizes, ``M`` is the largest and agent ``i`` uses its first
    ``M_i`` slots.

    Gains (scalars or per-agent (N,)): ``gain`` (k), ``gamma_theta``, ``k_theta``,
    ``stack_size`` (M, integers), ``window`` (Delta in seconds: a whole number of steps, checked
    when the integrator schedules the event). ``initial_parameters``: ``theta_hat(0)``, a scalar,
    (p,) or (N, p). Authors' gains (docs/method.md#extrapolation): k = 10, Gamma_theta = 20 I, k_theta = 30, M = 30.
    """

    def __init__(self, dynamics: ControlAffine, n_agents: int, *, gain=10.0, gamma_theta=20.0,
                 k_theta=30.0, stack_size=30, window=0.1, initial_parameters=0.0,
                 ready_eigenvalue=0.0, parameter_update="gradient", dtype=torch.float64):
        super().__init__()
        if parameter_update not in PARAMETER_UPDATES:
            raise ValueError(f"parameter_update: expected one of {', '.join(PARAMETER_UPDATES)}, "
                             f"got {parameter_update!r}")
        self.parameter_update = parameter_update
        self.dynamics = dynamics
        self.ready_eigenvalue = float(ready_eigenvalue)
        self.n_agents = n_agents
        n = dynamics.n_states
        p = dynamics.regressor(torch.zeros(1, n_agents, n, dtype=dtype)).shape[-1]
        self.n_states, self.n_parameters = n, p
        for name, value in dict(gain=gain, gamma_theta=gamma_theta, k_theta=k_theta).items():
            self.register_buffer(name, _per_agent(value, n_agents, dtype))
        sizes = torch.as_tensor(stack_size, dtype=torch.int64).expand(n_agents)
        self.stack_sizes = tuple(int(v) for v in sizes)
        M = max(self.stack_sizes)
        self.register_buffer("stack_slots", torch.arange(M)[None, :] < sizes[:, None])  # (N, M)
        self.register_buffer("stack_capacity", sizes.to(dtype))
        self.window = tuple(float(v) for v in _per_agent(window, n_agents, torch.float64))
        self.register_buffer("window_squared", _per_agent(window, n_agents, dtype) ** 2)
        theta0 = torch.as_tensor(initial_parameters, dtype=dtype)
        self.register_buffer("initial_parameters", theta0.expand(n_agents, p).clone())
        self.state_shapes = {"xhat": (n,), "theta_hat": (p,), "icl_regressor": (n, p),
                             "icl_input": (n,), "icl_start": (n,),
                             "stack_regressor": (M, n, p), "stack_data": (M, n),
                             "stack_count": ()}

    def initial_state(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """``xhat(0) = x(0)``, ``theta_hat(0) = initial_parameters``, empty accumulators (the
        first window starts at ``t = 0``) and an empty stack; nothing is drawn."""
        B, N, n = x0.shape
        M, p = self.stack_slots.shape[1], self.n_parameters
        zeros = lambda *shape: x0.new_zeros(B, N, *shape)  # noqa: E731
        theta = self.initial_parameters.to(x0).expand(B, N, p).clone()
        return {"xhat": x0.clone(), "theta_hat": theta, "icl_regressor": zeros(n, p),
                "icl_input": zeros(n), "icl_start": x0.clone(),
                "stack_regressor": zeros(M, n, p), "stack_data": zeros(M, n),
                "stack_count": zeros()}

    def derivatives(self, x, u, u_applied, state, g=None):
        """``Fhat`` (B, N, n) and the identifier's state derivatives.

        ``Fhat = Y(x) theta_hat + g(x) u + k xtilde`` is the estimate under the policy's input
        ``u``, without the probe (docs/method.md#identifier's definition); ``xhat`` and the ICL input
        integral are driven by the applied input ``u_applied = u + probe``.
        """
        g = self.dynamics.input_gain(x) if g is None else g
        Y = self.dynamics.regressor(x)  # (B, N, n, p)
        theta = state["theta_hat"]
        fhat = (Y @ theta[..., None])[..., 0]
        xtilde = x - state["xhat"]
        feedback = self.gain[:, None] * xtilde
        g_u = (g @ u[..., None])[..., 0]
        g_u_applied = (g @ u_applied[..., None])[..., 0]
        Ys, ds = state["stack_regressor"], state["stack_data"]
        zero = torch.zeros_like
        if self.parameter_update == "least_squares":
            theta_dot = zero(theta)  # set at the window ends (update_stack), held in between
        else:
            residual = ds - (Ys @ theta[:, :, None, :, None])[..., 0]  # (B, N, M, n)
            filled = self._filled(state["stack_count"])  # (B, N, M)
            stack_term = torch.einsum("bnjdp,bnjd->bnp", Ys, residual * filled[..., None])
            if self.parameter_update == "authors":
                # window means (Yint / Delta, dint / Delta), averaged over the filled entries
                per_entry = self.k_theta / self.window_squared  # (N,)
                count = state["stack_count"].clamp_min(1.0)  # an empty stack's sum is 0
                theta_dot = (self.gamma_theta * per_entry)[:, None] * stack_term / count[..., None]
            else:
                concurrent = (self.k_theta / self.stack_capacity)[:, None] * stack_term
                theta_dot = self.gamma_theta[:, None] * (
                    (Y.transpose(-1, -2) @ xtilde[..., None])[..., 0] + concurrent)
        return fhat + g_u + feedback, {
            "xhat": fhat + g_u_applied + feedback, "theta_hat": theta_dot,
            "icl_regressor": Y, "icl_input": g_u_applied, "icl_start": zero(x),
            "stack_regressor": zero(Ys), "stack_data": zero(ds),
            "stack_count": zero(state["stack_count"])}

    def model_ready(self, state):
        """(B, N) bool: the history stack is full (``stack_count >= stack_size``) and, where
        ``ready_eigenvalue > 0``, its ``lambda_min`` is at least that.

        Until then ``theta_hat`` rests on too few windows to be trusted off the trajectory, and
        a critic evaluated with it can come out indefinite (seen on the single agent: the
        actor followed it and the state diverged by 2 s); extrapolation sets those agents'
        critics to their actors' weights, so their policies stand still
        (:meth:`aci.closed_loop.ClosedLoop.redraw_points`).
        """
        full = state["stack_count"] >= self.stack_capacity - 0.5
        if self.ready_eigenvalue <= 0:
            return full
        return full & (self.stack_eigenvalue(state) >= self.ready_eigenvalue)

    def drift_model(self, X, state):
        """The off-trajectory model ``Y(X) theta_hat`` (B, P, N, n) at ``X`` (B, P, N, n), with
        ``theta_hat`` (B, N, p) shared by the ``P`` points."""
        return (self.dynamics.regressor(X) @ state["theta_hat"][:, None, :, :, None])[..., 0]

    def _filled(self, count):
        """(B, N, M) float: 1 at the filled slots ``j < count``."""
        slots = torch.arange(self.stack_slots.shape[1], device=count.device, dtype=count.dtype)
        return (slots < count[..., None]).to(count.dtype)

    @staticmethod
    def stack_information(stack_regressor):
        """``sum_j Yint_j' Yint_j`` (B, N, p, p); empty slots hold zeros and add nothing."""
        return torch.einsum("bnjdp,bnjdq->bnpq", stack_regressor, stack_regressor)

    def stack_eigenvalue(self, state):
        """``lambda_min(sum_j Yint_j' Yint_j)`` (B, N): the rank condition to log (docs/method.md#extrapolation)."""
        return eigvalsh(self.stack_information(state["stack_regressor"]))[..., 0]

    def offer(self, stack_regressor, stack_data, stack_count, new_regressor, new_data):
        """The stack after offering every agent the entry ``(new_regressor (B, N, n, p),
        new_data (B, N, n))``: ``(stack_regressor, stack_data, stack_count)``.

        While ``count < M_i`` the entry fills slot ``count``. A full stack evaluates all ``M``
        replacements at once, with ``lambda_min`` of the current sum: ``eigvalsh`` of
        ``M + 1`` matrices p x p per agent. The one that gives the largest ``lambda_min``
        (the first, on a tie) replaces its slot if that is larger than now; otherwise the entry
        is dropped. Branch-free: it runs inside a compiled event.
        """
        valid = self.stack_slots  # (N, M)
        M = valid.shape[1]
        slots = torch.arange(M, device=stack_count.device, dtype=stack_count.dtype)
        filling = stack_count < self.stack_capacity  # (B, N)
        fill_slot = slots == stack_count[..., None]  # (B, N, M)
        per_entry = torch.einsum("bnjdp,bnjdq->bnjpq", stack_regressor, stack_regressor)
        total = per_entry.sum(dim=2)  # (B, N, p, p)
        new = new_regressor.transpose(-1, -2) @ new_regressor
        candidates = total[:, :, None] - per_entry + new[:, :, None]  # (B, N, M, p, p)
        smallest = eigvalsh(torch.cat([total[:, :, None], candidates], dim=2))[..., 0]
        now = smallest[..., 0]
        after = torch.where(valid, smallest[..., 1:], torch.full_like(smallest[..., 1:], -math.inf))
        best_value, best = after.max(dim=-1)
        replace_slot = (slots == best[..., None].to(slots.dtype)) & (best_value > now)[..., None]
        write = torch.where(filling[..., None], fill_slot, replace_slot)  # (B, N, M)
        stack_regressor = torch.where(write[..., None, None], new_regressor[:, :, None],
                                      stack_regressor)
        stack_data = torch.where(write[..., None], new_data[:, :, None], stack_data)
        return stack_regressor, stack_data, stack_count + filling.to(stack_count.dtype)

    @staticmethod
    def least_squares(stack_regressor, stack_data, theta):
        """The stack's least-squares parameters (B, N, p), as a step from ``theta``:
        ``theta + S^+ (sum_j Yint_j' dint_j - S theta)`` with ``S = sum_j Yint_j' Yint_j`` and
        ``S^+`` its pseudo-inverse over the eigenvalues above ``1e-13 lambda_max(S)``
        (``eigh``). Where the stack determines ``theta`` this is the least-squares solution,
        with no ridge bias; along directions it leaves undetermined ``theta`` stays where it is
        (an empty stack returns ``theta``). Empty slots hold zeros and add nothing."""
        S = ConcurrentIdentifier.stack_information(stack_regressor)
        b = torch.einsum("bnjdp,bnjd->bnp", stack_regressor, stack_data)
        values, vectors = eigh(S)
        kept = values > 1e-13 * values[..., -1:]
        inverse = torch.where(kept, 1 / torch.where(kept, values, torch.ones_like(values)),
                              torch.zeros_like(values))
        residual = b - (S @ theta[..., None])[..., 0]
        step = vectors @ (inverse[..., None] * (vectors.transpose(-1, -2) @ residual[..., None]))
        return theta + step[..., 0]

    def update_stack(self, layout, y, due=None):
        """The window end for the agents ``due`` (N,) bool (default all), on the flat state
        ``y`` (B, D) laid out by ``layout``: offer the window's ICL entry to the stack and
        restart the accumulators at the current ``x`` (and, with ``least_squares``, set
        ``theta_hat`` to the stack's solution). Returns ``(y, None)``."""
        p = layout.unpack(y)
        x = p["x"]
        entry = (p["icl_regressor"], x - p["icl_start"] - p["icl_input"])
        Ys, ds, count = self.offer(p["stack_regressor"], p["stack_data"], p["stack_count"], *entry)
        theta = p["theta_hat"]
        if self.parameter_update == "least_squares":
            theta = self.least_squares(Ys, ds, theta)
        if due is None:
            due = torch.ones(self.n_agents, dtype=torch.bool, device=y.device)
        at = lambda t: due.reshape(1, -1, *([1] * (t.ndim - 2)))  # noqa: E731
        keep = lambda new, old: torch.where(at(old), new, old)  # noqa: E731
        icl_regressor = p["icl_regressor"]
        new = dict(p, stack_regressor=keep(Ys, p["stack_regressor"]),
                   stack_data=keep(ds, p["stack_data"]),
                   stack_count=keep(count, p["stack_count"]),
                   theta_hat=keep(theta, p["theta_hat"]),
                   icl_regressor=keep(torch.zeros_like(icl_regressor), icl_regressor),
                   icl_input=keep(torch.zeros_like(x), p["icl_input"]),
                   icl_start=keep(x, p["icl_start"]))
        return layout.pack(new), None

    def events(self, layout) -> list[Event]:
        """The stack update every ``window`` seconds per agent, on the flat state laid out by
        ``layout`` (the closed loop's). It changes the rate of ``theta_hat``."""
        return [Event("concurrent_stack", self.window,
                      lambda y, due, k: self.update_stack(layout, y, due))]


# ---------------------------------------------------------------------------- config checks
MAX_HIDDEN = 1000
"""Hidden units per identifier: far beyond any use for these agents, and far below sizes that
exhaust memory or overflow torch's size arguments."""


def build_identifier(ic, dynamics: ControlAffine, n_agents: int, dtype=torch.float64) -> nn.Module:
    """The identifier of a checked ``identifier`` section (:class:`~aci.config.IdentifierConfig`,
    :func:`check_identifier_config`) for ``n_agents`` agents of ``dynamics``, in ``dtype``:
    ``exact`` (:class:`ExactIdentifier`), ``concurrent`` (:class:`ConcurrentIdentifier`) or
    ``dnn`` (:class:`DynamicNeuralIdentifier`)."""
    if ic.kind == "exact":
        return ExactIdentifier(dynamics)
    if ic.kind == "concurrent":
        return ConcurrentIdentifier(
            dynamics, n_agents, gain=ic.gain, gamma_theta=ic.gamma_theta, k_theta=ic.k_theta,
            stack_size=ic.stack_size, window=ic.window,
            initial_parameters=ic.initial_parameters, ready_eigenvalue=ic.ready_eigenvalue,
            parameter_update=ic.parameter_update,
            dtype=dtype)
    return DynamicNeuralIdentifier(
        dynamics, n_agents, n_hidden=ic.n_hidden, k_f=ic.k_f, alpha_f=ic.alpha_f,
        gamma_f=ic.gamma_f, beta_1f=ic.beta_1f, gamma_wf=ic.gamma_wf, gamma_vf=ic.gamma_vf,
        weight_bound=ic.weight_bound, init_range=ic.init_range, dtype=dtype)


def identifier_initial_norm(ident, n: int) -> float:
    """The largest Frobenius norm an initial identifier weight matrix can have.

    ``What_f`` is (M_f + 1) x n and ``Vhat_f`` is n x M_f, entries uniform in
    ``[-init_range, init_range]``: the worst draw, every entry at +-init_range, has norm
    ``sqrt((M_f + 1) n) init_range`` (``What_f``, the larger).
    """
    return math.sqrt((ident.n_hidden + 1) * n) * ident.init_range


def check_concurrent_config(ident, cfg, n: int,
                         step_size: float) -> None:
    """The ``concurrent`` identifier's fields (docs/method.md#extrapolation)."""
    p = regressor_size(cfg)
    for name in ("gain", "gamma_theta", "k_theta", "window"):
        positive(getattr(ident, name), f"identifier.{name}")
    positive(ident.ready_eigenvalue, "identifier.ready_eigenvalue", allow_zero=True)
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
    theta0 = as_array(ident.initial_parameters, "identifier.initial_parameters", 1) \
        if isinstance(ident.initial_parameters, (list, tuple)) \
        else as_array(ident.initial_parameters, "identifier.initial_parameters", 0)
    if theta0.ndim == 1 and theta0.size != p:
        raise ConfigError(f"identifier.initial_parameters: expected a scalar or {p} numbers (the "
                          f"parameters of Y(x) for dynamics {cfg.dynamics.kind}), got {theta0.size}")


def check_identifier_config(cfg, n: int | None) -> None:
    """The ``identifier`` section of ``cfg``; ``n`` is the state size (None: the model is invalid)."""
    ident = cfg.identifier
    if ident.kind not in ("dnn", "exact", "concurrent"):
        raise ConfigError(f"identifier.kind: must be dnn, exact or concurrent, got {ident.kind!r}")
    if ident.kind == "concurrent" and n is not None:
        check_concurrent_config(ident, cfg, n, cfg.solver.step_size)
    if not 1 <= ident.n_hidden <= MAX_HIDDEN:
        raise ConfigError(f"identifier.n_hidden: must lie in [1, {MAX_HIDDEN}], got "
                          f"{ident.n_hidden}")
    for name in ("k_f", "alpha_f", "gamma_f", "beta_1f", "gamma_wf", "gamma_vf"):
        positive(getattr(ident, name), f"identifier.{name}")
    positive(ident.weight_bound, "identifier.weight_bound", allow_inf=True)
    positive(ident.init_range, "identifier.init_range", allow_zero=True)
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
