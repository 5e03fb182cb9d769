r"""Explicit messages between the agents: views, message periods, loss and delay.

With a message ``period`` (the ``network`` section, :mod:`aci.network_config`) no agent reads
another agent's current value. Every agent ``i`` keeps a *view*: for every agent ``l`` the
freshest value it has received of ``x_l``, of ``Fhat_l`` (the identifier's derivative estimate)
and, under extrapolation, of ``Wa_l``, with the time stamp at which ``l`` produced them (one
stamp per ``l``: the three travel together). Its own entry is always its current exact value.

- At every message time ``t_m = m * period`` (a whole number of steps: an event on the step
  grid, :mod:`aci.events`), every agent ``k`` sends its whole view (own entry current, stamp
  ``t_m``) on each out-edge ``k -> i`` (``a_ik > 0``).
- The message on an edge is lost with probability ``loss``, independently per edge and message,
  from a generator keyed by ``(seed, MESSAGE_TAG, scenario, m)`` (as the points' draws,
  :func:`aci.points.uniform_draw`): a resume is bitwise and the scenarios of a batch see
  independent faults. It is delivered ``delay = d`` periods later; the last ``d`` outgoing
  messages are a ring buffer in the ODE state (``channel_buffer``).
- On delivery the receiver takes, per agent ``l``, the entry of the freshest message (the
  largest stamp among those delivered now) if it is newer than the one it holds: *freshest
  wins*. A quantity relayed over two edges is so at least two delays old.
- At ``t = 0`` every view holds the true initial values, stamp 0. Between message times the
  held values are constant state components (rate zero).
- ``channel_alive`` (per edge, 1 by default) multiplies every delivery: a link failure clears it.
  ``channel_attempts`` and ``channel_delivered`` count the messages per edge (observability).

Agent ``i`` computes everything from its view (:class:`aci.closed_loop.ClosedLoop`):
``E_i = [Upsilon_k(view_i x)]_{k in S_i}`` and so ``sigma_i``, ``L_sigma_i``, ``u_i`` (its own
``Wa_i``) and ``r_i``; ``omega_i`` from ``Upsilon_k(view_i Fhat)``; under extrapolation its points
``X^{(i),k} = view_i x + s xi^k``, where every other agent's policy uses ``view_i``'s ``Wa_j``
(:meth:`Channels.view_points`). The plant, agent ``i``'s identifier and its probe are local.
Each agent evaluates a whole network from its own view, so these terms cost ``N`` times the
ideal channels' (docs/method.md#messages-and-faults).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .values import ConfigError

MESSAGE_TAG = 0x6D657373
"""Keys the loss draws apart from every other draw of the same seed and scenario ("mess")."""


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: must be a finite number, got {value!r}")
    return float(value)


def _periods(value: float, unit: float) -> int | None:
    """``value / unit`` as a whole number, or None."""
    ratio = value / unit
    whole = round(ratio)
    return whole if abs(ratio - whole) <= 1e-9 * max(1.0, ratio) else None


def check_network_config(cfg) -> None:
    """The message fields of ``cfg.network`` (period, loss, delay, seed) and the combinations
    the channels do not support; one :class:`ConfigError` for the first problem."""
    net, h = cfg.network, cfg.solver.step_size
    if net.period is None:
        for name in ("loss", "delay"):
            value = getattr(net, name)
            if value != 0:
                raise ConfigError(
                    f"network.{name}: {value!r} needs a message period (network.period, "
                    f"seconds between two messages, a whole number of solver.step_size = {h:g}); "
                    f"set network.period, or network.{name}: 0 for ideal channels")
        return
    period = _number(net.period, "network.period")
    steps = _periods(period, h) if period > 0 else None
    if steps is None or steps < 1:
        raise ConfigError(
            f"network.period: must be a positive whole number of solver.step_size ({h:g} s), "
            f"got {net.period!r}; e.g. {h:g} (a message every step) or {10 * h:g}")
    duration = cfg.solver.duration
    if period > duration:
        raise ConfigError(
            f"network.period: {period:g} s is longer than the run (solver.duration = {duration:g} s): "
            f"no message would arrive after t = 0; shorten network.period")
    loss = _number(net.loss, "network.loss")
    if not 0 <= loss < 1:
        raise ConfigError(f"network.loss: must be a probability in [0, 1) (the share of messages "
                          f"lost on each edge), got {net.loss!r}")
    delay = _number(net.delay, "network.delay")
    d = _periods(delay, period) if delay >= 0 else None
    if d is None:
        raise ConfigError(
            f"network.delay: must be a non-negative whole number of network.period ({period:g} s), "
            f"got {net.delay!r}; e.g. 0, {period:g} or {5 * period:g}")
    if delay > duration:
        raise ConfigError(
            f"network.delay: {delay:g} s is longer than the run (solver.duration = {duration:g} s): "
            f"no message would arrive after t = 0; shorten network.delay")
    if net.seed is not None and (isinstance(net.seed, bool) or not isinstance(net.seed, int)
                                 or not 0 <= net.seed < 2**63):
        raise ConfigError(f"network.seed: must be an integer in [0, 2**63) or null (the "
                          f"experiment's seed), got {net.seed!r}")
    xc = cfg.extrapolation
    if xc.enabled and cfg.identifier.kind != "exact":
        raise ConfigError(
            f"identifier.kind: {cfg.identifier.kind!r} under extrapolation with a message period: "
            f"each agent evaluates the others' models at its points, and the learnt models' "
            f"parameters are not relayed; use identifier.kind: exact, or network.period: null")
    if xc.enabled and xc.stability_gate:
        raise ConfigError(
            "extrapolation.stability_gate: linearises the whole network's loop from every "
            "agent's current weights, which no agent holds under a message period; set "
            "stability_gate: false, or network.period: null")


class Channels(nn.Module):
    """The views, the ring buffer of messages and the message event (module docstring).

    Parameters
    ----------
    graph : Graph
    n_states, n_basis : int
        ``n`` and the padded ``M``.
    period, loss, delay : float
        Seconds, probability, seconds (a whole number of periods).
    seed : int
        Keys the loss draws with :data:`MESSAGE_TAG`, the scenario and the message index.
    carries_actor : bool
        Whether the views hold the actor weights (under extrapolation, where every agent
        evaluates the others' policies at its points).
    """

    def __init__(self, graph, n_states: int, n_basis: int, *, period: float, loss: float = 0.0,
                 delay: float = 0.0, seed: int = 0, carries_actor: bool = False,
                 dtype=torch.float64):
        super().__init__()
        N, n, M = graph.n_agents, n_states, n_basis
        self.n_agents, self.n_states, self.n_basis = N, n, M
        self.period, self.loss, self.seed = float(period), float(loss), int(seed)
        self.delay_periods = round(delay / period)
        self.carries_actor = carries_actor
        self.register_buffer("edges", torch.as_tensor(graph.adjacency > 0, dtype=dtype),
                             persistent=False)  # (N_i, N_k): 1 where i hears k
        self.register_buffer("own", torch.eye(N, dtype=torch.bool), persistent=False)
        # agent indices, made once: the gathers of a view run at every Runge-Kutta stage
        self.register_buffer("agents", torch.arange(N), persistent=False)
        self.register_buffer("upstream", self._upstream(graph), persistent=False)
        # the build's slots, so that a failed link's fraction stays that of its life
        self.register_buffer("slot_senders", torch.as_tensor(graph.in_index), persistent=False)
        self.width = 2 * n + (M if carries_actor else 0) + 1  # x, Fhat, [Wa], stamp
        self.state_shapes = {"view_x": (N, n), "view_fhat": (N, n),
                             **({"view_actor": (N, M)} if carries_actor else {}),
                             "view_stamp": (N,), "channel_alive": (N,),
                             "channel_attempts": (N,), "channel_delivered": (N,)}
        if self.delay_periods:
            self.state_shapes["channel_buffer"] = (self.delay_periods, N, self.width)

    @staticmethod
    def _upstream(graph) -> torch.Tensor:
        """(N_i, N_l) bool: whether ``l`` is upstream of ``i`` in ``graph`` (``i`` can hear of ``l``)."""
        reads = torch.zeros(graph.n_agents, graph.n_agents, dtype=torch.bool)
        for i in range(graph.n_agents):
            reads[i, [j for j in graph.upstream(i) if j != i]] = True
        return reads

    def set_graph(self, graph) -> None:
        """After a link failure: the agents whose values each agent can still hear of (the age's
        agents) are those upstream of it in ``graph``, the graph left."""
        self.upstream.copy_(self._upstream(graph).to(self.upstream.device))

    @classmethod
    def from_config(cls, cfg, graph, n_states: int, n_basis: int, dtype=torch.float64):
        """The channels of ``cfg.network`` (``None`` for ideal channels)."""
        net = cfg.network
        if net.period is None:
            return None
        return cls(graph, n_states, n_basis, period=net.period, loss=net.loss, delay=net.delay,
                   seed=cfg.seed if net.seed is None else net.seed,
                   carries_actor=cfg.extrapolation.enabled, dtype=dtype)

    # ------------------------------------------------------------------ state
    def initial_state(self, x0: torch.Tensor, F_hat: torch.Tensor, actor_weights: torch.Tensor) -> dict:
        """Every view at the true initial values (stamp 0), every link alive, no message yet.
        ``x0``, ``F_hat`` (B, N, n), ``actor_weights`` (B, N, M)."""
        B, N = x0.shape[:2]
        spread = lambda v: v[:, None].expand(B, N, *v.shape[1:]).clone()  # noqa: E731
        zeros = x0.new_zeros(B, N, N)
        parts = {"view_x": spread(x0), "view_fhat": spread(F_hat), "view_stamp": zeros.clone(),
                 "channel_alive": torch.ones_like(zeros), "channel_attempts": zeros.clone(),
                 "channel_delivered": zeros.clone()}
        if self.carries_actor:
            parts["view_actor"] = spread(actor_weights)
        if self.delay_periods:  # the message of t = 0 (the initial views) in every slot
            message = self._outgoing(parts, x0, F_hat, actor_weights, 0.0)
            parts["channel_buffer"] = message[:, :, None].expand(
                B, N, self.delay_periods, N, self.width).clone()
        return parts

    def zero_rates(self, parts: dict) -> dict:
        """The rates of the channels' components: all zero (held between messages)."""
        return {name: torch.zeros_like(parts[name]) for name in self.state_shapes}

    # ------------------------------------------------------------------ views
    def _current(self, held: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        """A view (B, N_i, N_l, ...) with agent ``i``'s own entry its current value ``own`` (B, N, ...)."""
        mask = self.own.reshape(*self.own.shape, *([1] * (held.ndim - 3)))
        return torch.where(mask, own[:, None], held)

    def state_views(self, parts: dict) -> torch.Tensor:
        """Every agent's view of the network state (B, N_i, N, n), its own entry current."""
        return self._current(parts["view_x"], parts["x"])

    def actor_views(self, parts: dict) -> torch.Tensor:
        """Every agent's view of the actor weights (B, N_i, N, M), its own entry current."""
        return self._current(parts["view_actor"], parts["actor_weights"])

    def gather_own_support(self, ops, per_view: torch.Tensor) -> torch.Tensor:
        """``[v^{(i)}_k]_{k in S_i}`` (..., N_i, K, n) from a quantity of every agent ``k`` in
        every agent ``i``'s view, (..., N_i, N_k, n); zero-padded as
        :meth:`aci.graph.GraphOperators.gather_neighbourhood`."""
        ext = torch.cat([per_view, torch.zeros_like(per_view[..., :1, :])], dim=-2)
        return ext[..., self.agents[:, None], ops.neighbourhood_index, :]

    def neighbourhood_errors(self, ops, parts: dict) -> torch.Tensor:
        """``E_i = [Upsilon_k(view_i x)]_{k in S_i}`` (B, N, K, n)."""
        return self.gather_own_support(ops, ops.upsilon(self.state_views(parts)))

    def neighbourhood_directions(self, ops, parts: dict, F_hat: torch.Tensor) -> torch.Tensor:
        """``[Upsilon_k(view_i Fhat)]_{k in S_i}`` (B, N, K, n), agent ``i``'s own ``Fhat_i``
        (B, N, n) current: the direction of ``omega_i``."""
        views = self._current(parts["view_fhat"], F_hat)
        return self.gather_own_support(ops, ops.upsilon(views))

    def view_points(self, extrapolation, parts: dict, offsets: torch.Tensor) -> torch.Tensor:
        """Agent ``i``'s points ``X^{(i),k} = view_i x + s xi^k`` (B, N_i, P, N, n) (``s xi^k``
        alone for points that do not follow the state); ``offsets`` (B, N, P, n)."""
        X = extrapolation.box * offsets.transpose(1, 2)[:, None]  # (B, 1, P, N, n)
        if not extrapolation.point_set.follows_state:
            return X.expand(-1, self.n_agents, -1, -1, -1)
        return X + self.state_views(parts)[:, :, None]

    def point_terms(self, loop, parts: dict) -> tuple:
        """:meth:`aci.closed_loop.ClosedLoop.point_terms` with messages: agent ``i``'s terms at
        its own points ``X^{(i),k}`` around its view, every other agent's policy under ``i``'s
        view of its ``Wa_j`` (:meth:`view_points`): ``N`` networks per point, of each of which
        one agent's row is kept. ``omega``, ``r``, ``delta``, ``L_sigma``, ``g`` (B, P, N, ...)."""
        X = self.view_points(loop.extrapolation, parts, parts["extrapolation_offsets"])  # (B, N_i, P, N, n)
        B, N, P = X.shape[:3]
        flat = X.reshape(B * N * P, *X.shape[3:])

        def per_point(w):  # (B, N_i, N, ...) -> (B N_i P, N, ...)
            return w[:, :, None].expand(B, N, P, *w.shape[2:]).reshape(B * N * P, *w.shape[2:])
        E, _, jac, L_sigma, g, u = loop.policy_terms(loop.ops.upsilon(flat), flat,
                                                     per_point(self.actor_views(parts)))
        f_hat = loop.identifier.drift_model(X.reshape(B, N * P, *X.shape[3:]), parts)
        F_hat = f_hat.reshape(flat.shape) + (g @ u[..., None])[..., 0]
        critic = parts["critic_weights"][:, None].expand(B, N, *parts["critic_weights"].shape[1:])
        omega, r, delta = loop.bellman_terms(E, jac, u, F_hat, per_point(critic))
        rows = self.agents

        def own(v):  # (B N_i P, N, ...) -> (B, P, N, ...): agent i's row of its own networks
            return v.reshape(B, N, P, *v.shape[1:])[:, rows, :, rows].movedim(0, 2)
        return own(omega), own(r), own(delta), own(L_sigma), own(g)

    @staticmethod
    def estimate(loop, t, parts: dict) -> torch.Tensor:
        """Every agent's ``Fhat`` (B, N, n) at ``(t, parts)``, its policy from its view: what it
        sends (:class:`aci.closed_loop.ClosedLoop`'s evaluation, up to the identifier)."""
        E = loop.channels.neighbourhood_errors(loop.ops, parts)
        *_, g, u = loop.policy_terms(None, parts["x"], parts["actor_weights"], E)
        return loop.identifier.derivatives(parts["x"], u, u + loop.probe(t), parts, g=g)[0]

    # ------------------------------------------------------------------ the message event
    def _outgoing(self, parts, x, F_hat, actor_weights, t: float) -> torch.Tensor:
        """What every agent ``k`` sends at ``t``: its view, own entry current and stamped ``t``,
        (B, N_k, N_l, width)."""
        pieces = [self._current(parts["view_x"], x), self._current(parts["view_fhat"], F_hat)]
        if self.carries_actor:
            pieces.append(self._current(parts["view_actor"], actor_weights))
        stamps = torch.where(self.own, torch.full_like(parts["view_stamp"], t), parts["view_stamp"])
        return torch.cat([*pieces, stamps[..., None]], dim=-1)

    def kept(self, batch: int, index: int, device=None, dtype=torch.float64) -> torch.Tensor:
        """(B, N_i, N_k) float: 1 where message ``index`` on edge ``k -> i`` is not lost, keyed
        by ``(seed, MESSAGE_TAG, scenario, index)``, row ``b`` being scenario ``b``."""
        N = self.n_agents
        if self.loss == 0:
            return torch.ones(batch, N, N, dtype=dtype, device=device)
        draws = np.stack([np.random.default_rng([self.seed, MESSAGE_TAG, b, int(index)]).random((N, N))
                          for b in range(batch)])
        return torch.as_tensor(draws >= self.loss, dtype=dtype, device=device)

    def exchange(self, parts: dict, F_hat: torch.Tensor, t: float) -> dict:
        """The message event at ``t = m * period``: send, buffer, lose, deliver (module
        docstring). ``F_hat`` (B, N, n): every agent's current estimate. Returns the new parts."""
        m, d = round(t / self.period), self.delay_periods
        outgoing = self._outgoing(parts, parts["x"], F_hat, parts["actor_weights"], t)
        parts = dict(parts)
        if d:  # deliver what was sent d periods ago, keep what is sent now in its slot
            slot = m % d
            buffer = parts["channel_buffer"].clone()
            sent = buffer[:, :, slot].clone()
            buffer[:, :, slot] = outgoing
            parts["channel_buffer"] = buffer
        else:
            sent = outgoing
        B, N = sent.shape[:2]
        if m - d < 0:  # only the initial views in flight: nothing new to deliver
            return parts
        live = self.edges * parts["channel_alive"]  # (B, N_i, N_k)
        delivered = live * self.kept(B, m - d, sent.device, sent.dtype)
        parts["channel_attempts"] = parts["channel_attempts"] + live
        parts["channel_delivered"] = parts["channel_delivered"] + delivered
        stamps = sent[..., -1]  # (B, N_k, N_l)
        offered = torch.where(delivered[..., None] > 0, stamps[:, None], -math.inf)  # (B, N_i, N_k, N_l)
        best, sender = offered.max(dim=2)  # (B, N_i, N_l)
        take = (best > parts["view_stamp"]) & ~self.own
        index = sender[:, :, None, :, None].expand(B, N, 1, N, self.width)
        fresh = sent[:, None].expand(B, N, N, N, self.width).gather(2, index)[:, :, 0]  # (B, N_i, N_l, W)
        n, M = self.n_states, self.n_basis
        columns = {"view_x": slice(0, n), "view_fhat": slice(n, 2 * n),
                   **({"view_actor": slice(2 * n, 2 * n + M)} if self.carries_actor else {}),
                   "view_stamp": slice(self.width - 1, self.width)}
        for name, cols in columns.items():
            value = fresh[..., cols]
            if name == "view_stamp":
                value = value[..., 0]
                parts[name] = torch.where(take, value, parts[name])
            else:
                parts[name] = torch.where(take[..., None], value, parts[name])
        return parts

    def cut(self, parts: dict, receiver: int, sender: int) -> dict:
        """``parts`` with the link ``sender -> receiver`` (0-based agents) dead for good: no
        message crosses it again (a link failure)."""
        alive = parts["channel_alive"].clone()
        alive[:, receiver, sender] = 0
        return dict(parts, channel_alive=alive)

    # ------------------------------------------------------------------ observability
    def delivered_fraction(self, parts: dict) -> torch.Tensor:
        """Delivered over sent messages per edge (B, N_i, N_k); NaN where none was sent."""
        attempts = parts["channel_attempts"]
        return torch.where(attempts > 0, parts["channel_delivered"] / attempts.clamp_min(1),
                           torch.full_like(attempts, math.nan))

    def delivered_per_slot(self, ops, parts: dict) -> torch.Tensor:
        """:meth:`delivered_fraction` at agent ``i``'s in-neighbour slots (B, N, K_in), the
        senders of the graph the channels were built on (a failed link keeps the fraction of its
        life, not the current ``ops.in_index``'s padding); NaN at padded slots."""
        fraction = self.delivered_fraction(parts)
        padded = torch.cat([fraction, torch.full_like(fraction[..., :1], math.nan)], dim=-1)
        senders = self.slot_senders
        return padded.gather(-1, senders.expand(*padded.shape[:-2], *senders.shape))

    def age(self, t, parts: dict) -> torch.Tensor:
        """The age ``t - stamp`` of the oldest value agent ``i`` holds of an agent upstream of
        it (B, N); 0 for an agent with nothing upstream. ``t`` a float or (B,)."""
        t = torch.as_tensor(t, dtype=parts["view_stamp"].dtype, device=parts["view_stamp"].device)
        t = t.reshape(-1, 1, 1) if t.ndim else t
        ages = torch.where(self.upstream, t - parts["view_stamp"], torch.zeros_like(parts["view_stamp"]))
        return ages.amax(-1)


def edge_labels(graph) -> list[tuple[int, int, str]]:
    """``(receiver, slot, "k->i")`` of every edge (1-based names), slots of ``graph.in_index``."""
    return [(i, slot, f"{int(k) + 1}->{i + 1}") for i in range(graph.n_agents)
            for slot, k in enumerate(graph.in_index[i]) if graph.in_weight[i, slot] > 0]


def message_summary(traj, graph, network_cfg) -> dict:
    """summary.json's ``network``: the fault model, scenario 0's delivered fraction per edge
    (over the run) and the age of the oldest value each agent holds (its mean over the records
    and its largest), and with a batch the same over the scenarios (mean and worst)."""
    times = np.asarray(traj.times, dtype=float)
    span = max(times[-1] - times[0], 1e-300)
    final = traj.last("delivered_fraction")  # (B, N, K_in), every agent
    ages = np.asarray(traj.message_age)  # (T, B, K): the recorded agents
    agents = range(ages.shape[2]) if traj.agents is None else traj.agents
    mean_age = np.trapezoid(ages, times, axis=0) / span if len(times) > 1 else ages[0]  # (B, K)
    worst_age = ages.max(axis=0)
    edges = edge_labels(graph)
    # None where nothing was sent yet (a delay longer than the run)
    rounded = lambda v: None if np.isnan(v) else float(np.round(v, 12))  # noqa: E731
    out = {"period": network_cfg.period, "loss": network_cfg.loss, "delay": network_cfg.delay,
           "delivered_fraction": {name: rounded(final[0, i, s]) for i, s, name in edges},
           "mean_age_s": {f"agent_{int(a) + 1}": rounded(mean_age[0, c]) for c, a in enumerate(agents)},
           "max_age_s": {f"agent_{int(a) + 1}": rounded(worst_age[0, c]) for c, a in enumerate(agents)}}
    if final.shape[0] > 1:
        out["batch"] = {
            "delivered_fraction": {name: {"mean": rounded(final[:, i, s].mean()),
                                          "min": rounded(final[:, i, s].min())} for i, s, name in edges},
            "mean_age_s": {f"agent_{int(a) + 1}": {"mean": rounded(mean_age[:, c].mean()),
                                                   "max": rounded(mean_age[:, c].max())}
                           for c, a in enumerate(agents)}}
    return out
