r"""Learning without a probe: the Bellman error extrapolated to hypothetical network states.

The seed's critic learns only along the trajectory, so it needs persistence of excitation (the
probe). Here each scenario carries ``P`` hypothetical network states ``X^k`` (every agent's
``x``), and the Bellman error is evaluated there with a model, exactly as on the trajectory
(:meth:`aci.closed_loop.ClosedLoop.point_terms`, the same code): ``e = Upsilon(X)``, ``E_i``,
``sigma_i``, ``L_sigma_i``, every agent's current policy ``u_j(X)`` (its ``Wa_j``, no probe), the
model ``F_hat_j(X) = f_hat_j(X_j) + g_j(X_j) u_j(X)`` (the identifier's off-trajectory model:
the true drift, the DNN's network part, or the concurrent identifier's ``Y(X) theta_hat``),
``omega_i(X)``, ``r_i(X)`` and ``delta_i(X) = r_i + Wc_i' omega_i``. A rank condition on the
points replaces persistence of excitation (docs/method.md, "Extrapolation").

Points (one set per scenario, shared by its agents: agent ``i`` reads only its upstream part;
this project's choice, where the authors draw per agent):

- ``fixed``: ``X^k = s xi^k``, drawn once, ``xi`` uniform in ``[-1, 1]`` per component;
- ``grid``: ``X^k = s xi^k`` with ``xi`` the nodes of a regular grid on ``[-1, 1]`` in every
  component of the network state, ``g`` nodes per component (``P = g^(N n)``; the authors'
  single-agent grid is ``g = 5``, ``s = 2``: 25 points on ``[-2, 2]^2``), the same in every scenario;
- ``around_state``: ``X^k = x(t) + s xi^k``, ``xi`` redrawn every ``redraw_every`` seconds on
  the step grid (an event) and held across the steps in between.

``xi`` is part of the ODE state (rate zero), drawn from a NumPy generator keyed by
``(seed, scenario, redraw index)``: the right-hand side is a deterministic function of the
state, a resumed run is bitwise equal, and no draw happens inside a compiled step. The scenario
of a row is its index in the run's batch (row ``b`` is scenario ``b``), for the first draw and
every redraw alike (:meth:`Extrapolation.draws`).

Two critic updates (``update``):

- ``evaluation`` (default): at every redraw each agent's ``Wc_i`` is set to the least-squares
  solution of ``min sum_k (r_i(X^k) + Wc_i' omega_i(X^k))^2`` (a tiny ridge), under every
  agent's current actor weights: policy evaluation at the points. The critic does not flow in
  between, and the actor follows slowly, ``Wa_i' = -eta_a (Wa_i - Wc_i)``: the timescale
  separation of policy iteration (docs/method.md#extrapolation saw the flowing laws diverge on the five-agent
  network and this converge).
- ``flow``: the authors' laws, every term normalised by ``rho = 1 + nu omega' gamma omega``
  and the sums averaged over the points (:meth:`aci.critic.Critic.extrapolated_derivatives`,
  :meth:`aci.actor.Actor.extrapolated_derivative`).

Information structure: ``delta_i(X)`` depends on ``X`` over ``H_4(i)`` (the agents within four
hops upstream of ``i``) and on the models and actor weights of ``H_2(i)``; with
``around_state`` points ``X = x(t) + s xi``, so agent ``i``'s update reads ``x(t)`` over
``H_4(i)``. tests/test_extrapolation.py checks it by autograd on random chains and trees.
"""

from __future__ import annotations

import torch
from torch import nn

from .linalg import eigvalsh, solve
from .values import ConfigError, positive

POINT_SETS = {
    "fixed": "aci.points.fixed:FixedPoints",
    "around_state": "aci.points.around_state:AroundStatePoints",
    "grid": "aci.points.grid:GridPoints",
}
"""Registered point sets (``extrapolation.points``): ``name -> "aci.points.FILE:Class"``, a
:class:`aci.points.PointSet` in its own file, imported when a config names it
(docs/architecture.md#add-a-point-set)."""


def point_set_class(name: str):
    """The :class:`aci.points.PointSet` subclass registered as ``name`` in :data:`POINT_SETS`."""
    import importlib

    module, _, attr = POINT_SETS[name].partition(":")
    return getattr(importlib.import_module(module), attr)
UPDATES = ("evaluation", "flow")


class Extrapolation(nn.Module):
    """The hypothetical points of every scenario and what the critic does with them.

    Parameters
    ----------
    n_agents, n_states : int
    n_points : int
        ``P``, points per scenario.
    box : float
        ``s``: half-width of the draws, in state units.
    points : ``fixed``, ``around_state`` or ``grid``
    update : ``evaluation`` or ``flow``
    redraw_every : float
        Seconds between redraws (``around_state``) and least-squares evaluations
        (``evaluation``); a whole number of integration steps.
    seed : int
        Keys the draws with the scenario and the redraw index.
    ridge : float
        Relative ridge of the least-squares evaluation: ``ridge * trace(A) / M_i`` on the
        diagonal of ``A = sum_k omega^k omega^k'``.
    """

    def __init__(self, n_agents: int, n_states: int, *, n_points: int = 25, box: float = 1.0,
                 points: str = "around_state", update: str = "evaluation",
                 redraw_every: float = 0.1, seed: int = 0, ridge: float = 1e-10,
                 dtype=torch.float64):
        super().__init__()
        if points not in POINT_SETS:
            raise ValueError(f"unknown point set {points!r}; valid: {', '.join(POINT_SETS)}")
        if update not in UPDATES:
            raise ValueError(f"unknown update {update!r}; valid: {', '.join(UPDATES)}")
        self.n_agents, self.n_states, self.n_points = n_agents, n_states, n_points
        self.box, self.points_kind, self.update = float(box), points, update
        self.redraw_every, self.seed, self.ridge = float(redraw_every), int(seed), float(ridge)
        self.dtype = dtype
        self.point_set = point_set_class(points)(n_points, n_agents, n_states, self.seed)
        self.state_shapes = {"extrapolation_offsets": (n_points, n_states)}

    @property
    def evaluates(self) -> bool:
        """Whether the critic is set by least squares at the events (and does not flow)."""
        return self.update == "evaluation"

    @property
    def flows(self) -> bool:
        """Whether the extrapolated terms enter the critic's and actor's rates."""
        return self.update == "flow"

    def draw(self, scenario: int, index: int, device=None) -> torch.Tensor:
        """``xi`` for one scenario: (N, P, n), uniform in ``[-1, 1]``, keyed by
        ``(seed, scenario, index)`` (the same numbers on every machine and every resume); the
        grid's nodes for ``grid`` points, whatever the key (:attr:`point_set`)."""
        xi = self.point_set.offsets(scenario, index)
        return torch.as_tensor(xi.transpose(1, 0, 2).copy(), dtype=self.dtype, device=device)

    def draws(self, batch: int, index: int, first_scenario: int = 0, device=None) -> torch.Tensor:
        """The offsets (B, N, P, n) of rows ``0 .. batch - 1``, row ``b`` being scenario
        ``first_scenario + b``, at draw ``index``: the one keying rule of the first draw and
        every redraw."""
        return torch.stack([self.draw(first_scenario + b, index, device) for b in range(batch)])

    def initial_state(self, batch: int, scenario: int = 0, device=None) -> dict:
        """The offsets of scenarios ``scenario .. scenario + batch - 1`` at index 0
        (``scenario``: the first row's index in the run's batch)."""
        return {"extrapolation_offsets": self.draws(batch, 0, scenario, device)}

    def points(self, x: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """``X^k`` (B, P, N, n) from the state ``x`` (B, N, n) and the offsets (B, N, P, n)."""
        X = self.box * offsets.transpose(1, 2)
        return X + x[:, None] if self.point_set.follows_state else X

    def redraw(self, offsets: torch.Tensor, index: int, first_scenario: int = 0) -> torch.Tensor:
        """New offsets (``around_state``) for the rows of ``offsets``, the run's whole batch
        (row ``b`` is scenario ``first_scenario + b``, as in :meth:`initial_state`); ``fixed``
        and ``grid`` points stay."""
        if not self.point_set.redraws:
            return offsets
        return self.draws(offsets.shape[0], index, first_scenario, offsets.device)

    def least_squares(self, omega: torch.Tensor, r: torch.Tensor, mask: torch.Tensor):
        """``argmin_W sum_k (r^k + W' omega^k)^2`` per scenario and agent: (B, N, M).

        ``omega`` (B, P, N, M), ``r`` (B, P, N); ``mask`` (N, M) marks the real features (the
        padded ones get weight 0).
        """
        A, rhs = self.normal_equations(omega, r)
        return self.solve_normal_equations(A, rhs, mask)

    @staticmethod
    def normal_equations(omega: torch.Tensor, r: torch.Tensor):
        """``A = sum_k omega^k omega^k'`` (B, N, M, M) and ``-sum_k omega^k r^k`` (B, N, M) of
        :meth:`least_squares`: sums over the points, so blocks of points add up."""
        return torch.einsum("bpnm,bpnl->bnml", omega, omega), -torch.einsum("bpnm,bpn->bnm", omega, r)

    def solve_normal_equations(self, A: torch.Tensor, rhs: torch.Tensor, mask: torch.Tensor):
        """:meth:`least_squares` from its normal equations (:meth:`normal_equations`)."""
        size = mask.sum(-1).clamp_min(1.0)
        scale = torch.diagonal(A, dim1=-2, dim2=-1).sum(-1) / size  # trace / M_i, (B, N)
        diag = self.ridge * scale[..., None] * mask + (1 - mask)
        A = A + torch.diag_embed(diag)
        return solve(A, rhs[..., None])[..., 0] * mask

    @staticmethod
    def rank_condition(omega: torch.Tensor, rho: torch.Tensor, mask: torch.Tensor):
        """``lambda_min((1/P) sum_k omega^k omega^k' / rho^k)`` of each agent's real block (B, N).

        ``omega`` (B, P, N, M), ``rho`` (B, P, N); padded rows are lifted out of the minimum.
        """
        A = torch.einsum("bpnm,bpnl,bpn->bnml", omega, omega, 1 / rho) / omega.shape[1]
        lift = A.abs().sum(-1).amax(-1) + 1
        A = A + torch.diag_embed((1 - mask) * lift[..., None])
        return eigvalsh(A)[..., 0]



# ---------------------------------------------------------------------------- config checks
def check_extrapolation_config(cfg, basis_sizes: list[int], n_states: int) -> None:
    """The ``extrapolation`` section of ``cfg``, against the agents' basis sizes ``M_i`` and ``n``."""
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
    positive(e.box, "extrapolation.box")
    positive(e.ridge, "extrapolation.ridge", allow_zero=True)
    positive(e.redraw_every, "extrapolation.redraw_every")
    if e.stability_gate and e.update != "evaluation":
        raise ConfigError("extrapolation.stability_gate: gates the actor's target at each "
                          "least-squares evaluation, so it needs update: evaluation (got "
                          f"{e.update!r}); set stability_gate: false or update: evaluation")
    positive(e.gate_margin, "extrapolation.gate_margin", allow_zero=True)
    if e.gate_halvings < 0 or e.gate_halvings > 30:
        raise ConfigError(f"extrapolation.gate_halvings: must be an integer in 0..30 (steps 1, 1/2, "
                          f"..., 2^-gate_halvings), got {e.gate_halvings!r}")
    for name in ("gate_joint_above", "gate_sparse_above"):
        value = getattr(e, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"extrapolation.{name}: must be a positive integer (a number of agents in a strongly "
                              f"connected component), got {value!r}")
    ratio = e.redraw_every / cfg.solver.step_size
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ConfigError(f"extrapolation.redraw_every: must be a whole multiple of "
                          f"solver.step_size ({cfg.solver.step_size:g}), got {e.redraw_every:g}")
    point_set = point_set_class(e.points)
    try:
        point_set.check(e.n_points, len(basis_sizes) * n_states)
    except ValueError as err:
        raise ConfigError(f"extrapolation.n_points: {err}") from None
    if not point_set.redraws:
        for i, size in enumerate(basis_sizes):
            if e.n_points < size:
                raise ConfigError(
                    f"extrapolation.n_points: {e.n_points} fixed points can never satisfy the "
                    f"rank condition of agent {i + 1}, which has {size} features; use at least "
                    f"{max(basis_sizes)} points, or around_state points")
    if e.update == "flow" and cfg.solver.method == "split_rk4":
        raise ConfigError("solver.method: split_rk4 integrates one rank-one critic term exactly; "
                          "extrapolation's flow update needs rk4_fused (or another RK4 method)")
