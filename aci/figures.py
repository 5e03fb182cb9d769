"""Figures of a run (matplotlib, Agg): states, controls, value-function weights, topology."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .trajectory import atomic_write, consensus_mask  # noqa: E402


def _agent_colors(n):
    return plt.get_cmap("tab10")(np.arange(n) % 10)


def plot_states(traj, scenario=0):
    T, B, N, n = traj.x.shape
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.4 * n), sharex=True, squeeze=False)
    colors = _agent_colors(N)
    for k in range(n):
        ax = axes[k, 0]
        for i in range(N):
            ax.plot(traj.times, traj.x[:, scenario, i, k], color=colors[i], label=f"agent {i + 1}")
        ax.set_ylabel(f"$x_{{i{k + 1}}}$ (state units)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(ncol=min(N, 5), fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time t (s)")
    axes[0, 0].set_title("State trajectories" + (f" (scenario {scenario} of {B})" if B > 1 else ""))
    fig.tight_layout()
    return fig


def plot_controls(traj, scenario=0):
    T, B, N, m = traj.policy.shape
    fig, ax = plt.subplots(figsize=(7, 3))
    colors = _agent_colors(N)
    for i in range(N):
        for j in range(m):
            ax.plot(traj.times, traj.policy[:, scenario, i, j], color=colors[i],
                    label=f"agent {i + 1}" if j == 0 else None)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("policy $u_i$ (input units, no probe)")
    ax.set_title("Control trajectories")
    ax.legend(ncol=min(N, 5), fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def _agent_grid(N):
    """A figure with one axes per agent, two columns; the unused cells are switched off."""
    cols = min(N, 2) if N > 1 else 1
    rows = int(np.ceil(N / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 2.8 * rows), squeeze=False)
    for j in range(N, rows * cols):
        axes[j // cols, j % cols].axis("off")
    return fig, [axes[i // cols, i % cols] for i in range(N)]


def plot_weights(traj, scenario=0):
    N = len(traj.n_basis)
    fig, agent_axes = _agent_grid(N)
    for i, ax in enumerate(agent_axes):
        w = traj.critic_weights_of(i, scenario)
        for k in range(w.shape[1]):
            ax.plot(traj.times, w[:, k], label=f"$W_{{c,{k + 1}}}$")
        ax.set_title(f"agent {i + 1}: value-function weights")
        ax.set_xlabel("time t (s)")
        ax.set_ylabel("$\\hat W_c$ (dimensionless)")
        ax.legend(fontsize=7, ncol=2)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_topology(graph, x0):
    """Communication topology with each agent's initial condition (the paper's Figure 1)."""
    N = graph.n_agents
    angles = np.pi / 2 - 2 * np.pi * np.arange(N) / max(N, 1)
    pos = np.c_[np.cos(angles), np.sin(angles)]
    leader = np.array([0.0, 0.0])
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    colors = _agent_colors(N)

    def arrow(a, b, w, color="0.3"):
        ax.annotate("", xy=b + 0.14 * (a - b) / np.linalg.norm(a - b), xytext=a,
                    arrowprops=dict(arrowstyle="-|>", color=color, lw=1.2,
                                    shrinkA=12, connectionstyle="arc3,rad=0.12"))
        mid = (a + b) / 2
        ax.text(*mid, f"{w:g}", fontsize=7, color=color)

    for i in range(N):
        for j in graph.in_neighbours(i):
            arrow(pos[j], pos[i], graph.adjacency[i, j])
        if graph.pinning[i] > 0:
            arrow(leader, pos[i], graph.pinning[i], color="tab:red")
    ax.scatter(*leader, s=500, color="tab:red", zorder=3)
    ax.text(*leader, "0", ha="center", va="center", color="w", fontweight="bold")
    for i in range(N):
        ax.scatter(*pos[i], s=500, color=colors[i], zorder=3)
        ax.text(*pos[i], f"{i + 1}", ha="center", va="center", color="w", fontweight="bold")
        ax.text(pos[i, 0] * 1.28, pos[i, 1] * 1.28,
                f"$x_{{{i + 1}}}(0)$=[{', '.join(f'{v:g}' for v in x0[i])}]",
                ha="center", va="center", fontsize=8)
    ax.set_xlim(-1.6, 1.6)
    ax.set_ylim(-1.6, 1.6)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title("Communication topology (edge j→i: i hears j; red: leader 0)")
    fig.tight_layout()
    return fig


def plot_scenario_outcomes(traj, diverged_at, tolerance):
    """Final ``||x_i||`` of every scenario per agent (log scale), diverged ones marked."""
    T, B, N, n = traj.x.shape
    diverged_at = np.asarray(diverged_at, dtype=float)
    diverged = np.isfinite(diverged_at)
    norms = np.linalg.norm(traj.x[-1], axis=-1)  # (B, N)
    consensus = consensus_mask(traj, diverged_at, tolerance)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * N + 2), 3.6))
    colors = _agent_colors(N)
    jitter = np.random.default_rng(0).uniform(-0.18, 0.18, size=B)  # fixed: same figure each time
    floor = 1e-16  # an exact zero would vanish from a log axis
    for i in range(N):
        y = np.maximum(norms[:, i], floor)
        ax.scatter(i + 1 + jitter[~diverged], y[~diverged], s=14, color=colors[i], alpha=0.7)
        if diverged.any():
            ax.scatter(i + 1 + jitter[diverged], y[diverged], s=22, marker="x", color="k",
                       label="diverged (last good state)" if i == 0 else None)
    ax.axhline(tolerance, color="tab:red", ls="--", lw=1, label=f"consensus tolerance {tolerance:g}")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(1, N + 1), [f"agent {i + 1}" for i in range(N)])
    ax.set_ylabel("final $\\|x_i(T)\\|$ (state units)")
    ax.set_xlim(0.5, N + 0.5)
    ax.set_title(f"{B} scenarios at T = {traj.times[-1]:g} s\nconsensus in {consensus.sum()}/{B}, "
                 f"diverged {diverged.sum()}/{B}", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3, which="both", axis="y")
    fig.tight_layout()
    return fig


def plot_scenario_weights(traj, diverged_at):
    """Each agent's critic weights over time: mean and min-max band over the scenarios that did
    not diverge."""
    N = len(traj.n_basis)
    kept = ~np.isfinite(np.asarray(diverged_at, dtype=float))
    fig, agent_axes = _agent_grid(N)
    for i, ax in enumerate(agent_axes):
        if kept.any():
            w = traj.critic_weights[:, kept, i, : traj.n_basis[i]]  # (T, B_kept, M_i)
            colors = plt.get_cmap("tab10")(np.arange(w.shape[2]) % 10)
            for k in range(w.shape[2]):
                ax.plot(traj.times, w[:, :, k].mean(1), color=colors[k], label=f"$W_{{c,{k + 1}}}$")
                ax.fill_between(traj.times, w[:, :, k].min(1), w[:, :, k].max(1), color=colors[k],
                                alpha=0.2, lw=0)
            ax.legend(fontsize=7, ncol=2)
        else:
            ax.text(0.5, 0.5, "every scenario diverged", ha="center", transform=ax.transAxes)
        ax.set_title(f"agent {i + 1}: value-function weights over {int(kept.sum())} scenarios")
        ax.set_xlabel("time t (s)")
        ax.set_ylabel("$\\hat W_c$: mean, min-max band")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def make_figures(traj, graph, scenario: int = 0, *, diverged_at=None,
                 tolerance: float = 0.01) -> dict:
    """The run's figures, ``{name: Figure}`` (the caller closes them).

    A batch (B > 1) adds ``scenario_outcomes`` and ``scenario_weights``, statistics across its
    scenarios; ``diverged_at`` (B,) (NaN: never diverged) tells which to leave out of them.
    """
    figs = {"topology": plot_topology(graph, traj.x[0, scenario]),
            "states": plot_states(traj, scenario),
            "controls": plot_controls(traj, scenario),
            "value_weights": plot_weights(traj, scenario)}
    B = traj.x.shape[1]
    if B > 1:
        diverged_at = np.full(B, np.nan) if diverged_at is None else diverged_at
        figs["scenario_outcomes"] = plot_scenario_outcomes(traj, diverged_at, tolerance)
        figs["scenario_weights"] = plot_scenario_weights(traj, diverged_at)
    return figs


def write_figures(figs: dict, out_dir: Path, *, close: bool = True) -> list[Path]:
    """Write ``{name: Figure}`` as ``<name>.png`` (atomically); returns their paths."""
    out_dir = Path(out_dir)
    paths = []
    for name, fig in figs.items():
        path = out_dir / f"{name}.png"
        atomic_write(path, lambda f, fig=fig: fig.savefig(f, dpi=120, format="png"), binary=True)
        if close:
            plt.close(fig)
        paths.append(path)
    return paths


def save_figures(traj, graph, out_dir: Path, scenario: int = 0, **batch) -> list[Path]:
    """Write the run's PNG figures; returns their paths (``batch``: see :func:`make_figures`)."""
    return write_figures(make_figures(traj, graph, scenario, **batch), out_dir)
