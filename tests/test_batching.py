"""Batched paths against their one-at-a-time references.

- A batch of scenarios (different initial states and identifier seeds) integrates to the same
  trajectories as the scenarios run one by one.
- Agents whose bases differ are stacked into one forward-mode call (``QuadraticBasis.batched``);
  each agent's features and jacobian equal those of its basis evaluated alone.
- The split integrator's state (rest, critic) is the flat state rearranged, nothing else.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import ROOT

from aci.autodiff import value_and_jacobian
from aci.basis import NetworkBasis, QuadraticBasis, StackedQuadraticBasis
from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator
from benchmarks.networks import network_config, random_graph

FIVE = ROOT / "configs" / "five_agents.yaml"


def _scenarios(cfg, B, seed=0):
    rng = np.random.default_rng(seed)
    x0 = np.array([a.x0 for a in cfg.agents])[None] + rng.uniform(-0.5, 0.5, (B, cfg.n_agents, 2))
    return x0, [int(s) for s in rng.integers(0, 1000, B)]


def test_batched_initial_state_equals_single_builds():
    cfg = load_config(FIVE, ["solver.compile=false"])
    x0, seeds = _scenarios(cfg, 5)
    batch = build(cfg, batch_x0=x0, seeds=seeds).initial_state
    for b in range(5):
        single = build(cfg, batch_x0=x0[b:b + 1], seeds=[seeds[b]]).initial_state
        torch.testing.assert_close(batch[b:b + 1], single, rtol=0, atol=0)
    # different seeds give different identifier weights
    assert not torch.equal(batch[0], batch[1])


@pytest.mark.parametrize("method,step,T", [("split_rk4", 1e-3, 0.02), ("rk4", 5e-5, 0.004)])
def test_batch_of_scenarios_integrates_like_single_runs(method, step, T):
    """B = 4 five-agent scenarios in one batch vs four single runs (20 and 80 steps)."""
    cfg = load_config(FIVE, ["solver.compile=false"])
    x0, seeds = _scenarios(cfg, 4)
    ex = build(cfg, batch_x0=x0, seeds=seeds)
    with torch.no_grad():
        y_batch = Integrator(ex.loop, method=method, step_size=step)(ex.initial_state, 0.0, T)
        for b in range(4):
            one = build(cfg, batch_x0=x0[b:b + 1], seeds=[seeds[b]])
            y_one = Integrator(one.loop, method=method, step_size=step)(one.initial_state, 0.0, T)
            # Row b of every batched op is the single-row op on the same numbers; a batched
            # matmul may sum in another order, which leaves rounding (~1e-16 relative) that the
            # stable loop does not amplify over 20-80 steps. 1e-10 relative is the requirement.
            scale = y_one.abs().clamp_min(1.0)
            assert ((y_batch[b:b + 1] - y_one).abs() / scale).max() < 1e-10


def test_batched_network_right_hand_side_equals_single_scenarios():
    """A random 40-agent network: the RHS of a batch of 3 equals that of each scenario alone."""
    cfg = network_config(40, seed=3)
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-2, 2, (3, 40, 2))
    ex = build(cfg, batch_x0=x0, seeds=[1, 2, 3])
    t = torch.tensor(0.7)
    with torch.no_grad():
        f_batch = ex.loop(t, ex.initial_state)
        for b in range(3):
            one = build(cfg, batch_x0=x0[b:b + 1], seeds=[b + 1])
            f_one = one.loop(t, one.initial_state)
            torch.testing.assert_close(f_batch[b:b + 1], f_one, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stacked_bases_equal_each_agent_alone(seed):
    """N = 60 agents with 1-3 neighbourhood blocks, with and without cross terms, stacked."""
    rng = np.random.default_rng(seed)
    A, pin = random_graph(rng, 60)
    from aci.graph import Graph

    g = Graph(A, pin)
    sizes = g.neighbourhood_sizes
    cross = rng.random(60) < 0.7
    bases = [QuadraticBasis(int(k), 2, cross_terms=bool(c)) for k, c in zip(sizes, cross, strict=True)]
    net = NetworkBasis(bases, sizes, 2)
    assert len(net.groups) > 1 and len(net.unit_modules) == 1
    assert isinstance(net.unit_modules[0], StackedQuadraticBasis)
    e = 2 * torch.randn(3, 60, 2)
    E = g.operators().gather_neighbourhood(e)
    sigma, J = net(E)
    for i, (b, k) in enumerate(zip(bases, sizes, strict=True)):
        v, jac = value_and_jacobian(b, E[:, i, :k].reshape(3, -1))
        m = v.shape[-1]
        # The same products E_p E_q, and the same forward-mode tangents E_q + E_p * 0: exact.
        torch.testing.assert_close(sigma[:, i, :m], v, rtol=0, atol=0)
        torch.testing.assert_close(J[:, i, :m, :k], jac.reshape(3, m, int(k), 2), rtol=0, atol=0)
        assert torch.all(sigma[:, i, m:] == 0) and torch.all(J[:, i, m:] == 0)
        assert torch.all(J[:, i, :, k:] == 0)


def test_quadratic_basis_equals_its_quadratic_form():
    """``E[first] * E[second]`` is the documented ``E' C_m E`` with the coefficient buffer."""
    for k, cross in [(1, True), (2, False), (3, True)]:
        b = QuadraticBasis(k, 2, cross_terms=cross)
        E = 3 * torch.randn(20, 2 * k)
        dense = torch.einsum("bd,mde,be->bm", E, b.coefficients, E)
        torch.testing.assert_close(b(E), dense, rtol=0, atol=1e-13)


def test_split_state_is_the_flat_state_rearranged():
    """Against the layout of aci/state.py counted by hand for five agents (n = 2, M_f = 5 hidden
    units, M = 10 padded features): x 0:10 | xhat 10:20 | W_f 20:80 (5 x 6 x 2) | V_f 80:130
    (5 x 2 x 5) | rise_v 130:140 | xtilde0 140:150 | Wc 150:200 | gamma 200:700 (5 x 10 x 10) |
    Wa 700:750 | cost 750:755. The critic is (Wc, gamma) = columns 150:700, the rest the others."""
    cfg = load_config(FIVE, ["solver.compile=false"])
    x0, seeds = _scenarios(cfg, 3)
    ex = build(cfg, batch_x0=x0, seeds=seeds)
    loop = ex.loop
    assert loop.layout.size == 755
    rest_columns = list(range(0, 150)) + list(range(700, 755))
    # Entries that name their column (and scenario), so that any other arrangement shows.
    labels = torch.arange(755.0) + 1000 * torch.arange(3.0)[:, None]
    rest, critic = loop.split_state(labels)
    torch.testing.assert_close(rest, labels[:, rest_columns], rtol=0, atol=0)
    torch.testing.assert_close(critic, labels[:, 150:700], rtol=0, atol=0)
    torch.testing.assert_close(loop.merge_state((rest, critic)), labels, rtol=0, atol=0)
    # The split layouts' components sit where the hand count puts them.
    parts = {**loop.nonstiff_layout.unpack(rest), **loop.critic_layout.unpack(critic)}
    hand = {"x": (0, 10), "xhat": (10, 20), "identifier_W": (20, 80), "identifier_V": (80, 130),
            "rise_v": (130, 140), "xtilde0": (140, 150), "critic_weights": (150, 200),
            "critic_gain": (200, 700), "actor_weights": (700, 750), "cost": (750, 755)}
    assert set(parts) == set(hand)
    for name, (a, b) in hand.items():
        torch.testing.assert_close(parts[name].reshape(3, -1), labels[:, a:b], rtol=0, atol=0)
    # The non-stiff rate is the full right-hand side's, at the rest's columns.
    y = ex.initial_state + 0.01
    t = torch.tensor(0.3)
    with torch.no_grad():
        rate, ev = loop.nonstiff(t, loop.split_state(y))
        full = loop(t, y)
    torch.testing.assert_close(rate, full[:, rest_columns], rtol=0, atol=0)
    torch.testing.assert_close(ev.regressor, loop.evaluate(t, y).regressor, rtol=0, atol=0)


@pytest.mark.slow
def test_compiled_integration_in_steady_state_matches_eager():
    """Compiled split steps (guards skipped once a shape is warm) give the eager trajectory.

    Two batch sizes through the same compiled step in one process: the second must not reuse
    the first's compiled version.
    """
    cfg = load_config(FIVE, ["solver.compile=false"])
    for B in (1, 2):
        x0, seeds = _scenarios(cfg, B, seed=B)
        ex = build(cfg, batch_x0=x0, seeds=seeds)
        fast = Integrator(ex.loop, method="split_rk4", step_size=1e-3, compile=True)
        slow = Integrator(ex.loop, method="split_rk4", step_size=1e-3)
        y_fast = y_slow = ex.initial_state
        with torch.no_grad():
            for k in range(3):
                y_fast = fast(y_fast, 0.01 * k, 0.01 * (k + 1))
                y_slow = slow(y_slow, 0.01 * k, 0.01 * (k + 1))
        # Compiled kernels fuse and reorder sums (rounding only), over 30 steps.
        torch.testing.assert_close(y_fast, y_slow, rtol=1e-10, atol=1e-10)
