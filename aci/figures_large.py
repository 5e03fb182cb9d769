"""Figures of a large network: quantile bands over the agents, and the graph's summary.

:func:`run_figures` draws these instead of :func:`aci.figures.make_figures`' curve per agent where a
run has more than :data:`aci.records.AUTO_ALL_AGENTS` agents or keeps only some in full
(docs/guide.md#recording):

=========================== ==============================================================
``topology.png``            the drawing up to :data:`DRAWING_UP_TO` agents; above, the in- and
                            out-degrees, the depths (hops from the leader) and the pinned agents
``states.png``              ``||x_i||``: median, inner and outer quantile bands over the agents,
                            and the agents kept in full as thin lines
``consensus.png``           the same of ``||e_i||``
``controls.png``            the policy of the agents kept in full
``learning_errors.png``     bands of ``|delta_i|``, ``||x_i - xhat_i||`` (where there is an
                            identifier) and the critic's weight change per record
``value_weights.png``       the critic weights of the agents kept in full
``scenario_outcomes.png``   a batch: per scenario, the spread over the agents of ``||x_i(T)||``
``scenario_weights.png``    a batch: the weights of the agents kept in full over the scenarios
=========================== ==============================================================

The bands come from the run's stored statistics (``record.statistics``), else from the full
records of every agent (:func:`aci.records.agent_statistics`), with the run's quantiles.
"""

from __future__ import annotations

import numpy as np

from .figures import (
    DPI,
    FLOOR,
    _agent_colors,
    _divergence_of,
    _legend_outside,
    _log_limits,
    _mark_events,
    _title_suffix,
    make_figures,
    mark_failures,
    plot_controls,
    plot_scenario_weights,
    plot_topology,
    plot_weights,
    plt,
    write_figures,
)
from .records import AUTO_ALL_AGENTS, agent_statistics, agent_values

DRAWING_UP_TO = 30
"""Agents up to which ``topology.png`` draws the graph; above, its degree and depth summary."""
DEFAULT_QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)

def statistics_of(traj) -> tuple[np.ndarray, dict]:
    """``(quantiles (Q,), {name: (T, B, Q)})``: stored, or computed from every agent's records."""
    if traj.statistics is not None:
        return np.asarray(traj.quantiles, dtype=float), traj.statistics
    q = np.asarray(DEFAULT_QUANTILES if traj.quantiles is None else traj.quantiles, dtype=float)
    return q, agent_statistics(agent_values(traj), q)


def _bands(ax, times, values, quantiles, color, label):
    """The median (or middle quantile) as a line, and bands between pairs of quantiles
    symmetric about it, the outer ones lighter; ``values`` (T, Q), drawn on a log axis."""
    order = np.argsort(quantiles)
    q, v = quantiles[order], np.maximum(values[:, order], FLOOR)
    mid = int(np.argmin(np.abs(q - 0.5)))
    pairs = [(k, len(q) - 1 - k) for k in range(len(q) // 2) if k < len(q) - 1 - k]
    for depth, (lo, hi) in enumerate(pairs):
        ax.fill_between(times, v[:, lo], v[:, hi], color=color, lw=0, alpha=0.12 + 0.13 * depth,
                        label=f"{label}: {100 * q[lo]:g}-{100 * q[hi]:g}% of agents")
    ax.plot(times, v[:, mid], color=color, lw=1.6, label=f"{label}: {100 * q[mid]:g}% (median)"
            if abs(q[mid] - 0.5) < 1e-12 else f"{label}: {100 * q[mid]:g}%")
    ax.set_yscale("log")


def plot_bands(traj, panels, scenario=0, *, title="", probe_off=None, diverged_at=None, tolerance=None):
    """One log-scale panel per ``(statistic, ylabel, per-agent values (T, K) or None)``: the
    statistic's quantile bands over every agent, and the agents kept in full as thin lines."""
    quantiles, stats = statistics_of(traj)
    panels = [p for p in panels if p[0] in stats]
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.9 * len(panels)), sharex=True, squeeze=False,
                             dpi=DPI)
    colors = _agent_colors(len(traj.recorded))
    for r, (name, ylabel, per_agent) in enumerate(panels):
        ax = axes[r, 0]
        _bands(ax, traj.times, stats[name][:, scenario], quantiles, "tab:blue", f"all {traj.n_agents}")
        if per_agent is not None:
            for j, agent in enumerate(traj.recorded):
                ax.plot(traj.times, np.maximum(per_agent[:, j], FLOOR), color=colors[j], lw=0.7,
                        alpha=0.8, label=f"agent {agent + 1}" if len(traj.recorded) <= 10 else None)
        _log_limits(ax, stats[name][:, scenario])
        if tolerance is not None and r == 0:
            ax.axhline(tolerance, color="0.6", ls="--", lw=1, label=f"tolerance {tolerance:g}")
        ax.set_ylabel(ylabel, fontsize=9)
        ax.grid(alpha=0.3)
        _mark_events(ax, traj.times, probe_off, diverged_at, label=r == 0)
    axes[-1, 0].set_xlabel("time t (s)")
    kept = f"; thin lines: the {len(traj.recorded)} agents kept in full" if panels[0][2] is not None else ""
    axes[0, 0].set_title(f"{title} over {traj.n_agents} agents{kept}" + _title_suffix(traj.x.shape[1], scenario),
                         fontsize=10)
    _legend_outside(axes[0, 0])
    fig.tight_layout()
    return fig


def plot_graph_summary(graph):
    """A network too large to draw: in- and out-degree histograms, the depth of every agent (hops
    from the leader along the edges, :func:`aci.random_graphs.distances_from_leader`) and how many
    are pinned."""
    from .random_graphs import distances_from_leader

    A = np.asarray(graph.adjacency) > 0
    pinning = np.asarray(graph.pinning)
    depth = distances_from_leader(graph.adjacency, pinning)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), dpi=DPI)
    for ax, values, what in ((axes[0], A.sum(axis=1), "in-degree $d_i$ (neighbours heard)"),
                             (axes[1], A.sum(axis=0), "out-degree (agents that hear it)")):
        edges = np.arange(values.max() + 2) - 0.5
        ax.hist(values, bins=edges, color="tab:blue", rwidth=0.85)
        ax.set_xlabel(what)
        ax.set_ylabel("agents")
        ax.grid(alpha=0.3, axis="y")
    finite = depth[np.isfinite(depth)].astype(int)
    ax = axes[2]
    ax.hist(finite, bins=np.arange(finite.max() + 2) + 0.5 if finite.size else 1, color="tab:green",
            rwidth=0.85)
    ax.set_xlabel("depth (hops from the leader; 1: pinned)")
    ax.set_ylabel("agents")
    ax.grid(alpha=0.3, axis="y")
    unreachable = int((~np.isfinite(depth)).sum())
    fig.suptitle(f"{graph.n_agents} agents, {int(A.sum())} edges, {int((pinning > 0).sum())} pinned, "
                 f"depth {int(finite.max()) if finite.size else 0}"
                 + (f", {unreachable} not reached from the leader" if unreachable else ""), fontsize=10)
    fig.tight_layout()
    return fig


def plot_scenario_spread(traj, diverged_at, tolerance):
    """Per scenario, ``||x_i(T)||`` over the agents: the range, the quartiles and the median."""
    norms = np.linalg.norm(traj.last("x"), axis=-1)  # (B, N)
    B = norms.shape[0]
    diverged = np.isfinite(np.asarray(diverged_at, dtype=float))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.25 * B + 3.5), 3.6), dpi=DPI)
    q = np.quantile(np.maximum(norms, FLOOR), [0, 0.25, 0.5, 0.75, 1], axis=1)
    x = np.arange(B)
    ax.vlines(x, q[0], q[4], color="0.6", lw=1, label="min-max over the agents")
    ax.vlines(x, q[1], q[3], color="tab:blue", lw=4, label="quartiles")
    ax.scatter(x, q[2], color="k", s=10, zorder=3, label="median")
    if diverged.any():
        ax.scatter(x[diverged], q[4][diverged], marker="x", color="tab:red", label="diverged (last good)")
    ax.axhline(tolerance, color="0.4", ls="--", lw=1, label=f"consensus tolerance {tolerance:g}")
    ax.set_yscale("log")
    ax.set_xlabel("scenario")
    ax.set_ylabel(r"final $\|x_i(T)\|$")
    ax.set_title(f"{B} scenarios of {traj.n_agents} agents at T = {traj.times[-1]:g} s", fontsize=10)
    _legend_outside(ax)
    ax.grid(alpha=0.3, which="both", axis="y")
    fig.tight_layout()
    return fig


def make_large_figures(traj, graph, scenario: int = 0, *, diverged_at=None, tolerance: float = 0.01,
                       probe_off: float | None = None, feature_names=None, feature_blocks=None,
                       failure_times=()) -> dict:
    """:func:`aci.figures.make_figures` for a large network (module docstring)."""
    diverged = _divergence_of(diverged_at, scenario)
    marks = {"probe_off": probe_off, "diverged_at": diverged}
    s = scenario
    learning = [("bellman_error", r"$|\delta_i|$, Bellman error", np.abs(traj.bellman_error[:, s])),
                ("critic_weight_change", r"$\|\Delta \hat W_{c,i}\|$ per record", None)]
    if np.any(traj.identifier_error[:, s] != 0):
        learning.insert(1, ("identifier_error", r"$\|x_i - \hat x_i\|$, identifier",
                            traj.identifier_error[:, s]))
    if traj.parameter_error is not None:
        learning.insert(1, ("parameter_error", r"$\|\hat\theta_i - \theta^*\|$", traj.parameter_error[:, s]))
    figs = {
        "topology": plot_topology(graph, traj.first("x")[s]) if graph.n_agents <= DRAWING_UP_TO
        else plot_graph_summary(graph),
        "states": plot_bands(traj, [("state_norm", r"$\|x_i\|$ (log)", np.linalg.norm(traj.x[:, s], axis=-1))],
                             s, title=r"Distance to the leader $\|x_i\|$", tolerance=tolerance, **marks),
        "consensus": plot_bands(traj, [("error_norm", r"$\|e_i\|$ (log)",
                                        np.linalg.norm(traj.error[:, s], axis=-1))],
                                s, title=r"Local consensus error $\|e_i\|$", tolerance=tolerance, **marks),
        "controls": plot_controls(traj, s, **marks),
        "learning_errors": plot_bands(traj, learning, s, title="What the critics and identifiers get wrong",
                                      **marks),
        "value_weights": plot_weights(traj, s, feature_names=feature_names, feature_blocks=feature_blocks,
                                      **marks),
    }
    mark_failures(figs, failure_times)
    B = traj.x.shape[1]
    if B > 1:
        diverged_at = np.full(B, np.nan) if diverged_at is None else diverged_at
        figs["scenario_outcomes"] = plot_scenario_spread(traj, diverged_at, tolerance)
        figs["scenario_weights"] = plot_scenario_weights(traj, diverged_at, feature_names=feature_names)
    return figs


def run_figures(traj, graph, scenario: int = 0, **options) -> dict:
    """A run's figures, ``{name: Figure}``: :func:`aci.figures.make_figures` (a curve per agent),
    or :func:`make_large_figures` for more than :data:`aci.records.AUTO_ALL_AGENTS` agents or a
    run that kept only some in full. ``options``: those of :func:`aci.figures.make_figures`."""
    if traj.agents is not None or traj.n_agents > AUTO_ALL_AGENTS:
        return make_large_figures(traj, graph, scenario, **options)
    return make_figures(traj, graph, scenario, **options)


def save_run_figures(traj, graph, out_dir, scenario: int = 0, **options) -> list:
    """Write :func:`run_figures` as PNG files into ``out_dir``; returns their paths."""
    return write_figures(run_figures(traj, graph, scenario, **options), out_dir)
