"""Links that fail for good at given times (``network.failures``; docs/method.md#link-failures).

A failure ``{time, receiver, sender}`` removes the edge ``sender -> receiver`` at ``time`` (a
whole number of integration steps): ``a_ij = 0`` for receiver ``i``, sender ``j`` (or
``a_i0 = 0``, the pinning link, for ``sender: 0``). Failures sorted by time cut the run into
*epochs*: epoch ``e`` runs with the graph left after the first ``e`` failures (those at one time
fall together). Everything the closed loop reads of the graph follows from that graph by the
rules of :class:`aci.graph.Graph`, mapped onto epoch 0's slot layout (no re-layout: the state
keeps its shape):

- ``in_index``/``in_weight`` (``Upsilon``): a lost edge's slot reads the zero row, weight 0;
- ``diagonal`` ``a_i0 + d_i`` and the ``policy_coefficients`` (``a_i0 + d_i`` at ``i``'s own
  slot, ``-a_ji`` at ``j``'s): the new graph's;
- ``neighbourhood_index``: the support ``S_i`` recomputed by the agent's support rule on the
  graph left, a subset of epoch 0's; the slot of an agent that left it reads zero in ``E_i``
  and in the gathers of ``Upsilon_k(Fhat)``;
- the cost's ``state_weights`` (N, K, n, n): zero on a slot that left ``S_i`` and on a slot
  ``j`` with ``a_ij = 0`` now (``r_i`` holds no term of an agent that ``i`` does not hear);
- the critic's feature ``mask`` (N, M): the features of ``sigma_i`` that vanish identically
  once the lost slots read zero are masked out, found numerically (the agent's basis at
  random points with those slots zeroed), so any basis works: for a quadratic basis the
  lost agent's blocks and their cross terms, for an MLP basis none.

:class:`LinkFailures` holds every epoch's tables, built once; :meth:`LinkFailures.set_epoch`
copies one epoch's into the loop's buffers in place, so compiled code reads the new values
without compiling again. The failure event (:meth:`LinkFailures.event`, one-shot on the step
grid) sets the epoch and zeroes the lost features' critic and actor weights and their rows
and columns of ``gamma`` (as padded features: ``gamma`` stays block-diagonal between the live
and the lost features, so the lost weights never move again). The epoch is a function of the
time alone (:meth:`LinkFailures.epoch_at`): the integrator sets it at the start of every
interval (a resume, a re-integration) and the recorded quantities are evaluated per epoch
(:meth:`LinkFailures.by_epoch`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .events import Event
from .graph import Graph, unreachable_from_leader
from .values import ConfigError, Errors, is_number

VANISH_SAMPLES = 64
"""Random points at which a feature must be zero, with the lost slots zeroed, to count as one that
vanishes identically."""

VANISH_TOLERANCE = 1e-12
"""``|sigma_m| <= VANISH_TOLERANCE * max |sigma|`` at every sample counts as zero: a feature that
vanishes identically is exactly 0 or rounding; a live one is of the size of the others."""

TIME_TOLERANCE = 1e-9
"""Relative tolerance of a failure time against the step grid (as :mod:`aci.events`)."""


@dataclass(frozen=True)
class Failure:
    """One link failure: ``receiver`` stops hearing ``sender`` at ``time`` (agents numbered from
    1, ``sender`` 0 the leader)."""

    time: float
    receiver: int
    sender: int

    def __str__(self) -> str:
        return f"agent {self.receiver} ceasing to hear {_name(self.sender)} at {self.time:g} s"


def _name(sender: int) -> str:
    return "the leader" if sender == 0 else f"agent {sender}"


def failures_of(raw) -> list[Failure]:
    """The config's ``network.failures`` as :class:`Failure`s sorted by time (stable: equal times
    keep their order); assumes :func:`check_link_failures` passed."""
    out = [Failure(float(f["time"]), int(f["receiver"]), int(f["sender"])) for f in raw or []]
    return sorted(out, key=lambda f: f.time)


def reduced_graph(adjacency, pinning, failures) -> tuple[np.ndarray, np.ndarray]:
    """``(adjacency, pinning)`` with the links of ``failures`` removed."""
    A, a0 = np.array(adjacency, dtype=float), np.array(pinning, dtype=float)
    for f in failures:
        if f.sender == 0:
            a0[f.receiver - 1] = 0.0
        else:
            A[f.receiver - 1, f.sender - 1] = 0.0
    return A, a0


def _integer(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_link_failures(cfg, adjacency, pinning, errors: Errors) -> None:
    """The ``network.failures`` of ``cfg`` against the graph ``(adjacency (N, N), pinning (N,))``.

    One :class:`ConfigError` message per bad failure, collected in ``errors``, naming the value
    and the fix: an entry that is not ``{time, receiver, sender}``; a receiver or sender out of
    range; a time that is negative, beyond ``solver.duration`` or not a whole number of steps; a
    link that does not exist (or failed already); a graph left without a path from the leader to
    some agent (naming the agents cut off and the failure that cuts them).
    """
    raw = cfg.network.failures
    if raw is None:
        raw = []
    if not isinstance(raw, (list, tuple)):
        with errors.check():
            raise ConfigError(f"network.failures: expected a list of {{time, receiver, sender}}, got "
                              f"{raw!r}")
        return
    with errors.check():
        mine = Errors()
        _check_failures(cfg, raw, adjacency, pinning, mine)
        mine.raise_any()


def _check_failures(cfg, raw, adjacency, pinning, errors: Errors) -> None:
    """:func:`check_link_failures` of the list ``raw``: each entry, then the graph after each time."""
    N = len(pinning)
    s = cfg.solver
    step, duration = s.step_size, s.duration
    good = []
    for k, f in enumerate(raw):
        where = f"network.failures.{k + 1}"
        with errors.check():
            if not isinstance(f, dict) or set(f) != {"time", "receiver", "sender"}:
                raise ConfigError(f"{where}: expected {{time: seconds, receiver: agent, sender: agent "
                                  f"or 0 for the leader}}, got {f!r}")
            r, j, t = f["receiver"], f["sender"], f["time"]
            bad = []
            if not _integer(r) or not 1 <= r <= N:
                bad.append(f"{where}.receiver: must be an agent 1..{N}, got {r!r}")
            if not _integer(j) or not 0 <= j <= N:
                bad.append(f"{where}.sender: must be an agent 1..{N} or 0 (the leader), got {j!r}")
            elif j == r:
                bad.append(f"{where}.sender: agent {r} does not hear itself (no self-loops); name "
                           f"another agent or 0 (the leader)")
            if not is_number(t) or not np.isfinite(t):
                bad.append(f"{where}.time: must be a number of seconds, got {t!r}")
            elif t < 0:
                bad.append(f"{where}.time: must be >= 0 (0: the link is gone from the start), got {t:g}")
            elif is_number(duration) and t > duration:
                bad.append(f"{where}.time: {t:g} s lies beyond solver.duration ({duration:g} s): "
                           f"the link would never fail; lower it or remove the failure")
            elif is_number(step) and step > 0:
                ratio = t / step
                if abs(ratio - round(ratio)) > TIME_TOLERANCE * max(1.0, ratio):
                    bad.append(f"{where}.time: {t:g} s is not a whole number of steps of "
                               f"solver.step_size ({step:g} s; failures happen on the step grid); "
                               f"e.g. {round(ratio) * step:g}")
            if bad:
                raise ConfigError(*bad)
            good.append((k, Failure(float(t), int(r), int(j))))
    A, a0 = np.array(adjacency, dtype=float), np.array(pinning, dtype=float)
    failed: dict = {}  # link -> the failure that removed it; a bad failure is not applied
    cut = False
    order = sorted(good, key=lambda kf: kf[1].time)
    for position, (k, f) in enumerate(order):
        where = f"network.failures.{k + 1}"
        with errors.check():
            i = f.receiver - 1
            weight = a0[i] if f.sender == 0 else A[i, f.sender - 1]
            link = (f.receiver, f.sender)
            if link in failed:
                raise ConfigError(f"{where}: the link {_name(f.sender)} -> agent {f.receiver} has "
                                  f"failed already ({failed[link]}); remove one of the two")
            if weight <= 0:
                heard = [int(j) + 1 for j in np.flatnonzero(A[i] > 0)]
                hears = (f"agents {heard}" if heard else "no agent") + \
                    (" and the leader (sender 0)" if a0[i] > 0 else ", not the leader")
                raise ConfigError(f"{where}: agent {f.receiver} does not hear {_name(f.sender)} "
                                  f"(a_{f.receiver}{f.sender} = 0), so that link cannot fail; "
                                  f"agent {f.receiver} hears {hears}")
            failed[link] = f
            if f.sender == 0:
                a0[i] = 0.0
            else:
                A[i, f.sender - 1] = 0.0
        later = order[position + 1][1].time if position + 1 < len(order) else None
        if later is not None and later == f.time:
            continue  # failures at one time act together: the graph is checked after the last
        if cut:
            continue  # every graph after a cut would only repeat it
        with errors.check():
            unreachable = unreachable_from_leader(A, a0)
            cut = bool(unreachable)
            if unreachable:
                together = [g for _, g in order if g.time == f.time]
                what = " and ".join(str(g) for g in together)
                raise ConfigError(
                    f"{where}: {what} leaves agent{'s' if len(unreachable) > 1 else ''} "
                    f"{unreachable} without a path from the leader (no spanning tree); every agent "
                    f"must stay reachable: remove this failure or add a link into "
                    f"{'them' if len(unreachable) > 1 else 'it'} from a reachable agent")


class LinkFailures(nn.Module):
    """Every epoch's graph tables on epoch 0's slot layout, and the failure event.

    Buffers, stacked over the epochs ``E = 1 + number of distinct failure times``: ``in_index``,
    ``in_weight`` (E, N, K_in), ``diagonal`` (E, N), ``neighbourhood_index``,
    ``policy_coefficients`` (E, N, K), ``state_weights`` (E, N, K, n, n), ``mask`` (E, N, M).

    Parameters
    ----------
    graph : Graph
        Epoch 0's graph, with the agents' support specs.
    failures : list of Failure
        Sorted by time (:func:`failures_of`).
    state_weights : tensor (N, K, n, n)
        Epoch 0's cost weights (``ClosedLoop.state_weights``).
    basis : NetworkBasis
        The agents' bases (for the features that vanish) and their mask.
    """

    def __init__(self, graph: Graph, failures: list[Failure], state_weights: torch.Tensor,
                 basis, dtype=torch.float64):
        super().__init__()
        self.failures = list(failures)
        self.times = sorted({f.time for f in self.failures})
        N, K = graph.n_agents, graph.max_neighbourhood
        n = state_weights.shape[-1]
        tables = {k: [] for k in ("in_index", "in_weight", "diagonal", "neighbourhood_index",
                                  "policy_coefficients", "state_weights", "mask")}
        self.graphs = []
        """The :class:`Graph` of every epoch (its own slot layout)."""
        for e in range(len(self.times) + 1):
            gone = [f for f in self.failures if e > 0 and f.time <= self.times[e - 1]]
            A, a0 = reduced_graph(graph.adjacency, graph.pinning, gone)
            g = Graph(A, a0, supports=graph.support_specs)
            self.graphs.append(g)
            in_index = graph.in_index.copy()
            live = (in_index < N) & (A[np.arange(N)[:, None], np.minimum(in_index, N - 1)] > 0)
            in_index[~live] = N
            tables["in_index"].append(in_index)
            tables["in_weight"].append(np.where(live, graph.in_weight, 0.0))
            tables["diagonal"].append(g.pinning + g.in_degree)
            hood = graph.neighbourhood_index.copy()
            coeff = np.zeros((N, K))
            weights = state_weights.detach().cpu().double().numpy().copy()
            mask = basis.mask.cpu().numpy().copy()
            for i in range(N):
                support = set(g.support(i))
                lost = []
                for slot, j in enumerate(graph.neighbourhood_index[i]):
                    if j >= N:
                        continue
                    if j not in support:
                        hood[i, slot] = N
                        lost.append(slot)
                        weights[i, slot] = 0.0
                    elif j == i:
                        coeff[i, slot] = g.pinning[i] + g.in_degree[i]
                    else:
                        coeff[i, slot] = -A[j, i]
                        if A[i, j] <= 0:
                            weights[i, slot] = 0.0
                if lost:
                    mask[i, : basis.n_basis_per_agent[i]] &= self._surviving(basis, i, lost, n, dtype)
            tables["neighbourhood_index"].append(hood)
            tables["policy_coefficients"].append(coeff)
            tables["state_weights"].append(weights)
            tables["mask"].append(mask)
        for name, values in tables.items():
            stacked = torch.as_tensor(np.stack(values))
            if stacked.is_floating_point() or name == "mask":
                stacked = stacked.to(dtype)
            self.register_buffer(name, stacked, persistent=False)
        self.epoch = 0
        """The epoch whose tables the loop holds now."""

    @staticmethod
    def _surviving(basis, i: int, lost: list[int], n: int, dtype) -> np.ndarray:
        """(M_i,) bool: agent ``i``'s features that do not vanish identically once the slots
        ``lost`` read zero (its basis at :data:`VANISH_SAMPLES` random points, fixed seed)."""
        module, K_i = basis.bases[i], basis.neighbourhood_sizes[i]
        gen = torch.Generator().manual_seed(0)
        E = torch.randn(VANISH_SAMPLES, K_i, n, generator=gen, dtype=torch.float64).to(dtype)
        E[:, lost] = 0
        with torch.no_grad():
            sigma = module(E.reshape(VANISH_SAMPLES, K_i * n)).abs().amax(0)
        scale = float(sigma.max()) if sigma.numel() else 0.0
        return (sigma > VANISH_TOLERANCE * max(scale, 1e-300)).cpu().numpy()

    @property
    def n_epochs(self) -> int:
        return len(self.times) + 1

    def epoch_at(self, t: float) -> int:
        """The epoch in force at time ``t``: the number of failure times ``<= t`` (a failure at
        ``t`` has happened once the state at ``t`` is recorded)."""
        slack = TIME_TOLERANCE * max(1.0, abs(float(t)))
        return sum(1 for s in self.times if s <= float(t) + slack)

    def set_epoch(self, loop, epoch: int) -> None:
        """Copy epoch ``epoch``'s tables into ``loop``'s buffers, in place."""
        if epoch == self.epoch:
            return
        ops = loop.ops
        for name in ("in_index", "in_weight", "diagonal", "neighbourhood_index",
                     "policy_coefficients"):
            getattr(ops, name).copy_(getattr(self, name)[epoch])
        loop.state_weights.copy_(self.state_weights[epoch])
        loop.policy_tangents.copy_(loop.tangents_of(ops.policy_coefficients, loop.n_states))
        loop.critic.mask.copy_(self.mask[epoch])
        if getattr(loop, "channels", None) is not None:  # the agents each one still hears of
            loop.channels.set_graph(self.graphs[epoch])
        if loop.gate is not None:  # its sparse structure and policy jacobian are the graph's
            loop.gate._structure = None
        self.epoch = epoch

    def event(self, loop) -> Event:
        """The failure event: one-shot at every failure time (changes the rates)."""

        def apply(y, due=None, t=0.0):
            self.set_epoch(loop, self.epoch_at(t))
            y = self.zero_lost(loop, y)
            if getattr(loop, "channels", None) is not None:
                y = loop.layout.pack(self.cut_channels(loop, loop.layout.unpack(y)))
            return y, None

        return Event("link_failure", (), apply, changes_rates=True, at=tuple(self.times))

    def cut_channels(self, loop, parts: dict) -> dict:
        """``parts`` with the message channel of every link failed by the current epoch cut
        (:meth:`aci.channels.Channels.cut`): no message crosses a failed link again. Idempotent,
        so the event and the initial state (a failure at ``t = 0``, where no event runs) share it."""
        for f in self.failures:
            if f.sender > 0 and self.epoch_at(f.time) <= self.epoch:  # the leader's link sends none
                parts = loop.channels.cut(parts, f.receiver - 1, f.sender - 1)
        return parts

    def zero_lost(self, loop, y: torch.Tensor) -> torch.Tensor:
        """``y`` (B, D) with the masked features' critic and actor weights, and their rows and
        columns of ``gamma``, set to zero (the loop's current mask)."""
        p = loop.layout.unpack(y)
        mask = loop.critic.mask
        p = dict(p, critic_weights=p["critic_weights"] * mask, actor_weights=p["actor_weights"] * mask)
        if "critic_gain" in p:
            p["critic_gain"] = p["critic_gain"] * mask[:, :, None] * mask[:, None, :]
        return loop.layout.pack(p)

    def by_epoch(self, loop, t: torch.Tensor, y: torch.Tensor, evaluate) -> dict:
        """``evaluate(loop, t, y)`` (a dict of (R, ...) tensors) for rows ``y`` (R, D) at times
        ``t`` (R,), each row under the epoch of its time; the loop's epoch is restored after."""
        before = self.epoch
        epochs = torch.tensor([self.epoch_at(v) for v in t.tolist()])
        pieces, order = [], []
        try:
            for e in sorted(set(epochs.tolist())):
                rows = (epochs == e).nonzero()[:, 0].to(y.device)
                self.set_epoch(loop, e)
                pieces.append(evaluate(loop, t[rows.to(t.device)], y[rows]))
                order.append(rows)
        finally:
            self.set_epoch(loop, before)
        rows = torch.cat(order)
        inverse = torch.empty_like(rows)
        inverse[rows] = torch.arange(len(rows), device=rows.device)
        return {k: torch.cat([pc[k] for pc in pieces])[inverse] for k in pieces[0]}



def failures_summary(raw) -> list[dict]:
    """The config's ``network.failures`` as plain data sorted by time, ``[{time, receiver,
    sender}]`` (agents from 1, sender 0 the leader): ``summary.json``'s ``network.failures``."""
    return [{"time": f.time, "receiver": f.receiver, "sender": f.sender} for f in failures_of(raw)]


def failures_table(raw) -> str:
    """The failures as a markdown table (TensorBoard's ``network/failures`` text)."""
    rows = [f"| {f.time:g} | {f.receiver} | {f.sender}{' (the leader)' if f.sender == 0 else ''} |"
            for f in failures_of(raw)]
    return "\n".join(["| time (s) | receiver | sender |", "|---|---|---|", *rows])


def refuse_failed_links(cfg, error: type[Exception], who: str) -> None:
    """``error`` if ``cfg`` has link failures: ``who`` (the gauge, a controller) rebuilds the
    loop on the graph of ``t = 0``, where the final policies, learnt on the graph the failures
    left (their lost features masked out), are another controller."""
    if cfg.network.failures:
        failed = "; ".join(str(f) for f in failures_of(cfg.network.failures))
        raise error(f"the run has link failures ({failed}): {who} would act on the graph of t = 0, "
                    f"not the one its final policies were learnt on; write the config of the graph "
                    f"left (without those links) and use its weights there "
                    f"(experiments/faults.py --gauge does so for the five-agent network)")

