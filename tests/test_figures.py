"""The figures read at a glance: what each must show, checked on the matplotlib objects.

A synthetic trajectory of the five-agent network (no simulation) with a divergence at 0.35 s and
the probe switched off at 0.2 s; the figures are inspected, not just written.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.colors as mcolors  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import ROOT  # noqa: E402

from aci import figures  # noqa: E402
from aci.config import AgentConfig, BasisConfig, ExperimentConfig, load_config  # noqa: E402
from aci.graph import Graph  # noqa: E402
from aci.trajectory import Trajectory  # noqa: E402

FIVE = str(ROOT / "configs" / "five_agents.yaml")
PROBE_OFF, DIVERGED = 0.2, 0.35


@pytest.fixture(scope="module")
def five():
    cfg = load_config(FIVE)
    return cfg, Graph(cfg.graph.adjacency, cfg.graph.pinning)


@pytest.fixture(scope="module")
def traj(five):
    cfg, graph = five
    rng = np.random.default_rng(0)
    T, B, N, n, M = 36, 1, 5, 2, 10
    times = np.linspace(0.0, DIVERGED, T)
    growth = np.exp(20 * times)[:, None, None, None]
    x = rng.normal(size=(T, B, N, n)) * growth
    n_basis = [6, 3, 10, 10, 10]
    weights = rng.normal(size=(T, B, N, M))
    for i, m in enumerate(n_basis):
        weights[:, :, i, m:] = 0
    scalar = lambda: np.abs(rng.normal(size=(T, B, N)))  # noqa: E731
    identifier = scalar()
    identifier[0] = 0.0  # xhat(0) = x(0)
    return Trajectory(times=times, x=x, error=x * 0.5, policy=rng.normal(size=(T, B, N, 1)),
                      applied_input=rng.normal(size=(T, B, N, 1)), critic_weights=weights,
                      actor_weights=weights, critic_gain_trace=scalar(), bellman_error=scalar(),
                      identifier_error=identifier, cost=scalar(), n_basis=n_basis)


@pytest.fixture(scope="module")
def figs(traj, five):
    cfg, graph = five
    options = figures.figure_options(cfg, graph)
    options["probe_off"] = PROBE_OFF
    made = figures.make_figures(traj, graph, diverged_at=np.array([DIVERGED]), **options)
    yield made
    for fig in made.values():
        plt.close(fig)


def vertical_lines(ax):
    return {round(line.get_xdata()[0], 9) for line in ax.get_lines()
            if len(set(line.get_xdata())) == 1 and len(line.get_xdata()) == 2}


def test_every_figure_and_its_name(figs):
    assert set(figs) == {"topology", "states", "consensus", "controls", "learning_errors",
                         "value_weights"}


@pytest.mark.parametrize("name", ["states", "consensus", "controls", "learning_errors",
                                  "value_weights"])
def test_probe_switch_off_and_divergence_are_marked_on_every_time_axis(figs, name):
    for ax in figs[name].axes:
        if ax.get_visible() and ax.axison:
            assert {PROBE_OFF, DIVERGED} <= vertical_lines(ax), (name, ax.get_title())


def test_states_end_in_a_log_panel_of_the_state_norms(figs, traj):
    ax = figs["states"].axes[-1]
    assert ax.get_yscale() == "log"
    norms = np.linalg.norm(traj.x[:, 0], axis=-1)
    curves = [line.get_ydata() for line in ax.get_lines() if len(line.get_ydata()) == len(norms)]
    assert len(curves) == 5
    for i, y in enumerate(curves):
        np.testing.assert_allclose(y, np.maximum(norms[:, i], figures.FLOOR))
    # the run grows 1000-fold: the linear panels above switch to a symmetric log scale
    assert all(a.get_yscale() == "symlog" for a in figs["states"].axes[:-1])


def test_one_consensus_panel_of_error_norms_on_a_log_scale(figs, traj):
    (ax,) = figs["consensus"].axes
    assert ax.get_yscale() == "log"
    norms = np.linalg.norm(traj.error[:, 0], axis=-1)
    curves = [line.get_ydata() for line in ax.get_lines() if len(line.get_ydata()) == len(norms)]
    for i in range(5):
        np.testing.assert_allclose(curves[i], np.maximum(norms[:, i], figures.FLOOR))


def test_bellman_and_identifier_errors_per_agent(figs, traj):
    top, bottom = figs["learning_errors"].axes
    assert top.get_yscale() == bottom.get_yscale() == "log"
    for ax, values in ((top, np.abs(traj.bellman_error[:, 0])), (bottom, traj.identifier_error[:, 0])):
        curves = [ln.get_ydata() for ln in ax.get_lines() if len(ln.get_ydata()) == len(values)]
        assert len(curves) == 5
        for i in range(5):
            np.testing.assert_allclose(curves[i], np.maximum(values[:, i], figures.FLOOR))
    # the exact zero at t = 0 does not stretch the axis down to the floor
    assert bottom.get_ylim()[0] > 1e-6


def test_weight_legends_name_the_monomials_and_colours_do_not_repeat(figs):
    axes = [ax for ax in figs["value_weights"].axes if ax.axison]
    assert len(axes) == 5
    labels = [[t.get_text() for t in ax.get_legend().get_texts()] for ax in axes]
    # the paper's table (docs/method.md#five-agent-network)
    assert labels[0] == ["$e_{11}^2$", "$e_{12}^2$", r"$e_{11}\,e_{12}$", "$e_{31}^2$",
                         "$e_{32}^2$", r"$e_{31}\,e_{32}$"]
    assert labels[1] == ["$e_{21}^2$", "$e_{22}^2$", r"$e_{21}\,e_{22}$"]
    assert labels[2][6:] == [r"$e_{11}\,e_{31}$", r"$e_{12}\,e_{32}$", r"$e_{11}\,e_{32}$",
                             r"$e_{12}\,e_{31}$"]
    for ax in axes:
        colors = [mcolors.to_hex(line.get_color()) for line in ax.get_lines()
                  if len(set(line.get_xdata())) > 1]
        assert len(colors) == len(set(colors)), ax.get_title()


def test_palette_does_not_repeat_for_large_bases():
    for n in (3, 10, 11, 20, 21, 65):
        colors = [mcolors.to_hex(c) for c in figures._palette(n)]
        assert len(set(colors)) == n, n


def test_legends_sit_outside_the_curves(figs):
    for name in ("states", "learning_errors", "value_weights"):
        fig = figs[name]
        fig.canvas.draw()
        for ax in fig.axes:
            legend = ax.get_legend()
            if legend is None:
                continue
            box, frame = legend.get_window_extent(), ax.get_window_extent()
            assert box.x0 >= frame.x1 - 1, name  # right of the axes


def test_polynomial_and_mlp_feature_names():
    # feature_names reads only the bases and x0: unvalidated dataclasses suffice.
    graph = Graph([[0.0]], [1.0])

    def one_agent(**basis):
        agent = AgentConfig(x0=[3.0, -1.0], basis=BasisConfig(**basis))
        return ExperimentConfig(agents=(agent,))

    names = figures.feature_names(one_agent(kind="polynomial", degree=3), graph)
    assert names[0][:3] == ["$e_{11}^2$", "$e_{12}^2$", r"$e_{11}\,e_{12}$"]
    assert names[0][3:7] == ["$e_{11}^3$", r"$e_{11}^2\,e_{12}$", r"$e_{11}\,e_{12}^2$",
                             "$e_{12}^3$"]
    assert figures.feature_names(one_agent(kind="mlp", hidden=[4]), graph) == [None]
    assert figures._weight_labels([None], 0, 2) == ["$\\sigma_{1}$", "$\\sigma_{2}$"]


def test_topology_leader_colour_weights_and_labels(five):
    cfg, _ = five
    A = np.array(cfg.graph.adjacency, dtype=float)
    A[2, 0] = 2.5  # agent 3 hears agent 1 with weight 2.5
    graph = Graph(A, [1.0, 0.5, 0, 0, 0])
    x0 = np.array([a.x0 for a in cfg.agents])
    fig = figures.plot_topology(graph, x0)
    ax = fig.axes[0]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    # Weights are written only where they are not 1: the edge 1 -> 3 and agent 2's pinning.
    weights = sorted(t.get_text() for t in ax.texts if t.get_bbox_patch() is not None)
    assert weights == ["0.5", "2.5"]
    nodes = ax.collections  # one scatter per node: the leader, then agents 1..5
    leader = mcolors.to_hex(nodes[0].get_facecolor()[0])
    agents = {mcolors.to_hex(c.get_facecolor()[0]) for c in nodes[1:]}
    assert leader == "#000000" and leader not in agents and len(agents) == 5
    # No x_i(0) label overlaps a node: each label's box stays clear of every node's disc.
    centres = [ax.transData.transform(c.get_offsets()[0]) for c in nodes]
    radius = np.sqrt(nodes[0].get_sizes()[0]) / 2 * fig.dpi / 72
    labels = [t for t in ax.texts if "(0)" in t.get_text()]
    assert len(labels) == 5
    for t in labels:
        box = t.get_window_extent(renderer)
        for c in centres:
            nearest = np.clip(c, [box.x0, box.y0], [box.x1, box.y1])
            assert np.linalg.norm(c - nearest) > radius, t.get_text()
    plt.close(fig)


def test_twenty_one_weights_are_grouped_by_basis_block():
    """Agent 4 of the six-agent network has 21 weights: one colour per basis block (its own
    states, agent 1's, agent 3's and their three cross blocks), one line style per weight within
    a block, the legend in block order."""
    cfg = load_config(str(ROOT / "configs" / "six_agents.yaml"))
    graph = Graph(cfg.graph.adjacency, cfg.graph.pinning)
    options = figures.figure_options(cfg, graph)
    n_basis = [len(names) for names in options["feature_names"]]
    assert n_basis[3] == 21
    T, M = 12, max(n_basis)
    rng = np.random.default_rng(1)
    weights = rng.normal(size=(T, 1, 6, M))
    for i, m in enumerate(n_basis):
        weights[:, :, i, m:] = 0
    zeros = np.zeros((T, 1, 6))
    traj = Trajectory(times=np.linspace(0, 1, T), x=rng.normal(size=(T, 1, 6, 2)),
                      error=rng.normal(size=(T, 1, 6, 2)), policy=zeros[..., None],
                      applied_input=zeros[..., None], critic_weights=weights, actor_weights=weights,
                      critic_gain_trace=zeros, bellman_error=zeros, identifier_error=zeros,
                      cost=zeros, n_basis=n_basis)
    fig = figures.plot_weights(traj, feature_names=options["feature_names"],
                               feature_blocks=options["feature_blocks"])
    ax = [a for a in fig.axes if a.axison][3]
    blocks = options["feature_blocks"][3]
    assert len(set(blocks)) == 6
    lines = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == T]
    assert len(lines) == 21
    colours = [mcolors.to_hex(ln.get_color()) for ln in lines]
    assert len(set(colours)) == 6
    assert len({(c, str(ln.get_linestyle())) for c, ln in zip(colours, lines, strict=True)}) == 21
    # a block's weights are consecutive in the legend and share its colour
    names = [t.get_text() for t in ax.get_legend().get_texts()]
    by_name = dict(zip(options["feature_names"][3], blocks, strict=True))
    legend_blocks = [by_name[n] for n in names]
    assert legend_blocks == sorted(legend_blocks, key=list(dict.fromkeys(blocks)).index)
    assert ax.get_legend().get_title().get_text() == "feature (colour: block)"
    # each line is its weight's curve
    for ln, name in zip(lines, names, strict=True):
        k = options["feature_names"][3].index(name)
        np.testing.assert_array_equal(ln.get_ydata(), weights[:, 0, 3, k])
    # up to 10 weights: one colour each, as before
    assert len({mcolors.to_hex(ln.get_color()) for ln in fig.axes[1].get_lines()
                if len(ln.get_xdata()) == T}) == n_basis[1]
    plt.close(fig)
