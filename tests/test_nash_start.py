"""``initial_weights: nash`` (aci/admissible.py) against Riccati answers and the Nash oracle, its
report in ``python -m aci.check``, and the gauge's shooting at the Nash gains against ``V^N(x0)``."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from aci.admissible import agent_initial_weights, nash_start
from aci.check import linearised_eigenvalues, report
from aci.config import ConfigError, from_dict
from aci.experiment import build
from aci.gauge import FrozenNetwork, Shooter, ShootingGrid
from aci.graph import Graph
from aci.nash import graphical_game, nash_equilibrium
from aci.oracle import known_answer_weights
from aci.random_graphs import has_cycle, network_dict, random_graph

# The paper's agent linearised at the origin (tests/test_nash.py): open-loop unstable (eig 3.9).
PAPER_A = [[-1.0, 1.0], [-0.5, 4.0]]
PAPER_B = [[0.0], [3.0]]
FIVE = [[0, 0, 1, 0, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0, 1, 0, 0, 0]]


def _config(adjacency, pinning, agents, *, dynamics=None, basis=None, **extra):
    return from_dict({
        "graph": {"adjacency": adjacency, "pinning": pinning},
        "dynamics": dynamics or {"kind": "paper"},
        "identifier": {"kind": "exact"},
        "probe": {"amplitude": 0.0},
        "solver": {"method": "rk4", "step_size": 0.01, "duration": 0.1, "record_every": 0.05,
                   "chunk": 0.1, "startup_duration": 0.0},
        "agent_defaults": {"basis": basis or {"kind": "quadratic", "cross_terms": True},
                           "critic": {"initial_weights": "nash"}, "actor": {"initial_weights": "nash"}},
        "agents": agents, **extra,
    })


def test_nash_start_on_a_two_level_graph_is_the_riccati_answer():
    """docs/method.md#known-answers: agents 1, 2 pinned alone, 3 hears both, 4 hears 1 with weight 2;
    the paper's (nonlinear) agent, linearised by autograd inside the start. Every agent's critic and
    actor start at known_answer_weights' Riccati answer on the plain matrices (1e-10)."""
    adjacency, pinning = [[0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0], [2, 0, 0, 0]], [1, 0.5, 0, 0]
    cfg = _config(adjacency, pinning, {
        1: {"x0": [1.0, 0.0], "Q": 1.0, "R": 1.0},
        2: {"x0": [0.0, 1.0], "Q": 2.0, "R": 2.0},
        3: {"x0": [1.0, 1.0], "Q": 1.0, "R": 1.0, "Q_neighbours": {1: 0.5, 2: 0.3}},
        4: {"x0": [-1.0, 1.0], "Q": 0.5, "R": 0.5, "Q_neighbours": {1: 0.1}},
    })
    net = graphical_game(PAPER_A, PAPER_B, adjacency, pinning, [1.0, 2.0, 1.0, 0.5],
                         {2: {0: 0.5, 1: 0.3}, 3: {0: 0.1}}, [1.0, 2.0, 1.0, 0.5])
    graph = Graph.from_config(cfg)
    for i in range(4):
        expected = known_answer_weights(net, i)
        for part in ("critic", "actor"):
            w = agent_initial_weights(cfg, graph, i, part)
            assert w.source == "nash" and w.nash.projection.residual < 1e-12
            np.testing.assert_allclose(w.weights, expected, rtol=1e-10, atol=1e-10)
    out = io.StringIO()
    assert report(cfg, out=out)
    text = out.getvalue()
    assert text.count("(the basis holds the value exactly)") == 4
    assert "initial weights from nash: a deviation from the paper" in text


def test_nash_start_with_the_extended_support_is_the_nash_loop():
    """The paper's network with every basis over the extended neighbourhood: the actor's policies of
    the projected start, linearised by autograd through aci's L_sigma (aci.check's loop), have the
    Nash equilibrium's closed-loop eigenvalues (1e-8), and agent 4's support includes agent 3."""
    agents = {1: {"x0": [1.0, 1.0], "Q_neighbours": {3: 0.5}}, 2: {"x0": [3.0, -1.0]},
              3: {"x0": [-1.0, 2.0], "Q_neighbours": {1: 0.5}}, 4: {"x0": [2.0, -2.0], "Q_neighbours": {1: 0.1}},
              5: {"x0": [-2.0, -1.0], "Q_neighbours": {2: 0.1}}}
    cfg = _config(FIVE, [1, 1, 0, 0, 0], agents,
                  basis={"kind": "quadratic", "cross_terms": True, "support": "extended"})
    oracle = nash_equilibrium(np.array(PAPER_A), np.array(PAPER_B), FIVE, [1, 1, 0, 0, 0], 1.0,
                              {0: {2: 0.5}, 2: {0: 0.5}, 3: {0: 0.1}, 4: {1: 0.1}}, 1.0)
    eig = np.sort_complex(linearised_eigenvalues(cfg))
    np.testing.assert_allclose(eig, np.sort_complex(oracle.eigenvalues), rtol=0, atol=1e-8)
    graph = Graph.from_config(cfg)
    assert nash_start(cfg, graph).support(3) == [0, 2, 3] == graph.support(3)


def test_an_inadmissible_projection_is_reported_as_such():
    """Scalar unstable agents, leader -> 1 -> 2 <-> 3, a heavy neighbour cost (20) and no cross
    terms: the Nash loop is stable, but the projection drops the cross terms that stabilise it
    (largest real part +0.17), and aci.check says so."""
    raw = network_dict(np.array([[0, 0, 0], [1.0, 0, 1.0], [0, 1.0, 0]]), np.array([1.0, 0, 0]),
                       dynamics={"kind": "linear", "A": [[1.0]], "B": [[1.0]]}, initial_weights="nash",
                       q_neighbours=20.0)
    raw["agent_defaults"]["basis"]["cross_terms"] = False
    cfg = from_dict(raw)
    assert nash_start(cfg, Graph.from_config(cfg)).max_real_part < 0
    out = io.StringIO()
    assert not report(cfg, out=out)
    text = out.getvalue()
    assert "the start is not the Nash policy" in text
    assert "The projected start's linearised loop has largest real part +0.1683: NOT admissible" in text


def test_nash_start_needs_a_quadratic_basis():
    """An MLP basis cannot hold a quadratic value: one error per initial weights, naming the agent's
    field and the basis kind, and what to use instead. A polynomial basis holds it (0 above degree 2)."""
    agents = {1: {"x0": [1.0, 0.0]}, 2: {"x0": [0.0, 1.0]}}
    with pytest.raises(ConfigError) as err:
        _config([[0, 0], [1, 0]], [1, 0], agents, basis={"kind": "mlp", "hidden": [4]})
    lines = [line for line in str(err.value).splitlines() if "nash" in line]
    assert len(lines) == 2, lines  # critic and actor
    for line in lines:
        assert "initial_weights (used by agents 1, 2): nash: the Nash value of the linearised" in line
        assert "this basis is 'mlp'" in line and "lqr or cooperative" in line
    cfg = _config([[0, 0], [1, 0]], [1, 0], agents, basis={"kind": "polynomial", "degree": 3})
    w = agent_initial_weights(cfg, Graph.from_config(cfg), 1, "actor")
    assert w.nash.projection.residual < 1e-12 and len(w.weights) == 10 + 20
    np.testing.assert_array_equal(w.weights[10:], 0.0)


@pytest.mark.parametrize("grid", [
    # the default grid (RK4 at 2.5 ms over 20 s: 8000 steps, over a minute on a loaded 2-core CPU)
    pytest.param(ShootingGrid(), marks=pytest.mark.slow, id="default"),
    # 4x the step: the loop's fastest mode is -8.7 (h |lambda| = 0.09): J within 6e-7 of V^N
    pytest.param(ShootingGrid(horizon=20.0, step=0.01, control_horizon=10.0, control_step=0.01), id="coarse"),
])
def test_gauge_shooting_at_the_nash_gains_is_the_nash_value(grid):
    """A random graph with a cycle among unpinned agents, the paper's linearised agent as a linear
    model, extended-support bases started at the Nash values (which they hold exactly): the gauge's
    shooting (its RK4 rollout of the frozen policies, not its oracle path) gives each J_i within
    1e-4 relative of V_i^N(e0) = e0' P_i e0."""
    adjacency, pinning = random_graph(5, seed=3, pinned=1, max_in_degree=2, cycles=True)
    assert has_cycle(adjacency, np.flatnonzero(pinning == 0))
    raw = network_dict(adjacency, pinning, dynamics={"kind": "linear", "A": PAPER_A, "B": PAPER_B},
                       initial_weights="nash", x0_spread=1.0, seed=1)
    raw["agent_defaults"]["basis"]["support"] = "extended"
    raw["solver"] = {"method": "rk4", "step_size": 0.01, "duration": 0.1, "record_every": 0.05,
                     "chunk": 0.1, "startup_duration": 0.0}
    cfg = from_dict(raw)
    ex = build(cfg)
    graph, loop = ex.graph, ex.loop
    nash = nash_start(cfg, graph)
    assert nash.residual < 1e-10
    M = max(len(agent_initial_weights(cfg, graph, i, "actor").weights) for i in range(graph.n_agents))
    W = torch.zeros(1, graph.n_agents, M, dtype=torch.float64)
    for i in range(graph.n_agents):
        w = agent_initial_weights(cfg, graph, i, "actor")
        assert w.nash.projection.residual < 1e-12
        W[0, i, :len(w.weights)] = torch.as_tensor(w.weights)
    x0 = torch.tensor([[a.x0 for a in cfg.agents]], dtype=torch.float64)
    with torch.no_grad():
        J, x_T, _ = Shooter(FrozenNetwork(loop, W, [0], [-1]), grid).rollout(x0)
    e0 = np.kron(graph.pinned_laplacian, np.eye(2)) @ x0.numpy().reshape(-1)
    V = np.array([e0 @ P @ e0 for P in nash.P])
    assert float(x_T.abs().max()) < 1e-6  # the tail after T = 20 s is negligible
    print("relative J - V^N:", np.abs(J[0].numpy() - V) / V, "eig", np.sort(nash.eigenvalues.real)[:2])
    np.testing.assert_allclose(J[0].numpy(), V, rtol=1e-4, atol=0)
