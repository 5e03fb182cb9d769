"""The frozen learnt policies and direct shooting: the gauge's closed loop, RK4 and best responses.

:class:`FrozenNetwork` is the network under the final learnt actor weights (no probe, no
learning, the true dynamics); :class:`Shooter` integrates it by fixed-step RK4 with the cost
accumulators, and :func:`best_responses` optimises each agent's piecewise-constant correction by
L-BFGS through it. The tail beyond the horizon comes from the loop linearised at the origin
(:func:`linearised_tail`). :mod:`aci.gauge` puts these together into the report (docs/gauge.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg
import torch
from torch import nn

from .basis import weighted_gradient

DIVERGENCE_BOUND = 1e6
"""A frozen state beyond this (or not finite) has not been stabilised."""


class GaugeError(ValueError):
    """Input the gauge cannot work with (a run that is not finished, a grid that does not divide)."""


def _whole(ratio: float, what: str) -> int:
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-9 * max(1.0, ratio):
        raise GaugeError(what)
    return k


@dataclass(frozen=True)
class ShootingGrid:
    """The shooting's time grids (seconds).

    ``horizon`` T: the costs are integrals over [0, T]; ``step`` h: the RK4 step;
    ``control_horizon`` T_v: the correction ``v_i`` is zero after it; ``control_step``: the width
    of its constant pieces. ``h`` must divide the piece width, the pieces ``T_v``, ``T_v <= T``.
    """

    horizon: float = 20.0
    step: float = 0.0025
    control_horizon: float = 10.0
    control_step: float = 0.005

    def __post_init__(self):
        for name in ("horizon", "step", "control_horizon", "control_step"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise GaugeError(f"{name} must be a positive number of seconds, got {value!r}")
        if self.control_horizon > self.horizon:
            raise GaugeError(f"control_horizon {self.control_horizon:g} s exceeds the horizon "
                             f"{self.horizon:g} s; v_i must be zero before the horizon ends")
        self.n_steps  # noqa: B018 - validates the divisions
        self.steps_per_piece  # noqa: B018
        self.n_pieces  # noqa: B018
        self.n_total_pieces  # noqa: B018

    @property
    def n_steps(self) -> int:
        return _whole(self.horizon / self.step,
                      f"the RK4 step {self.step:g} s does not divide the horizon {self.horizon:g} s;"
                      f" choose a step with horizon / step a whole number")

    @property
    def steps_per_piece(self) -> int:
        return _whole(self.control_step / self.step,
                      f"the RK4 step {self.step:g} s does not divide the control step "
                      f"{self.control_step:g} s; choose control_step a whole multiple of step")

    @property
    def n_pieces(self) -> int:
        return _whole(self.control_horizon / self.control_step,
                      f"the control step {self.control_step:g} s does not divide the control "
                      f"horizon {self.control_horizon:g} s; choose control_horizon a whole multiple")

    @property
    def n_total_pieces(self) -> int:
        """Pieces of ``control_step`` in the horizon (the correction is zero after ``n_pieces``)."""
        return _whole(self.horizon / self.control_step,
                      f"the control step {self.control_step:g} s does not divide the horizon "
                      f"{self.horizon:g} s; choose the horizon a whole multiple of it")

    def halved(self) -> ShootingGrid:
        """The same horizons with half the RK4 step and half the control step."""
        return ShootingGrid(self.horizon, self.step / 2, self.control_horizon,
                            self.control_step / 2)


class FrozenNetwork(nn.Module):
    """The network under frozen learnt policies: ``x' = f(x) + g(x) (u(x) + v)``, and ``r``.

    Batch element ``b`` is scenario ``scenario[b]`` with the correction added to agent
    ``agent[b]`` (-1: to nobody). ``actor_weights`` (S, N, M) are per scenario. ``active``
    (B, N), optional: the agents whose states move in element ``b`` (the others' ``x'`` is 0;
    with their states started at 0, a diverging agent outside an agent's :func:`upstream_closure`
    cannot spoil that agent's cost through ``0 * inf``).
    """

    def __init__(self, loop, actor_weights: torch.Tensor, scenario, agent, active=None):
        super().__init__()
        self.loop = loop
        N, n = loop.n_agents, loop.n_states
        self.n_agents, self.n_states, self.n_inputs = N, n, loop.n_inputs
        scenario = torch.as_tensor(scenario, dtype=torch.long)
        agent = torch.as_tensor(agent, dtype=torch.long)
        self.register_buffer("weights", actor_weights[scenario].detach().clone())  # (B, N, M)
        onehot = torch.zeros(len(agent), N, 1, dtype=actor_weights.dtype)
        chosen = agent >= 0
        onehot[chosen, agent[chosen], 0] = 1.0
        self.register_buffer("correction_mask", onehot)  # (B, N, 1)
        active = torch.ones(len(agent), N) if active is None else torch.as_tensor(active)
        self.register_buffer("active", active.to(actor_weights.dtype)[..., None])  # (B, N, 1)
        G, linear_agents = self._linear_gradient()
        self.register_buffer("gradient_matrix", G)  # (B, N, n, N n); rows of the other agents 0
        self.linear = all(linear_agents)
        # Agents whose L_sigma Wa is not linear in x: their own basis at every stage, the rest
        # through G (only these agents pay for a nonlinear basis). With every agent nonlinear
        # too: policy_terms' forward-mode jacobians (B, N, M, D) at every stage held 11 GB of
        # autograd graph on a six-agent quartic network (docs/gauge.md#mixed).
        self.nonlinear_agents = [j for j in range(N) if not linear_agents[j]]
        self.mixed = bool(self.nonlinear_agents)
        # (K_j, M_j) as Python ints: under torch.compile a size read from a tensor breaks the graph
        self.nonlinear_sizes = [(int(loop.graph.neighbourhood_sizes[j]), int(loop.critic.basis.n_basis_per_agent[j]))
                                for j in self.nonlinear_agents]
        self.register_buffer("nonlinear_index", torch.tensor(self.nonlinear_agents, dtype=torch.long))
        self._check_mixed()

    def gradient_term(self, x: torch.Tensor) -> torch.Tensor:
        """``L_sigma_j(E_j) Wa_j`` (B, N, n) by ``ClosedLoop.policy_terms``."""
        e = self.loop.ops.upsilon(x)
        _, _, _, L_sigma, _, _ = self.loop.policy_terms(e, x, self.weights)
        return (L_sigma @ self.weights[..., None])[..., 0]

    def _linear_gradient(self) -> tuple[torch.Tensor, list]:
        """``G`` with ``L_sigma_j(Upsilon x) Wa_j = G_j x`` for each agent ``j`` where that holds
        at random points, and per agent whether it holds; ``G_j`` is zero where it does not."""
        B, N, n = self.weights.shape[0], self.n_agents, self.n_states
        D = N * n
        with torch.no_grad():
            units = torch.eye(D, dtype=self.weights.dtype).reshape(D, N, n)
            cols = torch.stack([self._gradient_at(units, b) for b in range(B)])  # (B, D, N, n)
            G = cols.permute(0, 2, 3, 1).contiguous()  # (B, N, n, D)
            gen = torch.Generator().manual_seed(1234)
            probe = 2 * torch.rand(B, 4, N, n, generator=gen, dtype=self.weights.dtype) - 1
            linear = torch.ones(N, dtype=torch.bool)
            for k in range(4):
                direct = self.gradient_term(probe[:, k])
                lin = torch.einsum("bjdk,bk->bjd", G, probe[:, k].reshape(B, D))
                scale = direct.abs().amax(dim=(0, 2)).clamp_min(1.0)  # (N,)
                linear &= (direct - lin).abs().amax(dim=(0, 2)) <= 1e-10 * scale
        G[:, ~linear] = 0.0
        return G, linear.tolist()

    def _check_mixed(self):
        """The mixed evaluation equals ``policy_terms`` at random points (to rounding: the same
        basis, evaluated alone instead of with the network's)."""
        if not self.mixed:
            return
        B, N, n = self.weights.shape[0], self.n_agents, self.n_states
        gen = torch.Generator().manual_seed(4321)
        x = 2 * torch.rand(B, N, n, generator=gen, dtype=self.weights.dtype) - 1
        with torch.no_grad():
            direct, mixed = self.gradient_term(x), self._mixed_gradient(x)
        error = float((direct - mixed).abs().max())
        if error > 1e-10 * max(1.0, float(direct.abs().max())):
            raise GaugeError(f"the frozen policies of agents {[j + 1 for j in self.nonlinear_agents]} "
                             f"evaluated alone differ from ClosedLoop.policy_terms by {error:.3g}; "
                             f"this is a defect of aci.shooting, please report it")

    def _agent_gradient(self, j: int, k: int, m: int, E: torch.Tensor) -> torch.Tensor:
        """``L_sigma_j(E_j) Wa_j`` (B, n) of agent ``j`` alone, from the padded ``E`` (B, N, K, n).

        Agent ``j``'s own basis module on its ``K_j`` slots (as ``NetworkBasis`` evaluates a unit
        of one basis): ``L_sigma_j Wa_j = sum_k c_jk d (Wa_j' sigma_j) / d e_k`` with the
        coefficients ``c_jk`` of ``Actor.policy_jacobian``, the gradient of the weighted basis
        in closed form where the basis has one (:func:`aci.basis.weighted_gradient`).
        """
        loop = self.loop
        B, n = E.shape[0], self.n_states
        grad = weighted_gradient(loop.critic.basis.bases[j], E[:, j, :k].reshape(B, k * n),
                                 self.weights[:, j, :m])  # (B, K_j n)
        return torch.einsum("k,bkd->bd", loop.ops.policy_coefficients[j, :k], grad.reshape(B, k, n))

    def _mixed_gradient(self, x: torch.Tensor) -> torch.Tensor:
        """``L_sigma_j Wa_j`` (B, N, n): ``G_j x`` for the linear agents, the basis for the others."""
        E = self.loop.ops.gather_neighbourhood(self.loop.ops.upsilon(x))
        own = torch.stack([self._agent_gradient(j, k, m, E)
                           for j, (k, m) in zip(self.nonlinear_agents, self.nonlinear_sizes, strict=True)], dim=1)
        if len(self.nonlinear_agents) == self.n_agents:  # every row its basis's: G is all zeros
            return own
        grad = torch.einsum("bjdk,bk->bjd", self.gradient_matrix, x.flatten(1))
        return grad.index_copy(1, self.nonlinear_index, own)

    def policy_gradient(self, x: torch.Tensor) -> torch.Tensor:
        """``L_sigma_j(E_j) Wa_j`` (B, N, n) at ``x`` (B, N, n), by the cheapest exact path."""
        if self.linear:
            return torch.einsum("bjdk,bk->bjd", self.gradient_matrix, x.flatten(1))
        if self.mixed:
            return self._mixed_gradient(x)
        return self.gradient_term(x)  # the reference path: tests and benchmarks set mixed = False

    def _gradient_at(self, x: torch.Tensor, b: int) -> torch.Tensor:
        w = self.weights[b:b + 1].expand(x.shape[0], -1, -1)
        e = self.loop.ops.upsilon(x)
        _, _, _, L_sigma, _, _ = self.loop.policy_terms(e, x, w)
        return (L_sigma @ w[..., None])[..., 0]

    def policy(self, x: torch.Tensor) -> torch.Tensor:
        """The frozen policies ``u`` (B, N, m) at ``x`` (B, N, n)."""
        g = self.loop.dynamics.input_gain(x)
        grad = self.policy_gradient(x)
        return -0.5 * (self.loop.input_weights_inv @ (g.transpose(-1, -2) @ grad[..., None]))[..., 0]

    def forward(self, x: torch.Tensor, v: torch.Tensor | None = None):
        """``(x', r)``: (B, N, n) and (B, N); ``v`` (B, m) goes to each element's agent."""
        loop = self.loop
        g = loop.dynamics.input_gain(x)
        grad = self.policy_gradient(x)
        u = -0.5 * (loop.input_weights_inv @ (g.transpose(-1, -2) @ grad[..., None]))[..., 0]
        if v is not None:
            u = u + self.correction_mask * v[:, None, :]
        x_dot = (loop.dynamics.drift(x) + (g @ u[..., None])[..., 0]) * self.active
        E = loop.ops.gather_neighbourhood(loop.ops.upsilon(x))
        return x_dot, loop.running_cost(E, u)


def step_halving_change(frozen: FrozenNetwork, x0: torch.Tensor, grid: ShootingGrid,
                        J: np.ndarray) -> np.ndarray:
    """``|J(h/2) - J(h)| / |J(h/2)|`` (S, N): how much the costs ``J`` (S, N) of the frozen
    policies from ``x0`` (S, N, n), integrated at the grid's step ``h``, move at half the step.

    An explicit step too coarse for the frozen loop's fastest mode gives a finite but wrong J
    (seen: RK4 at 0.02 s on the default five-agent run, J ~ 3e7 instead of ~10), which only a
    second step size reveals. Non-finite values count as an infinite change."""
    with torch.no_grad():
        J_half = Shooter(frozen, replace(grid, step=grid.step / 2)).rollout(x0)[0].numpy()
    change = np.abs(J_half - J) / np.maximum(np.abs(J_half), np.finfo(float).tiny)
    return np.nan_to_num(change, nan=np.inf)


def rk4_step(frozen: FrozenNetwork, x, cost, v, h: float):
    """One classical RK4 step of ``(x, cost)``; ``v`` (B, m) is constant over the step."""
    k1, r1 = frozen(x, v)
    k2, r2 = frozen(x + 0.5 * h * k1, v)
    k3, r3 = frozen(x + 0.5 * h * k2, v)
    k4, r4 = frozen(x + h * k3, v)
    x = x + (h / 6) * (k1 + 2 * (k2 + k3) + k4)
    cost = cost + (h / 6) * (r1 + 2 * (r2 + r3) + r4)
    return x, cost


class Shooter:
    """Rolls the frozen network out over the grid, with a piecewise-constant correction.

    The unit of work is one control piece: ``steps_per_piece`` RK4 steps with ``v`` held, one
    function (so that ``torch.compile`` fuses a whole piece, forward and backward, into a few
    kernels; eager autograd spends most of its time on Python per small op).
    """

    def __init__(self, frozen: FrozenNetwork, grid: ShootingGrid, *, compile: bool = False):
        self.frozen, self.grid = frozen, grid
        h, k = grid.step, grid.steps_per_piece

        def piece(x, cost, v):
            for _ in range(k):
                x, cost = rk4_step(frozen, x, cost, v, h)
            return x, cost

        # not the reference path (mixed = False by hand): forward-mode AD fails under dynamo
        if compile and (frozen.linear or frozen.mixed):
            from .compiling import compiled

            piece = compiled(piece)
        self.piece = piece

    def rollout(self, x0: torch.Tensor, v: torch.Tensor | None = None, *,
                record: bool = False):
        """``J`` (B, N) over [0, T], ``x(T)`` (B, N, n), and (with ``record``) the states at
        every piece boundary (n_total_pieces + 1, B, N, n).

        ``v`` (B, n_pieces, m): the correction's pieces; None for none. Each piece is passed as
        its own contiguous tensor: a compiled piece specialises on its inputs' layout.
        """
        g = self.grid
        x = x0
        cost = torch.zeros(x0.shape[:2], dtype=x0.dtype)
        if v is not None and v.requires_grad:
            # Every piece's inputs then require grad, the first one's too: one compiled version.
            x, cost = x0.detach().clone().requires_grad_(), cost.requires_grad_()
        zero = torch.zeros(x0.shape[0], self.frozen.n_inputs, dtype=x0.dtype)
        records = [x0.detach().clone()] if record else []
        for q in range(g.n_total_pieces):
            vq = v[:, q].clone() if (v is not None and q < g.n_pieces) else zero
            x, cost = self.piece(x, cost, vq)
            if record:
                records.append(x.detach().clone())
        return cost, x, (torch.stack(records) if record else None)


def upstream_closure(graph, i: int) -> list[int]:
    """The agents (0-based, sorted) whose states reach agent ``i``'s cost ``r_i(E_i, u_i)``:
    its neighbourhood ``{i} | N_i`` and, recursively, their in-neighbours (``x_j'`` depends on
    ``u_j(E_j)``). Closed under in-neighbours, so its states evolve on their own."""
    closure, todo = set(), list(graph.neighbourhood(i))
    while todo:
        j = todo.pop()
        if j not in closure:
            closure.add(j)
            todo += graph.in_neighbours(j)
    return sorted(closure)


def linearised_tail(frozen: FrozenNetwork, element: int,
                    closures: list | None = None) -> tuple[np.ndarray, list, float, list]:
    """At the origin for batch element ``element``: ``A`` (N n, N n), per agent the ``P_i`` of the
    tail ``x' P_i x`` (None if ``A`` is not Hurwitz), ``max Re eig(A)``, and per agent the
    largest real part on its closure (``closures[i]``, :func:`upstream_closure`; default every
    agent). ``A`` is block triangular with the closure's block on the diagonal (nothing outside
    the closure enters it), so ``P_i`` solves the Lyapunov equation of that block (zero outside):
    agent ``i``'s tail is finite when its closure is stable, whatever the other agents do."""
    N, n = frozen.n_agents, frozen.n_states
    D = N * n
    sub = _subnetwork(frozen, element)
    zero = torch.zeros(D, dtype=frozen.weights.dtype)

    def field(xf):
        return sub(xf.reshape(1, N, n))[0].reshape(D)

    def cost(xf):
        return sub(xf.reshape(1, N, n))[1].reshape(N)

    A = torch.autograd.functional.jacobian(field, zero).numpy()
    hess = torch.autograd.functional.jacobian(
        lambda xf: torch.autograd.functional.jacobian(cost, xf, create_graph=True), zero)
    Q = 0.5 * hess.numpy()  # (N, D, D)
    growth = float(np.linalg.eigvals(A).real.max())
    P, growths = [], []
    for i in range(N):
        rows = (np.arange(D) if closures is None else
                np.concatenate([np.arange(j * n, (j + 1) * n) for j in closures[i]]))
        A_i = A[np.ix_(rows, rows)]
        growth_i = float(np.linalg.eigvals(A_i).real.max())
        growths.append(growth_i)
        if growth_i < 0:
            Qi = 0.5 * (Q[i] + Q[i].T)[np.ix_(rows, rows)]
            Pi = np.zeros((D, D))
            Pi[np.ix_(rows, rows)] = scipy.linalg.solve_continuous_lyapunov(A_i.T, -Qi)
            P.append(0.5 * (Pi + Pi.T))
        else:
            P.append(None)
    return A, P, growth, growths


def _subnetwork(frozen: FrozenNetwork, element: int) -> FrozenNetwork:
    """A one-element view of ``frozen`` (no correction)."""
    sub = FrozenNetwork.__new__(FrozenNetwork)
    nn.Module.__init__(sub)
    sub.loop = frozen.loop
    sub.n_agents, sub.n_states, sub.n_inputs = frozen.n_agents, frozen.n_states, frozen.n_inputs
    sub.register_buffer("weights", frozen.weights[element:element + 1])
    sub.register_buffer("correction_mask", torch.zeros_like(frozen.correction_mask[:1]))
    sub.register_buffer("active", torch.ones_like(frozen.active[:1]))
    sub.linear, sub.mixed, sub.nonlinear_agents = frozen.linear, frozen.mixed, frozen.nonlinear_agents
    sub.nonlinear_sizes = frozen.nonlinear_sizes
    sub.register_buffer("nonlinear_index", frozen.nonlinear_index)
    sub.register_buffer("gradient_matrix", frozen.gradient_matrix[element:element + 1])
    return sub


def tail_costs(P: list, x_T: np.ndarray) -> np.ndarray:
    """``x(T)' P_i x(T)`` per agent (inf where ``P_i`` is None and ``x(T) != 0``)."""
    x = np.asarray(x_T, float).reshape(-1)
    out = []
    for Pi in P:
        if Pi is None:
            out.append(0.0 if not np.any(x) else math.inf)
        else:
            out.append(float(x @ Pi @ x))
    return np.array(out)


def stabilised(x_T: np.ndarray, growth: float) -> bool:
    """The frozen loop has brought the state to the origin's basin (module docstring)."""
    x = np.asarray(x_T, float)
    if not np.all(np.isfinite(x)) or np.abs(x).max() > DIVERGENCE_BOUND:
        return False
    return growth < 0 or not np.any(x)


@dataclass
class ShootingResult:
    """Best responses of a batch: ``J_BR`` (B,), the corrections ``v`` (B, n_pieces, m), the
    final states ``x_T`` (B, N, n), and the optimiser's iterations and function evaluations."""

    J_BR: np.ndarray
    v: torch.Tensor
    x_T: np.ndarray
    iterations: int
    evaluations: int
    wall_s: float


def best_responses(shooter: Shooter, x0: torch.Tensor, agent: torch.Tensor, *,
                   max_iterations: int, progress=None) -> ShootingResult:
    """L-BFGS on the corrections of the batch, from ``v = 0`` (docs/method.md#gauge);
    ``progress``, if given, is called with a line of text after each evaluation.

    The decision variable is ``w = sqrt(dt_v) v``, so that ``sum_k w_k' R w_k`` is the control
    cost of the pieces: the Hessian is near ``2 R`` whatever the piece width.
    """
    g = shooter.grid
    B, m = x0.shape[0], shooter.frozen.n_inputs
    scale = math.sqrt(g.control_step)
    w = torch.zeros(B, g.n_pieces, m, dtype=x0.dtype, requires_grad=True)
    rows = torch.arange(B)
    count = {"evaluations": 0}

    def objective():
        cost, _, _ = shooter.rollout(x0, w / scale)
        return cost[rows, agent]

    def closure():
        optimiser.zero_grad()
        loss = objective().sum()
        loss.backward()
        count["evaluations"] += 1
        if progress is not None:
            progress(f"best responses: evaluation {count['evaluations']}, sum of the costs "
                     f"{float(loss.detach()):.8g}, {time.perf_counter() - start:.0f} s")
        return loss

    start = time.perf_counter()
    optimiser = torch.optim.LBFGS([w], lr=1.0, max_iter=max_iterations, history_size=30,
                                  tolerance_grad=1e-12, tolerance_change=1e-15,
                                  line_search_fn="strong_wolfe")
    optimiser.step(closure)
    iterations = optimiser.state[optimiser._params[0]].get("n_iter", 0)
    # With gradients on (and no backward): a compiled piece then runs the version it has.
    cost, x_T, _ = shooter.rollout(x0, w / scale)
    return ShootingResult(cost[rows, agent].detach().numpy(), (w / scale).detach(),
                          x_T.detach().numpy(),
                          int(iterations), count["evaluations"], time.perf_counter() - start)
