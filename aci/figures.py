"""Figures of a run (matplotlib, Agg), every one from ``trajectory.npz`` and the config.

=========================== ==============================================================
``topology.png``            the graph with each agent's ``x_i(0)`` (the paper's missing Figure 1)
``states.png``              each state component per agent, and ``||x_i||`` on a log scale
``consensus.png``           ``||e_i||``, the local consensus error, on a log scale
``controls.png``            the policy ``u_i`` (without the probe)
``learning_errors.png``     ``|delta_i|`` (Bellman error) and ``||x_i - xhat_i||`` (identifier)
``value_weights.png``       each agent's critic weights, one panel per agent, named by monomial
                            (over 10 weights: one colour per basis block)
``scenario_outcomes.png``   a batch: every scenario's final ``||x_i||`` per agent
``scenario_weights.png``    a batch: each weight's mean and min-max band over the scenarios
=========================== ==============================================================

Every time axis marks where the probe is switched off (grey dotted line) and, for a run that
diverged, the time of the divergence (black dash-dotted line); the curves then end at the last
good record, the state and control panels switch to a symmetric log scale, and the log-scale
panels show how the run got there. Agents keep one colour
(``tab10``) in every figure; the leader is black, a colour no agent has.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .trajectory import atomic_write, consensus_mask  # noqa: E402

LEADER_COLOR = "black"
PROBE_STYLE = dict(color="0.45", ls=":", lw=1.2)
DIVERGENCE_STYLE = dict(color="black", ls="-.", lw=1.2)
FLOOR = 1e-16
"""Values below this are drawn at it on log axes (an exact zero would vanish)."""
DPI = 110
"""Pixels per inch of the PNG files, and of every figure from its start: ``tight_layout`` and
``bbox_inches="tight"`` then measure the text (mathtext for most labels and log ticks) at the
resolution it is drawn at, once, instead of again at another (0.3-0.4 s less for the main job's
six figures)."""


def _agent_colors(n):
    # tab10 has no black, the leader's colour; beyond 10 agents the colours come from a
    # continuous map, so that no two agents share one.
    if n <= 10:
        return plt.get_cmap("tab10")(np.arange(n))
    return plt.get_cmap("turbo")(np.linspace(0.05, 0.95, n))


def _palette(n):
    """``n`` colours that do not repeat: tab10, tab20, then a continuous map."""
    if n <= 10:
        return plt.get_cmap("tab10")(np.arange(n))
    if n <= 20:
        return plt.get_cmap("tab20")(np.arange(n))
    return plt.get_cmap("turbo")(np.linspace(0.02, 0.98, n))


# ---------------------------------------------------------------------------- names of features
def _error_symbol(agent: int, component: int, wide: bool) -> str:
    """``e_{kj}``: component ``j`` of agent ``k``'s error (1-based), mathtext."""
    return f"e_{{{agent},{component}}}" if wide else f"e_{{{agent}{component}}}"


def _monomial(indices, hood, n_states, wide) -> str:
    """Mathtext of the monomial ``prod E[p]`` over ``indices`` into the flattened ``E_i``."""
    powers: dict[int, int] = {}
    for p in indices:
        powers[p] = powers.get(p, 0) + 1
    parts = []
    for p, k in powers.items():
        s = _error_symbol(hood[p // n_states] + 1, p % n_states + 1, wide)
        parts.append(s + (f"^{k}" if k > 1 else ""))
    return "$" + r"\,".join(parts) + "$"


def feature_names(cfg, graph) -> list[list[str]]:
    """Per agent, a name for each critic feature: the monomial for ``quadratic`` and
    ``polynomial`` bases (``e_kj`` is component ``j`` of agent ``k``'s error), ``sigma_m`` for
    the others (an ``mlp`` or a user class has no shorter name)."""
    n = len(cfg.agents[0].x0)
    wide = graph.n_agents >= 10 or n >= 10
    names = []
    for i, agent in enumerate(cfg.agents):
        hood, tuples = graph.support(i), _monomial_tuples(agent.basis, len(graph.support(i)), n)
        names.append(None if tuples is None else [_monomial(t, hood, n, wide) for t in tuples])
    return names


def _monomial_tuples(b, n_blocks: int, n: int) -> list[tuple[int, ...]] | None:
    """The monomials of a ``quadratic`` or ``polynomial`` basis config, in feature order (index
    tuples into ``E``); ``None`` for any other kind."""
    from .basis import PolynomialBasis, QuadraticBasis

    if b.kind == "quadratic":
        return QuadraticBasis.monomials(n_blocks, n, b.cross_terms)
    if b.kind == "polynomial":
        by_degree = PolynomialBasis.monomials(n_blocks, n, b.degree, b.cross_terms)
        return [t for k in sorted(by_degree) for t in by_degree[k]]
    return None


def feature_blocks(cfg, graph) -> list[list[str] | None]:
    """Per agent, the basis block of each critic feature: the agents whose errors its monomial
    multiplies (``"4"``: agent 4's own; ``"3·4"``: a cross term of agents 3 and 4), for
    ``quadratic`` and ``polynomial`` bases; ``None`` for the others. :func:`plot_weights` gives
    a block one colour when an agent has more weights than ``tab10`` has colours."""
    n = len(cfg.agents[0].x0)
    blocks = []
    for i, agent in enumerate(cfg.agents):
        hood, tuples = graph.support(i), _monomial_tuples(agent.basis, len(graph.support(i)), n)
        blocks.append(None if tuples is None else
                      ["·".join(str(a) for a in sorted({int(hood[p // n]) + 1 for p in t})) for t in tuples])
    return blocks


def figure_options(cfg, graph) -> dict:
    """The keyword arguments of :func:`make_figures` that come from the config."""
    amplitude = np.atleast_1d(np.asarray(cfg.probe.amplitude, dtype=float))
    probe_off = cfg.probe.off_after if (amplitude != 0).any() else None
    return {"probe_off": probe_off, "feature_names": feature_names(cfg, graph),
            "feature_blocks": feature_blocks(cfg, graph),
            "tolerance": cfg.scenarios.consensus_tolerance}


# ---------------------------------------------------------------------------- time axes
def _mark_events(ax, times, probe_off, diverged_at, *, label=False):
    """The probe's switch-off and the divergence as vertical lines (within the time range)."""
    if probe_off is not None and times[0] <= probe_off <= times[-1]:
        ax.axvline(probe_off, **PROBE_STYLE, label=f"probe off ({probe_off:g} s)" if label else None)
    if diverged_at is not None and math.isfinite(diverged_at):
        ax.axvline(diverged_at, **DIVERGENCE_STYLE,
                   label=f"diverged (t = {diverged_at:.3g} s)" if label else None)


def _scale_for(ax, values, diverged_at=None):
    """A symmetric log scale where a divergence would flatten everything else on a linear
    axis: the run diverged, or its largest value is beyond 50 times the 90th percentile of the
    magnitudes (a burst)."""
    a = np.abs(values[np.isfinite(values)])
    if a.size and (diverged_at is not None or a.max() > 50 * max(np.percentile(a, 90), 1e-12)):
        # linear within the typical magnitude (at least 1: state and input units), log beyond
        ax.set_yscale("symlog", linthresh=max(np.percentile(a, 50), 1.0))
        return True
    return False


def _log_limits(ax, values):
    """A log axis from just below the data's 0.5th percentile: isolated exact zeros (e.g. the
    identifier's error at t = 0) would otherwise stretch it down to ``FLOOR``."""
    v = values[np.isfinite(values) & (values > 0)]
    if v.size:
        ax.set_ylim(bottom=max(FLOOR, 0.3 * np.percentile(v, 0.5)))


def _legend_outside(ax, fig=None, **kwargs):
    """A legend to the right of the axes, away from the curves."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
                  borderaxespad=0.0, **kwargs)


def _title_suffix(B, scenario):
    return f" (scenario {scenario} of {B})" if B > 1 else ""


def _divergence_of(diverged_at, scenario):
    if diverged_at is None:
        return None
    value = float(np.asarray(diverged_at, dtype=float)[scenario])
    return value if math.isfinite(value) else None


# ---------------------------------------------------------------------------- the figures
def plot_states(traj, scenario=0, *, probe_off=None, diverged_at=None):
    """Each state component per agent (linear; symmetric-log when a divergence would flatten
    the rest), then ``||x_i||`` on a log scale."""
    T, B, N, n = traj.x.shape
    fig, axes = plt.subplots(n + 1, 1, figsize=(8, 2.3 * (n + 1)), sharex=True, squeeze=False,
                             dpi=DPI)
    colors = _agent_colors(N)
    t = traj.times
    for k in range(n):
        ax = axes[k, 0]
        for i in range(N):
            ax.plot(t, traj.x[:, scenario, i, k], color=colors[i], lw=1.2,
                    label=f"agent {traj.recorded[i] + 1}")
        symlog = _scale_for(ax, traj.x[:, scenario, :, k], diverged_at)
        ax.set_ylabel(f"$x_{{i{k + 1}}}$" + (" (symlog)" if symlog else ""))
        ax.grid(alpha=0.3)
        _mark_events(ax, t, probe_off, diverged_at, label=k == 0)
    ax = axes[n, 0]
    norms = np.linalg.norm(traj.x[:, scenario], axis=-1)
    for i in range(N):
        ax.semilogy(t, np.maximum(norms[:, i], FLOOR), color=colors[i], lw=1.2)
    _log_limits(ax, norms)
    ax.set_ylabel(r"$\|x_i\|$ (log)")
    ax.grid(alpha=0.3, which="major")
    _mark_events(ax, t, probe_off, diverged_at)
    axes[-1, 0].set_xlabel("time t (s)")
    axes[0, 0].set_title("States (the leader is at the origin)" + _title_suffix(B, scenario))
    _legend_outside(axes[0, 0])
    fig.tight_layout()
    return fig


def plot_consensus(traj, scenario=0, *, probe_off=None, diverged_at=None, tolerance=None):
    """``||e_i||`` on a log scale: consensus is every ``e_i -> 0`` (the paper's argument)."""
    T, B, N, n = traj.error.shape
    fig, ax = plt.subplots(figsize=(8, 3.4), dpi=DPI)
    colors = _agent_colors(N)
    norms = np.linalg.norm(traj.error[:, scenario], axis=-1)
    for i in range(N):
        ax.semilogy(traj.times, np.maximum(norms[:, i], FLOOR), color=colors[i], lw=1.2,
                    label=f"agent {traj.recorded[i] + 1}")
    _log_limits(ax, norms)
    if tolerance is not None:
        ax.axhline(tolerance, color="0.6", ls="--", lw=1, label=f"tolerance {tolerance:g}")
        ax.set_ylim(bottom=min(ax.get_ylim()[0], tolerance / 3))
    _mark_events(ax, traj.times, probe_off, diverged_at, label=True)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel(r"$\|e_i\|$ (log)")
    ax.set_title(r"Local consensus error $e_i = \sum_j a_{ij}(x_i - x_j) + a_{i0} x_i$"
                 + _title_suffix(B, scenario), fontsize=10)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    fig.tight_layout()
    return fig


def plot_controls(traj, scenario=0, *, probe_off=None, diverged_at=None):
    """The policy ``u_i`` without the probe."""
    T, B, N, m = traj.policy.shape
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=DPI)
    colors = _agent_colors(N)
    styles = ["-", "--", ":", "-."]
    for i in range(N):
        for j in range(m):
            label = f"agent {traj.recorded[i] + 1}" + (f", $u_{{{j + 1}}}$" if m > 1 else "")
            ax.plot(traj.times, traj.policy[:, scenario, i, j], color=colors[i],
                    ls=styles[j % len(styles)], lw=1.2, label=label)
    symlog = _scale_for(ax, traj.policy[:, scenario], diverged_at)
    _mark_events(ax, traj.times, probe_off, diverged_at, label=True)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("policy $u_i$" + (" (symlog)" if symlog else ""))
    ax.set_title("Controls (the policy, without the probe)" + _title_suffix(B, scenario))
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    fig.tight_layout()
    return fig


def plot_learning_errors(traj, scenario=0, *, probe_off=None, diverged_at=None):
    """``|delta_i|``, the critic's Bellman error, and ``||x_i - xhat_i||``, the identifier's
    error, per agent on log scales."""
    T, B, N = traj.bellman_error.shape
    has_identifier = bool(np.any(traj.identifier_error[:, scenario] != 0))
    rows = 2 if has_identifier else 1
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.9 * rows), sharex=True, squeeze=False,
                             dpi=DPI)
    colors = _agent_colors(N)
    panels = [(np.abs(traj.bellman_error[:, scenario]),
               r"$|\delta_i|$, Bellman error (log)")]
    if has_identifier:
        panels.append((traj.identifier_error[:, scenario],
                       r"$\|x_i - \hat x_i\|$, identifier (log)"))
    for r, (values, label) in enumerate(panels):
        ax = axes[r, 0]
        for i in range(N):
            ax.semilogy(traj.times, np.maximum(values[:, i], FLOOR), color=colors[i], lw=1.0,
                        label=f"agent {traj.recorded[i] + 1}")
        _log_limits(ax, values)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
        _mark_events(ax, traj.times, probe_off, diverged_at, label=r == 0)
    axes[-1, 0].set_xlabel("time t (s)")
    axes[0, 0].set_title("What the critic and the identifier get wrong"
                         + _title_suffix(B, scenario))
    _legend_outside(axes[0, 0])
    fig.tight_layout()
    return fig


def _agent_grid(N, *, width=6.4, height=2.8):
    """A figure with one axes per agent, two columns; the unused cells are switched off."""
    cols = min(N, 2) if N > 1 else 1
    rows = int(np.ceil(N / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False,
                             dpi=DPI)
    for j in range(N, rows * cols):
        axes[j // cols, j % cols].axis("off")
    return fig, [axes[i // cols, i % cols] for i in range(N)]


def _weight_labels(names, i, M):
    if names is not None and names[i] is not None and len(names[i]) == M:
        return names[i]
    return [f"$\\sigma_{{{k + 1}}}$" for k in range(M)]


BLOCK_LINESTYLES = ["-", "--", ":", "-.", (0, (6, 1.5, 1, 1.5, 1, 1.5)), (0, (8, 2.5)),
                    (0, (1, 2.5)), (0, (3, 1, 1, 1))]
"""Within a basis block (one colour), the line style tells its weights apart."""


def _weight_styles(blocks, i, M) -> list[dict] | None:
    """Per weight of agent ``i``, colour and line style by basis block (:func:`feature_blocks`),
    when the agent has more weights than ``tab10`` has colours; ``None``: one colour each."""
    if M <= 10 or blocks is None or blocks[i] is None or len(blocks[i]) != M:
        return None
    order = list(dict.fromkeys(blocks[i]))
    colors, seen = _palette(len(order)), {}
    styles = []
    for block in blocks[i]:
        member = seen[block] = seen.get(block, -1) + 1
        styles.append({"color": colors[order.index(block)],
                       "ls": BLOCK_LINESTYLES[member % len(BLOCK_LINESTYLES)],
                       "lw": 1.1 + 0.6 * (member // len(BLOCK_LINESTYLES))})
    return styles


def plot_weights(traj, scenario=0, *, feature_names=None, feature_blocks=None, probe_off=None,
                 diverged_at=None):
    """Each agent's critic weights ``Wc_i``; a weight's legend names its feature (monomial).

    An agent with more than 10 weights (agent 4 of the five-agent network has 21) has them
    grouped by basis block (``feature_blocks``, :func:`feature_blocks`): one colour per block,
    one line style per weight within it, the legend in block order."""
    fig, agent_axes = _agent_grid(len(traj.recorded), width=6.8)
    for i, ax in zip(traj.recorded, agent_axes, strict=True):
        w = traj.critic_weights_of(i, scenario)
        M = w.shape[1]
        colors, labels = _palette(M), _weight_labels(feature_names, i, M)
        styles = _weight_styles(feature_blocks, i, M)
        order = range(M) if styles is None else sorted(range(M), key=lambda k: (
            list(dict.fromkeys(feature_blocks[i])).index(feature_blocks[i][k]), k))
        for k in order:
            style = {"color": colors[k], "lw": 1.1} if styles is None else styles[k]
            ax.plot(traj.times, w[:, k], label=labels[k], **style)
        symlog = _scale_for(ax, w)  # weights: linear unless a burst; a divergence shows in the states
        _mark_events(ax, traj.times, probe_off, diverged_at)
        ax.set_title(f"agent {i + 1}: critic weights $\\hat W_{{c,{i + 1}}}$", fontsize=10)
        ax.set_xlabel("time t (s)")
        ax.set_ylabel("weight" + (" (symlog)" if symlog else ""))
        ax.grid(alpha=0.3)
        _legend_outside(ax, ncol=max(1, math.ceil(M / 12)),
                        title="feature" if styles is None else "feature (colour: block)",
                        title_fontsize=8)
    fig.tight_layout()
    return fig


def plot_topology(graph, x0):
    """Communication topology with each agent's initial condition (the paper's Figure 1).

    An arrow ``j -> i`` means agent ``i`` hears agent ``j``; its weight ``a_ij`` is written only
    where it is not 1. The leader (agent 0, black) sits in the middle.
    """
    N = graph.n_agents
    angles = np.pi / 2 - 2 * np.pi * np.arange(N) / max(N, 1)
    pos = np.c_[np.cos(angles), np.sin(angles)]
    leader = np.array([0.0, 0.0])
    fig, ax = plt.subplots(figsize=(6.2, 6.2), dpi=DPI)
    colors = _agent_colors(N)
    node_size = 700

    def arrow(a, b, w, color="0.35"):
        ax.annotate("", xy=b, xytext=a,
                    arrowprops=dict(arrowstyle="-|>", color=color, lw=1.3, mutation_scale=14,
                                    shrinkA=15, shrinkB=15, connectionstyle="arc3,rad=0.15"))
        if not math.isclose(w, 1.0):
            mid = (a + b) / 2
            normal = np.array([-(b - a)[1], (b - a)[0]])
            normal = normal / max(np.linalg.norm(normal), 1e-12)
            ax.text(*(mid - 0.12 * normal), f"{w:g}", fontsize=9, color=color, ha="center",
                    va="center", bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none"))

    for i in range(N):
        for j in graph.in_neighbours(i):
            arrow(pos[j], pos[i], graph.adjacency[i, j])
        if graph.pinning[i] > 0:
            arrow(leader, pos[i], graph.pinning[i], color=LEADER_COLOR)
    ax.scatter(*leader, s=node_size, color=LEADER_COLOR, zorder=3)
    ax.text(*leader, "0", ha="center", va="center", color="w", fontweight="bold", zorder=4)
    for i in range(N):
        ax.scatter(*pos[i], s=node_size, color=colors[i], zorder=3)
        ax.text(*pos[i], f"{i + 1}", ha="center", va="center", color="w", fontweight="bold",
                zorder=4)
        # The label sits outside the circle, anchored on its side facing the node, so that it
        # extends away from the node and the arrows.
        c, s = pos[i]
        ha = "left" if c > 0.3 else "right" if c < -0.3 else "center"
        va = "bottom" if s > 0.3 else "top" if s < -0.3 else "center"
        ax.text(1.2 * c, 1.2 * s, f"$x_{{{i + 1}}}(0) = [{', '.join(f'{v:g}' for v in x0[i])}]$",
                ha=ha, va=va, fontsize=9)
    ax.set_xlim(-1.9, 1.9)
    ax.set_ylim(-1.7, 1.7)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title("Communication topology: an arrow j → i means i hears j\n"
                 "black: the leader 0 at the origin; weights other than 1 are written",
                 fontsize=10)
    fig.tight_layout()
    return fig


def plot_scenario_outcomes(traj, diverged_at, tolerance):
    """Final ``||x_i||`` of every scenario per agent (log scale), diverged ones marked."""
    T, B, N, n = traj.x.shape
    diverged_at = np.asarray(diverged_at, dtype=float)
    diverged = np.isfinite(diverged_at)
    norms = np.linalg.norm(traj.x[-1], axis=-1)  # (B, N)
    consensus = consensus_mask(traj, diverged_at, tolerance)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * N + 3.5), 3.6), dpi=DPI)
    colors = _agent_colors(N)
    jitter = np.random.default_rng(0).uniform(-0.18, 0.18, size=B)  # fixed: same figure each time
    for i in range(N):
        y = np.maximum(norms[:, i], FLOOR)
        ax.scatter(i + 1 + jitter[~diverged], y[~diverged], s=14, color=colors[i], alpha=0.7)
        if diverged.any():
            ax.scatter(i + 1 + jitter[diverged], y[diverged], s=22, marker="x", color="k",
                       label="diverged (last good state)" if i == 0 else None)
    ax.axhline(tolerance, color="0.4", ls="--", lw=1, label=f"consensus tolerance {tolerance:g}")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(1, N + 1), [f"agent {i + 1}" for i in range(N)])
    ax.set_ylabel("final $\\|x_i(T)\\|$ (state units)")
    ax.set_xlim(0.5, N + 0.5)
    ax.set_title(f"{B} scenarios at T = {traj.times[-1]:g} s\nconsensus in {consensus.sum()}/{B}, "
                 f"diverged {diverged.sum()}/{B}", fontsize=10)
    _legend_outside(ax)
    ax.grid(alpha=0.3, which="both", axis="y")
    fig.tight_layout()
    return fig


def plot_scenario_weights(traj, diverged_at, *, feature_names=None):
    """Each agent's critic weights over time: mean and min-max band over the scenarios that did
    not diverge."""
    kept = ~np.isfinite(np.asarray(diverged_at, dtype=float))
    fig, agent_axes = _agent_grid(len(traj.recorded), width=6.8)
    for i, ax in zip(traj.recorded, agent_axes, strict=True):
        M = traj.n_basis[i]
        if kept.any():
            w = traj.critic_weights[:, kept, traj.column(i), :M]  # (T, B_kept, M_i)
            colors, labels = _palette(M), _weight_labels(feature_names, i, M)
            for k in range(M):
                ax.plot(traj.times, w[:, :, k].mean(1), color=colors[k], label=labels[k])
                ax.fill_between(traj.times, w[:, :, k].min(1), w[:, :, k].max(1), color=colors[k],
                                alpha=0.2, lw=0)
            _legend_outside(ax, ncol=max(1, math.ceil(M / 12)), title="feature", title_fontsize=8)
        else:
            ax.text(0.5, 0.5, "every scenario diverged", ha="center", transform=ax.transAxes)
        ax.set_title(f"agent {i + 1}: critic weights over {int(kept.sum())} scenarios", fontsize=10)
        ax.set_xlabel("time t (s)")
        ax.set_ylabel("mean, min-max band")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_messages(traj, graph, scenario=0, *, probe_off=None, diverged_at=None):
    """With messages (:mod:`aci.channels`): the age of the oldest value each agent holds, and
    the fraction of the messages delivered so far on each edge ``k -> i``."""
    from .channels import edge_labels

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5.8), sharex=True, dpi=DPI)
    colors = _agent_colors(traj.message_age.shape[2])
    for c in range(traj.message_age.shape[2]):
        top.plot(traj.times, traj.message_age[:, scenario, c], color=colors[c], lw=1.0,
                 label=f"agent {traj.recorded[c] + 1}")
    top.set_ylabel("age of the oldest held value (s)", fontsize=9)
    for i, slot, name in edge_labels(graph):
        if i in traj.recorded:
            c = list(traj.recorded).index(i)
            bottom.plot(traj.times, traj.delivered_fraction[:, scenario, c, slot], lw=1.0, label=name)
    bottom.set_ylabel("delivered fraction so far", fontsize=9)
    bottom.set_xlabel("time t (s)")
    for k, ax in enumerate((top, bottom)):
        ax.grid(alpha=0.3)
        _mark_events(ax, traj.times, probe_off, diverged_at, label=k == 0)
        _legend_outside(ax)
    top.set_title("Messages" + _title_suffix(traj.x.shape[1], scenario))
    fig.tight_layout()
    return fig


def make_figures(traj, graph, scenario: int = 0, *, diverged_at=None, tolerance: float = 0.01,
                 probe_off: float | None = None, feature_names=None, feature_blocks=None) -> dict:
    """The run's figures, ``{name: Figure}`` (the caller closes them).

    ``diverged_at`` (B,) (NaN: never diverged) marks a divergence of ``scenario`` and tells a
    batch which scenarios to leave out of its statistics; ``probe_off`` (s) marks the probe's
    switch-off; ``feature_names`` (per agent, a list or None) names the critic weights
    (:func:`feature_names`) and ``feature_blocks`` groups them (:func:`feature_blocks`);
    :func:`figure_options` gives all of them from a config. Messages add ``messages``
    (:func:`plot_messages`). A batch (B > 1) adds
    ``scenario_outcomes`` and ``scenario_weights``. One curve per agent: a run directory's
    figures come from :func:`aci.figures_large.run_figures`, which draws those of a large
    network as quantile bands over the agents instead.
    """
    diverged = _divergence_of(diverged_at, scenario)
    marks = {"probe_off": probe_off, "diverged_at": diverged}
    figs = {"topology": plot_topology(graph, traj.x[0, scenario]),
            "states": plot_states(traj, scenario, **marks),
            "consensus": plot_consensus(traj, scenario, tolerance=tolerance, **marks),
            "controls": plot_controls(traj, scenario, **marks),
            "learning_errors": plot_learning_errors(traj, scenario, **marks),
            "value_weights": plot_weights(traj, scenario, feature_names=feature_names,
                                          feature_blocks=feature_blocks, **marks)}
    if traj.message_age is not None:  # only with messages
        figs["messages"] = plot_messages(traj, graph, scenario, **marks)
    B = traj.x.shape[1]
    if B > 1:
        diverged_at = np.full(B, np.nan) if diverged_at is None else diverged_at
        figs["scenario_outcomes"] = plot_scenario_outcomes(traj, diverged_at, tolerance)
        figs["scenario_weights"] = plot_scenario_weights(traj, diverged_at,
                                                         feature_names=feature_names)
    return figs


def render_figures(figs: dict) -> dict[str, bytes]:
    """``{name: Figure}`` as ``{name: PNG bytes}``, each figure drawn once; closes them.

    The run directory's files and TensorBoard's images are these bytes: drawing is most of the
    figures' cost (~0.25 s a figure), and TensorBoard's ``add_figure`` would draw each again.
    """
    pngs = {}
    for name, fig in figs.items():
        buffer = io.BytesIO()
        fig.savefig(buffer, dpi=DPI, format="png", bbox_inches="tight")
        plt.close(fig)
        pngs[name] = buffer.getvalue()
    return pngs


def write_pngs(pngs: dict, out_dir: Path) -> list[Path]:
    """Write ``{name: PNG bytes}`` as ``<name>.png`` (atomically); returns their paths."""
    out_dir = Path(out_dir)
    paths = []
    for name, png in pngs.items():
        path = out_dir / f"{name}.png"
        atomic_write(path, lambda f, png=png: f.write(png), binary=True)
        paths.append(path)
    return paths


def write_figures(figs: dict, out_dir: Path) -> list[Path]:
    """Write ``{name: Figure}`` as ``<name>.png`` (atomically) and close them; returns the paths."""
    return write_pngs(render_figures(figs), out_dir)


def save_figures(traj, graph, out_dir: Path, scenario: int = 0, **options) -> list[Path]:
    """Write the run's PNG figures; returns their paths (``options``: see :func:`make_figures`)."""
    return write_figures(make_figures(traj, graph, scenario, **options), out_dir)
