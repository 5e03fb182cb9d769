"""The closed-loop right-hand side over all states (docs/method.md#cost to #critic-and-actor).

``ClosedLoop.forward(t, y)`` stacks the time derivatives of every component: the agents (x), the
identifiers, the critics (Wc, gamma), the actors (Wa) and the accumulated cost. One evaluation,
for all scenarios and agents at once, is:

1. ``e = Upsilon(x)``; ``E_i`` gathered over the critic support ``S_i``, by default
   ``sorted({i} | N_i)`` (docs/method.md#critic-support).
2. ``sigma_i(E_i)`` and ``d sigma_i / d e_k`` by autograd (:class:`~aci.basis.NetworkBasis`).
3. ``L_sigma_i`` and the policy ``u_i``; the applied input ``u_i + probe_i(t)``.
4. The identifier's ``Fhat_i`` (under ``u_i``, no probe) and its own state derivatives.
5. ``omega_i = sum_k sigma_{i,e_k} Upsilon_k(Fhat)``: ``Upsilon_k`` needs ``Fhat`` of ``k``'s
   in-neighbours, so agent ``i`` uses data of its two-hop neighbourhood and nothing else (with
   the default support; a wider one reaches one hop beyond ``S_i``).
6. ``r_i``, ``delta_i = r_i + Wc_i' omega_i`` and the critic and actor updates.

With messages (:mod:`aci.channels`) steps 1 and 5 and the points read each agent's view of
the others instead of their current values. Nothing here logs or mutates: it is called at
Runge-Kutta stage times.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .actor import Actor
from .basis import QuadraticBasis, StackedQuadraticBasis
from .channels import Channels
from .compiling import compiled
from .critic import Critic
from .dynamics import ControlAffine
from .events import Event
from .extrapolation import Extrapolation
from .graph import Graph
from .linalg import spectral_norm
from .probe import Probe
from .stability_gate import StabilityGate
from .state import StateLayout

POINT_BLOCK = 20_000
"""Agents times points of one block of the points' evaluation (:meth:`ClosedLoop.evaluate_at_points`).
At N = 1000, P = 54 the eager evaluation took 215 ms in blocks against 370 ms whole; compiled,
46 ms either way (one process, load 3)."""


class Evaluation(NamedTuple):
    """Every intermediate quantity of one right-hand-side evaluation (batch-first shapes)."""

    parts: dict          # the state components, unpacked
    error: torch.Tensor  # e (B, N, n)
    features: torch.Tensor  # sigma (B, N, M)
    policy: torch.Tensor  # u (B, N, m), without the probe
    applied_input: torch.Tensor  # u + probe (B, N, m)
    derivative_estimate: torch.Tensor  # Fhat (B, N, n)
    regressor: torch.Tensor  # omega (B, N, M)
    instantaneous_cost: torch.Tensor  # r (B, N)
    bellman_error: torch.Tensor  # delta (B, N)
    derivatives: dict  # d/dt of every state component
    policy_jacobian: torch.Tensor  # L_sigma (B, N, n, M)
    input_gain: torch.Tensor  # g(x) (B, N, n, m)


class PointTerms(NamedTuple):
    """Sections 1-4 at the extrapolation points (B, P, N, ...): :meth:`ClosedLoop.point_terms`."""

    regressor: torch.Tensor  # omega (B, P, N, M)
    instantaneous_cost: torch.Tensor  # r (B, P, N)
    bellman_error: torch.Tensor  # delta (B, P, N)
    policy_jacobian: torch.Tensor  # L_sigma (B, P, N, n, M)
    input_gain: torch.Tensor  # g (B, P, N, n, m)


class StiffData(NamedTuple):
    """What the split integrator carries from an evaluation to the critic flow and to
    :meth:`ClosedLoop.refresh` (batch-first shapes).

    ``policy_jacobian`` and ``input_gain`` are ``None`` unless the actor's rate needs them (its
    optional ``eta_a1`` term): fewer tensors cross the compiled step's boundary.
    """

    regressor: torch.Tensor  # omega (B, N, M)
    instantaneous_cost: torch.Tensor  # r (B, N)
    policy_jacobian: torch.Tensor | None  # L_sigma (B, N, n, M)
    input_gain: torch.Tensor | None  # g(x) (B, N, n, m)


class ClosedLoop(nn.Module):
    """The decentralized ACI network as one ODE ``y' = F(t, y)`` with ``y`` of shape (B, D).

    Parameters
    ----------
    graph : Graph
    dynamics : ControlAffine
        The true agents (the plant).
    identifier : DynamicNeuralIdentifier or ExactIdentifier
    critic : Critic
    actor : Actor
    state_weights : tensor (N, K, n, n)
        Per support slot: ``Q_ii`` at the slot of ``i``, ``a_ij Q_ij`` at the slot of ``j`` in
        ``N_i``, zero elsewhere.
    input_weights : tensor (N, m, m)
        ``R_i``.
    probe : Probe
    extrapolation : Extrapolation, optional
        Bellman-error extrapolation at hypothetical points (:mod:`aci.extrapolation`).
    gate : StabilityGate, optional
        With the ``evaluation`` update: the actors' targets are gated to keep the linearised
        loop stable (:mod:`aci.stability_gate`).
    channels : Channels, optional
        Explicit messages (:mod:`aci.channels`): each agent reads the others through its view;
        ``None``: ideal channels, the paper's setting.
    """

    def __init__(self, graph: Graph, dynamics: ControlAffine, identifier: nn.Module,
                 critic: Critic, actor: Actor, state_weights: torch.Tensor,
                 input_weights: torch.Tensor, probe: Probe,
                 extrapolation: Extrapolation | None = None, gate: StabilityGate | None = None,
                 channels: Channels | None = None):
        super().__init__()
        self.extrapolation, self.gate, self.channels = extrapolation, gate, channels
        self._point_evaluation = self.evaluate_at_points
        self.graph = graph
        self.ops = graph.operators(state_weights.dtype)
        self.dynamics, self.identifier = dynamics, identifier
        self.critic, self.actor, self.probe = critic, actor, probe
        self.register_buffer("state_weights", state_weights)
        self.register_buffer("input_weights", input_weights)
        self.register_buffer("input_weights_inv", torch.linalg.inv(input_weights))
        N, n, M = graph.n_agents, dynamics.n_states, critic.n_basis
        self.carries_gain = critic.flows
        """Whether the state holds the critic gain ``gamma`` (N, M, M): only where the critic
        flows. Under extrapolation's ``evaluation`` update ``gamma`` never moves from ``gamma(0)``
        (it enters only the logged ``rho``), and at ``M = 36`` it would be 1,296 of an agent's
        ~1,800 numbers: :meth:`critic_gain` gives ``gamma(0)`` there instead."""
        gain = {"critic_gain": (M, M)} if self.carries_gain else {}
        shapes = {"x": (n,), **identifier.state_shapes, "critic_weights": (M,), **gain,
                  "actor_weights": (M,), "cost": (),
                  **(extrapolation.state_shapes if extrapolation is not None else {}),
                  **(channels.state_shapes if channels is not None else {})}
        self.layout = StateLayout(N, shapes)
        # The split integrator keeps the critic (the stiff part, adjacent in the layout) apart
        # from the rest: its Runge-Kutta stages then never copy or combine the critic's gain.
        critic_names = ("critic_weights", *gain)
        self.nonstiff_layout = StateLayout(
            N, {k: v for k, v in shapes.items() if k not in critic_names})
        self.critic_layout = StateLayout(N, {k: shapes[k] for k in critic_names})
        self._critic_columns = (self.layout.slices["critic_weights"].start,
                                self.layout.slices[critic_names[-1]].stop)
        self.n_agents, self.n_states, self.n_inputs, self.n_basis = N, n, dynamics.n_inputs, M
        quadratic = all(isinstance(m, (QuadraticBasis, StackedQuadraticBasis))
                        for m in critic.basis.unit_modules)
        self.directional = quadratic or any(spec != "neighbourhood" for spec in graph.support_specs)
        """Whether :meth:`policy_terms` and :meth:`regressor` take directional derivatives of
        the bases (``L_sigma``: ``n`` of them; ``omega``: one, ``n + 1`` in all) instead of the
        full jacobian ``d sigma_i / d e_k`` (``K n`` directions): for quadratic bases, where
        the two give the same numbers bit for bit (each derivative of ``E_p E_q`` has two
        products, which both paths add), and for the wider supports (``extended``, hops),
        where ``K n`` is large. Other bases over the default support keep the full jacobian,
        whose numbers their results are (the two agree to rounding: tests/test_support.py)."""
        # built once: they depend on the graph only (a link failure rebuilds them in place)
        self.register_buffer("policy_tangents", self.tangents_of(self.ops.policy_coefficients, n),
                             persistent=False)
        self.link_failures = None
        """The :class:`~aci.link_failures.LinkFailures` of ``network.failures``, or None: they
        rewrite the graph's buffers above in place at each failure."""

    @staticmethod
    def tangents_of(coefficients: torch.Tensor, n: int) -> torch.Tensor:
        """``L_sigma``'s ``n`` directions ``c_ik e_d`` (n, N, K, n) from the policy coefficients
        ``c`` (N, K) (:attr:`policy_tangents`)."""
        eye = torch.eye(n, dtype=coefficients.dtype, device=coefficients.device)
        return coefficients[None, :, :, None] * eye[:, None, None, :]

    # ------------------------------------------------------------------ initial state
    def initial_state(self, x0: torch.Tensor, *, critic_weights: torch.Tensor,
                      actor_weights: torch.Tensor, generator: torch.Generator | None = None,
                      scenario: int = 0):
        """The flat initial state (B, D).

        ``x0`` (B, N, n); ``critic_weights``/``actor_weights`` (N, M) padded with zeros (or
        (B, N, M)); the identifier's weights are drawn from ``generator``. ``scenario``: the
        index of the first row in its batch, which keys the extrapolation points' draws. With
        the ``evaluation`` update the critic weights are then those of the first evaluation, at
        ``t = 0``.
        """
        B = x0.shape[0]
        parts = {"x": x0, **self.identifier.initial_state(x0, generator)}
        expand = lambda w: w.expand(B, *w.shape[-2:]).clone()  # noqa: E731
        parts["critic_weights"] = expand(critic_weights * self.critic.mask)
        parts["actor_weights"] = expand(actor_weights * self.critic.mask)
        if self.carries_gain:
            parts["critic_gain"] = self.critic.initial_gain_matrix(B)
        parts["cost"] = torch.zeros(B, self.n_agents, dtype=x0.dtype, device=x0.device)
        if self.channels is not None:  # every view the truth: Fhat(0) is that of ideal channels
            parts.update(self.channels.initial_state(x0, torch.zeros_like(x0), parts["actor_weights"]))
            parts.update(self.channels.initial_state(x0, self.channels.estimate(self, 0.0, parts),
                                                     parts["actor_weights"]))
            if self.link_failures is not None:  # a link failed at t = 0 carries no message either
                parts = self.link_failures.cut_channels(self, parts)
        ex = self.extrapolation
        if ex is None:
            return self.layout.pack(parts)
        parts.update(ex.initial_state(B, scenario, device=x0.device))
        if ex.evaluates:
            parts["critic_weights"] = self._gated(parts, self._evaluated_critic(parts, self.evaluate_at_points))
        return self.layout.pack(parts)

    def critic_gain(self, parts: dict) -> torch.Tensor:
        """``gamma`` (B, N, M, M) of the state's components ``parts``: the state's own where it
        carries one (:attr:`carries_gain`), else the constant ``gamma(0)``."""
        if "critic_gain" in parts:
            return parts["critic_gain"]
        return self.critic.initial_gain_matrix(parts["x"].shape[0])

    def critic_gain_trace(self, parts: dict) -> torch.Tensor:
        """``trace(gamma_i)`` (B, N) of the state's components ``parts`` (:meth:`critic_gain`),
        without building ``gamma(0)`` for every row where the state does not carry it."""
        if "critic_gain" in parts:
            return torch.diagonal(parts["critic_gain"], dim1=-2, dim2=-1).sum(-1)
        trace = torch.diagonal(self.critic.initial_gain_matrix(1), dim1=-2, dim2=-1).sum(-1)
        return trace.to(parts["x"].device).expand(parts["x"].shape[0], -1)

    def smallest_gain_eigenvalue(self, parts: dict) -> torch.Tensor:
        """``lambda_min`` of each agent's real block of ``gamma_i`` (B, N)
        (:meth:`aci.critic.Critic.smallest_gain_eigenvalue`; ``gamma(0)``'s, computed once for
        one row, where the state does not carry the gain)."""
        if "critic_gain" in parts:
            return self.critic.smallest_gain_eigenvalue(parts["critic_gain"])
        smallest = self.critic.smallest_gain_eigenvalue(self.critic.initial_gain_matrix(1))
        return smallest.to(parts["x"].device).expand(parts["x"].shape[0], -1)

    # ------------------------------------------------------------------ evaluation
    def policy_terms(self, e: torch.Tensor, x: torch.Tensor, actor_weights: torch.Tensor,
                     E: torch.Tensor | None = None):
        """Agent ``i``'s policy from its own state and the errors ``e_k``, ``k`` in its support ``S_i``.

        ``E`` (B, N, K, n), if given, replaces the gather of ``e`` (each agent's view, :mod:`aci.channels`).

        Returns ``E`` (B, N, K, n), ``sigma`` (B, N, M), ``d sigma / d e_k`` (B, N, M, K, n),
        ``L_sigma`` (B, N, n, M), ``g(x)`` (B, N, n, m) and ``u`` (B, N, m). With
        :attr:`directional` the jacobian is not formed (``None``): ``L_sigma_i``'s row ``d`` is
        the derivative of ``sigma_i`` in the direction ``c_ik e_d`` over the slots ``k`` (``c``
        the policy coefficients), ``n`` directions in one forward-mode pass.
        """
        E = self.ops.gather_neighbourhood(e) if E is None else E
        if self.directional:
            tangents = self.policy_tangents[:, None].expand(self.n_states, *E.shape)
            sigma, rows = self.critic.basis.directional(E, tangents)  # rows (n, B, N, M)
            jac, L_sigma = None, rows.permute(1, 2, 0, 3)
        else:
            sigma, jac = self.critic.basis(E)
            L_sigma = self.actor.policy_jacobian(jac, self.ops.policy_coefficients)
        g = self.dynamics.input_gain(x)
        u = self.actor.policy(L_sigma, g, self.input_weights_inv, actor_weights)
        return E, sigma, jac, L_sigma, g, u

    def bellman_terms(self, E, jac, u, F_hat, critic_weights, direction=None):
        """``omega``, ``r`` and ``delta`` from the policy's terms and a derivative estimate.

        ``omega_i = sum_k (d sigma_i / d e_k) Upsilon_k(F_hat)``, ``r_i`` (docs/method.md#cost) and
        ``delta_i = r_i + Wc_i' omega_i``: on the trajectory with the identifier's ``Fhat``, at
        the extrapolation points with the model's. Shapes (B, N, M), (B, N), (B, N).
        ``direction``: see :meth:`regressor`.
        """
        omega = self.regressor(E, jac, F_hat, direction)
        r = self.running_cost(E, u)
        return omega, r, self.critic.bellman_error(r, omega, critic_weights)

    def regressor(self, E, jac, F_hat, direction=None):
        """``omega_i = sum_k (d sigma_i / d e_k) Upsilon_k(F_hat)`` (B, N, M) from ``E`` (B, N,
        K, n), the jacobian of :meth:`policy_terms` and ``F_hat`` (B, N, n): the jacobian's
        contraction, or where it is ``None`` (:attr:`directional`) one directional derivative.
        ``direction`` (B, N, K, n), if given, replaces ``Upsilon_k(F_hat)`` over ``S_i`` (views)."""
        if direction is None:
            direction = self.ops.gather_neighbourhood(self.ops.upsilon(F_hat))
        if jac is None:
            return self.critic.basis.directional(E, direction[None])[1][0]
        return self.critic.regressor(jac, direction)

    def running_cost(self, E, u):
        """``r_i = sum_k e_k' Q_ik e_k + u_i' R_i u_i`` over the slots ``k`` of agent i's
        neighbourhood (docs/method.md#cost), (B, N),
        from the neighbourhood errors ``E`` (B, N, K, n) and the inputs ``u`` (B, N, m).

        Written as two-operand contractions: eager ``torch.einsum`` with three operands asks
        opt_einsum for a contraction path at every call, which was a third of the eager
        gauge's time (tests/test_gauge.py, profiled)."""
        QE = torch.einsum("nkde,bnke->bnkd", self.state_weights, E)
        Ru = torch.einsum("nij,bnj->bni", self.input_weights, u)
        return (E * QE).sum((-1, -2)) + (u * Ru).sum(-1)

    def point_terms(self, parts: dict) -> PointTerms:
        """Sections 1-4 at the scenario's extrapolation points, with the model (docs/method.md#extrapolation).

        The same code as on the trajectory (:meth:`policy_terms`, :meth:`bellman_terms`), on the
        batch of ``B * P`` network states ``X^k``, under every agent's current actor weights
        and with the identifier's off-trajectory model ``F_hat_j(X) = f_hat_j(X_j) +
        g_j(X_j) u_j(X)``.
        """
        ex = self.extrapolation
        if self.channels is not None:  # agent i's terms at its points, around its view
            return PointTerms(*self.channels.point_terms(self, parts))
        X = ex.points(parts["x"], parts["extrapolation_offsets"])  # (B, P, N, n)
        B, P = X.shape[:2]
        flat = X.reshape(B * P, *X.shape[2:])

        def per_point(w):  # (B, ...) -> (B * P, ...), each scenario's weights at its points
            return w[:, None].expand(B, P, *w.shape[1:]).reshape(B * P, *w.shape[1:])

        E, _, jac, L_sigma, g, u = self.policy_terms(self.ops.upsilon(flat), flat,
                                                     per_point(parts["actor_weights"]))
        f_hat = self.identifier.drift_model(X, parts).reshape(flat.shape)
        F_hat = f_hat + (g @ u[..., None])[..., 0]
        omega, r, delta = self.bellman_terms(E, jac, u, F_hat,
                                             per_point(parts["critic_weights"]))
        unflat = lambda v: v.reshape(B, P, *v.shape[1:])  # noqa: E731
        return PointTerms(unflat(omega), unflat(r), unflat(delta), unflat(L_sigma), unflat(g))

    def evaluate_at_points(self, parts: dict) -> torch.Tensor:
        """Policy evaluation at the points: the least-squares critic weights (B, N, M).

        Beyond :data:`POINT_BLOCK` agents times points the points are taken in blocks of at most
        that many, their normal equations summed: eagerly, the terms of all ``P`` points at once
        (``(n + 1) P N M`` numbers, 47 MB at N = 1000, P = 54) outgrow the cache."""
        ex = self.extrapolation
        offsets = parts["extrapolation_offsets"]
        width = self.n_agents * (1 if self.channels is None else self.n_agents)  # networks per point
        block = max(1, POINT_BLOCK // width)
        if width * ex.n_points <= POINT_BLOCK:
            terms = self.point_terms(parts)
            return ex.least_squares(terms.regressor, terms.instantaneous_cost, self.critic.mask)
        A = rhs = None
        for start in range(0, offsets.shape[2], block):
            terms = self.point_terms(dict(parts, extrapolation_offsets=offsets[:, :, start:start + block]))
            a, b = ex.normal_equations(terms.regressor, terms.instantaneous_cost)
            A, rhs = (a, b) if A is None else (A + a, rhs + b)
        return ex.solve_normal_equations(A, rhs, self.critic.mask)

    def _extrapolated_rates(self, E, jac, L_sigma, g, u, omega, r, delta, parts, *,
                            with_critic: bool):
        """:meth:`learning_rates` with the extrapolated terms (the ``flow`` update, docs/method.md#extrapolation)."""
        pts = self.point_terms(parts)
        W, gain, Wa = parts["critic_weights"], parts["critic_gain"], parts["actor_weights"]
        w_dot, gain_dot, rho, rho_pts = self.critic.extrapolated_derivatives(
            W, gain, omega, delta, pts.regressor, pts.bellman_error)
        actor_dot = self.actor.extrapolated_derivative(
            Wa, W, L_sigma=L_sigma, g=g, R_inv=self.input_weights_inv, omega=omega, rho=rho,
            point_L_sigma=pts.policy_jacobian, point_g=pts.input_gain, point_omega=pts.regressor,
            point_rho=rho_pts, eta_c=self.critic.eta_c, eta_c2=self.critic.eta_c2)
        if not with_critic:
            w_dot = gain_dot = None
        return omega, r, delta, w_dot, gain_dot, actor_dot

    def learning_rates(self, E, jac, L_sigma, g, u, F_hat, parts, *, with_critic: bool = True,
                       direction=None):
        """``omega``, ``r``, ``delta`` and the rates of ``Wc``, ``gamma``, ``Wa`` (docs/method.md#critic-and-actor).

        Agent ``i`` reads ``E_i``, its own ``u_i``, ``g_i`` and weights, and ``Upsilon_k(Fhat)``
        for ``k in {i} | N_i``, which needs ``Fhat`` of the in-neighbours of ``k``: two hops.
        With ``with_critic=False`` the critic's rates are not computed (returned as ``None``).
        ``direction``: ``omega``'s, from the views (:meth:`regressor`).
        """
        omega, r, delta = self.bellman_terms(E, jac, u, F_hat, parts["critic_weights"], direction)
        ex = self.extrapolation
        if ex is not None and ex.flows:
            return self._extrapolated_rates(E, jac, L_sigma, g, u, omega, r, delta, parts,
                                            with_critic=with_critic)
        if with_critic and not self.carries_gain:  # the critic does not flow: no rates
            w_dot, gain_dot = torch.zeros_like(parts["critic_weights"]), None
        elif with_critic:
            w_dot, gain_dot = self.critic.derivatives(parts["critic_weights"],
                                                      parts["critic_gain"], omega, delta)
        else:
            w_dot = gain_dot = None
        actor_dot = self.actor.derivative(
            parts["actor_weights"], parts["critic_weights"], L_sigma=L_sigma, g=g,
            R_inv=self.input_weights_inv, omega=omega, delta=delta)
        return omega, r, delta, w_dot, gain_dot, actor_dot

    def evaluate(self, t: torch.Tensor, y: torch.Tensor, *, with_critic: bool = True) -> Evaluation:
        """All intermediate quantities at ``(t, y)``; see the module docstring for the steps.

        With ``with_critic=False`` the critic's rates are not computed and reported as zero.
        """
        ev = self.evaluate_parts(t, self.layout.unpack(y), with_critic=with_critic)
        if not with_critic:
            p = ev.parts
            ev.derivatives["critic_weights"] = torch.zeros_like(p["critic_weights"])
            if self.carries_gain:
                ev.derivatives["critic_gain"] = torch.zeros_like(p["critic_gain"])
        return ev

    def evaluate_parts(self, t: torch.Tensor, p: dict, *, with_critic: bool = True) -> Evaluation:
        """:meth:`evaluate` from the state's components (``StateLayout.unpack``).

        With ``with_critic=False`` the derivatives hold no critic components.
        """
        x, ch = p["x"], self.channels
        e = self.ops.upsilon(x)  # the true errors; with messages each agent reads its view's
        E = None if ch is None else ch.neighbourhood_errors(self.ops, p)
        E, sigma, jac, L_sigma, g, u = self.policy_terms(e, x, p["actor_weights"], E)
        u_applied = u + self.probe(t)
        F_hat, ident_dot = self.identifier.derivatives(x, u, u_applied, p, g=g)
        direction = None if ch is None else ch.neighbourhood_directions(self.ops, p, F_hat)
        omega, r, delta, w_dot, gain_dot, actor_dot = self.learning_rates(
            E, jac, L_sigma, g, u, F_hat, p, with_critic=with_critic, direction=direction)
        d = {"x": self.dynamics.drift(x) + (g @ u_applied[..., None])[..., 0], **ident_dot,
             "actor_weights": actor_dot, "cost": r}
        if self.extrapolation is not None:  # the points' offsets change only at redraws
            d["extrapolation_offsets"] = torch.zeros_like(p["extrapolation_offsets"])
        if ch is not None:
            d.update(ch.zero_rates(p))
        if with_critic:
            d["critic_weights"] = w_dot
            if self.carries_gain:
                d["critic_gain"] = gain_dot
        return Evaluation(p, e, sigma, u, u_applied, F_hat, omega, r, delta, d, L_sigma, g)

    def forward(self, t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``y' = F(t, y)``, (B, D) -> (B, D)."""
        return self.layout.pack(self.evaluate(t, y).derivatives)

    # ------------------------------------------------------------------ split integration
    # The SplitProblem protocol of aci.split: the critic (Wc, gamma) is the stiff part. The split
    # state is the pair (rest (B, D - D_c), critic (B, D_c)), laid out by ``nonstiff_layout`` and
    # ``critic_layout``; the rates of the non-stiff part cover the rest only.
    def split_state(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The flat state (B, D) as the pair (rest, critic)."""
        c0, c1 = self._critic_columns
        return torch.cat([y[:, :c0], y[:, c1:]], dim=1), y[:, c0:c1].clone()

    def merge_state(self, state) -> torch.Tensor:
        """The pair (rest, critic) as the flat state (B, D)."""
        rest, critic = state
        c0 = self._critic_columns[0]
        return torch.cat([rest[:, :c0], critic, rest[:, c0:]], dim=1)

    def _split_parts(self, state) -> dict:
        rest, critic = state
        return {**self.nonstiff_layout.unpack(rest), **self.critic_layout.unpack(critic)}

    def nonstiff(self, t, state) -> tuple[torch.Tensor, StiffData]:
        """The rate of everything but the critic, and the :class:`StiffData` of the evaluation."""
        ev = self.evaluate_parts(t, self._split_parts(state), with_critic=False)
        extra = self.actor.has_extra_term
        data = StiffData(ev.regressor, ev.instantaneous_cost,
                         ev.policy_jacobian if extra else None, ev.input_gain if extra else None)
        return self.nonstiff_layout.pack(ev.derivatives), data

    def advance(self, state, rate, h):
        """The rest moved by ``h * rate``; the critic as it is."""
        rest, critic = state
        return rest + h * rate, critic

    def stiff(self, state, data: StiffData, h: float):
        """The exact critic flow over ``h`` with ``omega`` and ``r`` of ``data`` held."""
        rest, critic = state
        if not self.carries_gain:  # the critic does not flow (extrapolation's evaluation)
            return rest, critic
        parts = self.critic_layout.unpack(critic)
        w, gain = self.critic.exact_flow(parts["critic_weights"], parts["critic_gain"],
                                         data.regressor, data.instantaneous_cost, h)
        return rest, self.critic_layout.pack({"critic_weights": w, "critic_gain": gain})

    def refresh(self, rate, data: StiffData, state):
        """``rate`` with the actor's part recomputed for the critic weights now in ``state``.

        The actor's weights are read from ``state``: between the evaluation and now only the
        critic moved.
        """
        sl = self.nonstiff_layout.slices["actor_weights"]
        rest, critic = state
        weights = self.critic_layout.unpack(critic)["critic_weights"]
        actor_weights = self.nonstiff_layout.unpack(rest)["actor_weights"]
        delta = self.critic.bellman_error(data.instantaneous_cost, data.regressor, weights)
        actor = self.actor.derivative(actor_weights, weights, L_sigma=data.policy_jacobian,
                                      g=data.input_gain, R_inv=self.input_weights_inv,
                                      omega=data.regressor, delta=delta)
        return torch.cat([rate[:, : sl.start], actor.reshape(rate.shape[0], -1),
                          rate[:, sl.stop:]], dim=1)

    # ------------------------------------------------------------------ discrete events
    def events(self) -> list[Event]:
        """The discrete events of the closed loop, on the integration step grid.

        The critic's gain reset (where some agent has a reset floor), every
        ``critic.reset_every`` seconds per agent. It is state-triggered, so its interval is part
        of the algorithm: results depend on it, and on nothing that only records or logs.
        Then the identifier's events (the concurrent identifier's stack update), if it has any.
        """
        # first: the events after it at the same step (messages, a least-squares evaluation) see
        # the new graph, and no message crosses a failed link
        events = [] if self.link_failures is None else [self.link_failures.event(self)]
        if self.channels is not None:  # next: what the others compute at this time reads the views
            # host-side loss draws keyed by the message index: never compiled
            events.append(Event("messages", (self.channels.period,) * self.n_agents,
                                self.send_messages, changes_rates=True))
        if self.critic.has_reset:
            events.append(Event("gain_reset", tuple(float(v) for v in self.critic.reset_every),
                                self.reset_gains, changes_rates=False))
        ex = self.extrapolation
        if ex is not None and (ex.evaluates or ex.point_set.redraws):
            # host-side draws keyed by the redraw index: never compiled
            events.append(Event("extrapolation", (ex.redraw_every,) * self.n_agents,
                                self.redraw_points, changes_rates=True))
        if hasattr(self.identifier, "events"):
            events += self.identifier.events(self.layout)
        return events

    def send_messages(self, y: torch.Tensor, due: torch.Tensor | None = None, t: float = 0.0):
        """The message event at ``t = m * period`` (:meth:`aci.channels.Channels.exchange`)."""
        p = self.layout.unpack(y)
        return self.layout.pack(self.channels.exchange(p, self.channels.estimate(self, t, p), t)), None

    def at_time(self, t: float) -> None:
        """Bring what depends on the time alone to ``t`` (the integrator calls it at the start of
        every interval, so a resumed or repeated interval sees the graph of its time): the link
        failures' epoch."""
        if self.link_failures is not None:
            self.link_failures.set_epoch(self, self.link_failures.epoch_at(t))

    def redraw_points(self, y: torch.Tensor, due: torch.Tensor | None = None, t: float = 0.0):
        """The extrapolation event at time ``t``: new points (``around_state``; keyed by the
        redraw index ``t / redraw_every``) and, with the ``evaluation`` update, the
        least-squares critic."""
        ex = self.extrapolation
        p = self.layout.unpack(y)
        index = round(t / ex.redraw_every)
        p = dict(p, extrapolation_offsets=ex.redraw(p["extrapolation_offsets"], index))
        if ex.evaluates:
            p["critic_weights"] = self._gated(p, self._evaluated_critic(p, self._point_evaluation))
        return self.layout.pack(p), None

    def _gated(self, parts: dict, critic_weights: torch.Tensor) -> torch.Tensor:
        """The evaluated ``critic_weights``, or with a :attr:`gate` the actors' gated targets."""
        return critic_weights if self.gate is None else self.gate(self, parts, critic_weights)

    def _evaluated_critic(self, parts: dict, evaluation) -> torch.Tensor:
        """The critic weights (B, N, M) after an evaluation: ``evaluation(parts)`` for the
        agents whose model is ready; the others keep their policy, their critic set to their
        actor's weights, so the actor, which follows the critic, stands still. (Holding the
        critic at its initial weights instead let the actor drift towards them for the whole
        wait, 3 s while the stack fills, away from an admissible start; on the five-agent
        network that cost consensus in 5 of 21 starts: docs/results/extrapolation.md.)"""
        ready = self.identifier.model_ready(parts)[..., None]
        return torch.where(ready, evaluation(parts), parts["actor_weights"])

    def extrapolation_diagnostics(self, y: torch.Tensor) -> dict:
        """Per-agent quantities worth watching with extrapolation (B, N) each, from the state.

        ``rank_condition``: ``lambda_min((1/P) sum_k omega^k omega^k' / rho^k)`` at the current
        points (docs/method.md#extrapolation; it must stay away from 0 for the fit to be determined);
        ``points_bellman_rms``: the RMS Bellman error at the points (what the fit leaves);
        ``gain_norm``: ``||gamma_i||`` (spectral). Empty without extrapolation. Where the state
        does not carry the gain (:attr:`carries_gain`), ``gamma = gamma(0) = c I`` on the real
        block: ``omega' gamma omega = c ||omega||^2`` and ``||gamma|| = c``, without building it.
        """
        if self.extrapolation is None:
            return {}
        p = self.layout.unpack(y)
        pts = self.point_terms(p)
        if self.carries_gain:
            gain = p["critic_gain"]
            quadratic = torch.einsum("bpnm,bnml,bpnl->bpn", pts.regressor, gain, pts.regressor)
            norm = spectral_norm(gain)
        else:
            c = self.critic.initial_gain  # (N,)
            quadratic = c * (pts.regressor * pts.regressor * self.critic.mask).sum(-1)
            norm = c.expand(y.shape[0], -1)
        rho = 1 + self.critic.nu * quadratic
        return {"rank_condition": self.extrapolation.rank_condition(pts.regressor, rho,
                                                                    self.critic.mask),
                "points_bellman_rms": pts.bellman_error.pow(2).mean(1).sqrt(),
                "gain_norm": norm}

    def compile_events(self) -> None:
        """Compile what the extrapolation event computes (its draws stay on the host): the
        integrator calls this when it compiles."""
        if self.extrapolation is not None and self._point_evaluation == self.evaluate_at_points:
            self._point_evaluation = compiled(self.evaluate_at_points)

    def reset_gains(self, y: torch.Tensor, due: torch.Tensor | None = None, t: float = 0.0):
        """The critic's gain reset applied to the flat state ``y`` (B, D).

        ``due`` (N,) bool: the agents whose reset interval ends now (default all); the time
        ``t`` is not used (the reset reads only the state). Returns the
        new state and ``lambda_min`` of every gain after the event (B, N), which the divergence
        check reuses. Branch-free (no host synchronisation): it runs inside the integration.
        """
        p = self.layout.unpack(y)
        if not self.carries_gain:  # gamma stays gamma(0): nothing to reset
            return y, self.smallest_gain_eigenvalue(p)
        gain, reset, smallest = self.critic.reset_gain(p["critic_gain"], due)
        return self.layout.pack(dict(p, critic_gain=gain)), smallest
