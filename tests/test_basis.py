"""The critic bases of the paper's table (docs/method.md#five-agent-network) and their autograd jacobians."""

from __future__ import annotations

import math

import pytest
import torch

from aci.autodiff import value_and_jacobian
from aci.basis import NetworkBasis, QuadraticBasis

# The paper's table, written out by hand. Each agent's basis is a function of the two error
# blocks of its neighbourhood, a = (a1, a2) and b = (b1, b2), in increasing agent index:
# agent 1: (e_1, e_3), agent 3: (e_1, e_3), agent 4: (e_1, e_4), agent 5: (e_2, e_5); agent 2
# has the single block a = e_2.
SIGMA_1 = lambda a1, a2, b1, b2: [a1**2, a2**2, a1 * a2, b1**2, b2**2, b1 * b2]  # noqa: E731
SIGMA_2 = lambda a1, a2: [a1**2, a2**2, a1 * a2]  # noqa: E731
SIGMA_345 = lambda a1, a2, b1, b2: [  # noqa: E731
    a1**2, a2**2, a1 * a2, b1**2, b2**2, b1 * b2, a1 * b1, a2 * b2, a1 * b2, a2 * b1]

# Their jacobians, derived by hand: row m is d sigma_m / d (a1, a2, b1, b2).
JAC_1 = lambda a1, a2, b1, b2: [  # noqa: E731
    [2 * a1, 0, 0, 0], [0, 2 * a2, 0, 0], [a2, a1, 0, 0],
    [0, 0, 2 * b1, 0], [0, 0, 0, 2 * b2], [0, 0, b2, b1]]
JAC_2 = lambda a1, a2: [[2 * a1, 0], [0, 2 * a2], [a2, a1]]  # noqa: E731
JAC_345 = lambda a1, a2, b1, b2: [  # noqa: E731
    [2 * a1, 0, 0, 0], [0, 2 * a2, 0, 0], [a2, a1, 0, 0],
    [0, 0, 2 * b1, 0], [0, 0, 0, 2 * b2], [0, 0, b2, b1],
    [b1, 0, a1, 0], [0, b2, 0, a2], [b2, 0, 0, a1], [0, b1, a2, 0]]

# (n_blocks, cross_terms, table, jacobian) per agent, in the paper's order.
PAPER_TABLE = [(2, False, SIGMA_1, JAC_1), (1, True, SIGMA_2, JAC_2),
               (2, True, SIGMA_345, JAC_345), (2, True, SIGMA_345, JAC_345),
               (2, True, SIGMA_345, JAC_345)]


def table_value(fn, E):
    """Apply a hand-written table entry to a batch of flattened neighbourhood errors (B, D)."""
    return torch.stack([torch.as_tensor(v, dtype=E.dtype).expand(E.shape[0]) if not torch.is_tensor(v)
                        else v for v in fn(*E.unbind(-1))], dim=-1)


def table_jacobian(fn, E):
    rows = fn(*E.unbind(-1))
    return torch.stack([table_value(lambda *_, r=r: r, E) for r in rows], dim=-2)


def paper_bases():
    return [QuadraticBasis(k, 2, cross_terms=c) for k, c, _, _ in PAPER_TABLE]


@pytest.mark.parametrize("agent", range(5))
def test_quadratic_basis_matches_paper_table(agent):
    n_blocks, cross, sigma, _ = PAPER_TABLE[agent]
    basis = QuadraticBasis(n_blocks, 2, cross_terms=cross)
    E = 3 * torch.randn(50, 2 * n_blocks)
    # Products of two O(3) numbers, computed by einsum vs directly: a few ulps of ~10.
    torch.testing.assert_close(basis(E), table_value(sigma, E), rtol=0, atol=1e-12)
    assert basis.n_basis == len(sigma(*([0.0] * 2 * n_blocks)))


def test_quadratic_basis_sizes_and_order_general():
    # Three blocks of three states, with cross terms: 3 * (3 + 3) own + 3 pairs * 9 = 45.
    pairs = QuadraticBasis.monomials(3, 3, True)
    assert len(pairs) == 45
    assert len(set(pairs)) == 45
    assert pairs[:6] == [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    # First cross pair (blocks 0, 1): a_j b_j first, then a_j b_k (j != k) lexicographically.
    assert pairs[18:27] == [(0, 3), (1, 4), (2, 5), (0, 4), (0, 5), (1, 3), (1, 5), (2, 3), (2, 4)]
    assert len(QuadraticBasis.monomials(3, 3, False)) == 18


@pytest.mark.parametrize("agent", range(5))
def test_value_and_jacobian_matches_hand_derivative(agent):
    n_blocks, cross, sigma, jac = PAPER_TABLE[agent]
    basis = QuadraticBasis(n_blocks, 2, cross_terms=cross)
    E = 3 * torch.randn(7, 4, 2 * n_blocks)  # two batch axes
    value, J = value_and_jacobian(basis, E)
    flat = E.reshape(-1, 2 * n_blocks)
    # Forward-mode AD of a quadratic is exact arithmetic up to rounding of O(10) numbers.
    torch.testing.assert_close(value.reshape(flat.shape[0], -1), table_value(sigma, flat),
                               rtol=0, atol=1e-12)
    torch.testing.assert_close(J.reshape(flat.shape[0], -1, 2 * n_blocks),
                               table_jacobian(jac, flat), rtol=0, atol=1e-12)


def test_network_basis_on_paper_graph(five_agent_graph):
    g = five_agent_graph
    net = NetworkBasis(paper_bases(), g.neighbourhood_sizes, 2)
    assert net.n_basis_per_agent == [6, 3, 10, 10, 10]
    e = 2 * torch.randn(11, 5, 2)
    E = g.operators().gather_neighbourhood(e)
    sigma, J = net(E)
    assert sigma.shape == (11, 5, 10) and J.shape == (11, 5, 10, 2, 2)
    # The blocks (a, b) of each agent, 0-based: agent 2 (index 1) has only a = e_2.
    blocks = [(0, 2), (1,), (0, 2), (0, 3), (1, 4)]
    for i, (_, _, table, jac) in enumerate(PAPER_TABLE):
        flat = torch.cat([e[:, k] for k in blocks[i]], dim=-1)
        m, k = len(table(*([0.0] * flat.shape[-1]))), len(blocks[i])
        # Quadratics of O(2) numbers: rounding only.
        torch.testing.assert_close(sigma[:, i, :m], table_value(table, flat), rtol=0, atol=1e-12)
        assert torch.all(sigma[:, i, m:] == 0)
        # J[b, i, m, slot, d] = d sigma_m / d e_{slot, d}: the hand jacobian, split per block.
        hand = table_jacobian(jac, flat).reshape(11, m, k, 2)
        torch.testing.assert_close(J[:, i, :m, :k], hand, rtol=0, atol=1e-12)
        assert torch.all(J[:, i, m:] == 0) and torch.all(J[:, i, :, k:] == 0)


def test_network_basis_heterogeneous_groups_keep_agent_order():
    # Three different bases interleaved, so that the batched groups must be put back in order.
    bases = [QuadraticBasis(2, 2, cross_terms=True), QuadraticBasis(1, 2),
             QuadraticBasis(2, 2, cross_terms=False), QuadraticBasis(1, 2),
             QuadraticBasis(2, 2, cross_terms=True)]
    sizes = [2, 1, 2, 1, 2]
    net = NetworkBasis(bases, sizes, 2)
    assert len(net.groups) == 3
    E = torch.randn(5, 5, 2, 2)
    E[:, [1, 3], 1] = 0.0  # the padding slot of single-block agents
    sigma, J = net(E)
    for i, (b, k) in enumerate(zip(bases, sizes, strict=True)):
        v, jac = value_and_jacobian(b, E[:, i, :k].reshape(5, -1))
        m = v.shape[-1]
        # Same arithmetic, one agent at a time: exact up to summation order.
        torch.testing.assert_close(sigma[:, i, :m], v, rtol=0, atol=1e-13)
        torch.testing.assert_close(J[:, i, :m, :k], jac.reshape(5, m, k, 2), rtol=0, atol=1e-13)


@pytest.mark.parametrize("agent", range(5))
def test_basis_jacobian_finite_differences(agent, five_agent_graph):
    g = five_agent_graph
    net = NetworkBasis(paper_bases(), g.neighbourhood_sizes, 2)
    ops = g.operators()
    e = 2 * torch.randn(4, 5, 2)
    _, J = net(ops.gather_neighbourhood(e))
    h = 1e-5
    for k_slot, k in enumerate(g.neighbourhood(agent)):
        for d in range(2):
            plus, minus = e.clone(), e.clone()
            plus[:, k, d] += h
            minus[:, k, d] -= h
            fd = (net(ops.gather_neighbourhood(plus))[0][:, agent]
                  - net(ops.gather_neighbourhood(minus))[0][:, agent]) / (2 * h)
            # Central differences are exact for quadratics (third derivative 0); what is left is
            # rounding, ~ eps * |sigma| / h = 1e-16 * 20 / 1e-5 = 2e-10: 1e-8 leaves a margin.
            torch.testing.assert_close(fd, J[:, agent, :, k_slot, d], rtol=0, atol=1e-8)


def test_value_and_jacobian_nonlinear_finite_differences():
    """The same forward-mode routine gives the identifier's sigmoid jacobian s'."""

    def fn(z):
        return torch.cat([torch.sigmoid(z), torch.sin(z[..., :1] * z[..., 1:2])], dim=-1)

    z = torch.randn(3, 2, 4)
    value, J = value_and_jacobian(fn, z)
    torch.testing.assert_close(value, fn(z), rtol=0, atol=0)
    h = 1e-5
    for d in range(4):
        step = torch.zeros(4)
        step[d] = h
        fd = (fn(z + step) - fn(z - step)) / (2 * h)
        # Truncation h^2 |f'''| / 6 <= 1e-10 * O(10) / 6, rounding eps / h ~ 1e-11: 1e-8 is safe.
        torch.testing.assert_close(J[..., d], fd, rtol=0, atol=1e-8)
    # And exactly the analytic sigmoid derivative on the diagonal block.
    s = torch.sigmoid(z)
    torch.testing.assert_close(J[..., :4, :], torch.diag_embed(s * (1 - s)), rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------- the registry
def _cfg(**kw):
    from aci.config import BasisConfig

    return BasisConfig(**kw)


def test_registry_builds_the_paper_table_from_the_config(five_agent_graph):
    """``quadratic`` from each agent's neighbourhood and configs/five_agents.yaml: the table."""
    from conftest import ROOT

    from aci.basis import build_basis
    from aci.config import load_config

    cfg = load_config(ROOT / "configs" / "five_agents.yaml")
    for i, agent in enumerate(cfg.agents):
        k = len(five_agent_graph.neighbourhood(i))
        n_blocks, _, sigma, jac = PAPER_TABLE[i]
        assert k == n_blocks
        basis = build_basis(agent.basis, k, 2)
        E = 3 * torch.randn(20, 2 * k)
        value, J = value_and_jacobian(basis, E)
        # Products of O(3) numbers against the hand-written table: rounding only.
        torch.testing.assert_close(value, table_value(sigma, E), rtol=0, atol=1e-12)
        torch.testing.assert_close(J, table_jacobian(jac, E), rtol=0, atol=1e-12)


# Every registered kind, in several settings; a new registry entry must be added here (checked).
REGISTERED = [
    dict(kind="quadratic", cross_terms=True), dict(kind="quadratic", cross_terms=False),
    dict(kind="polynomial", degree=2), dict(kind="polynomial", degree=3),
    dict(kind="polynomial", degree=4), dict(kind="polynomial", degree=3, cross_terms=False),
    *[dict(kind="mlp", hidden=[6], activation=a) for a in ("tanh", "sigmoid", "softplus", "silu", "gelu")],
    dict(kind="mlp", hidden=[5, 4], activation="tanh", seed=3),
    dict(kind="mlp", hidden=[5, 4]),
    dict(kind="user_basis:LogCosh", options={"n_features": 6}),
    dict(kind="user_basis:GaussianBumps"),
    dict(kind="even_powers"),
]


def _name(spec):
    return "-".join(f"{v}" for v in spec.values())


def test_every_registered_kind_is_tested():
    from aci.basis import ACTIVATIONS, BASES

    assert {s["kind"] for s in REGISTERED} >= set(BASES)
    assert {s.get("activation") for s in REGISTERED if s["kind"] == "mlp"} >= set(ACTIVATIONS)


@pytest.mark.parametrize("spec", REGISTERED, ids=_name)
def test_every_basis_jacobian_matches_finite_differences(spec, five_agent_graph):
    """Through the network path (NetworkBasis, grouped and padded), for every agent."""
    from aci.basis import build_basis

    g = five_agent_graph
    sizes = g.neighbourhood_sizes
    net = NetworkBasis([build_basis(_cfg(**spec), int(k), 2) for k in sizes], sizes, 2)
    ops = g.operators()
    e = torch.randn(3, 5, 2)
    sigma, J = net(ops.gather_neighbourhood(e))
    h = 1e-6
    for agent in range(5):
        for slot, k in enumerate(g.neighbourhood(agent)):
            for d in range(2):
                plus, minus = e.clone(), e.clone()
                plus[:, k, d] += h
                minus[:, k, d] -= h
                fd = (net(ops.gather_neighbourhood(plus))[0][:, agent]
                      - net(ops.gather_neighbourhood(minus))[0][:, agent]) / (2 * h)
                # Central differences: truncation h^2 |sigma'''| / 6 ~ 1e-12 (|sigma'''| = O(10) at
                # |e| = O(1) for these smooth features), rounding eps |sigma| / h ~ 1e-16 * 10 / 1e-6
                # = 1e-9; 1e-7 relative to max(1, |J|) leaves two orders of margin.
                scale = max(1.0, J[:, agent].abs().max().item())
                torch.testing.assert_close(fd, J[:, agent, :, slot, d], rtol=0, atol=1e-7 * scale)
    # Each agent's feature count, known from the spec alone (n = 2 states per block, k blocks),
    # and zero padding beyond it.
    widths = [_width(spec, int(k)) for k in sizes]
    assert net.n_basis_per_agent == widths
    for agent, m in enumerate(widths):
        assert torch.all(sigma[:, agent, m:] == 0) and torch.all(J[:, agent, m:] == 0)
        assert sigma[:, agent, :m].abs().amax(0).min() > 0  # no feature is padding


def _width(spec, k):
    """The number of features of ``spec`` for ``k`` blocks of 2 states, counted by hand."""
    kind = spec["kind"]
    if kind == "quadratic":  # 3 per block, 4 products per pair of blocks
        return 3 * k + (4 * math.comb(k, 2) if spec["cross_terms"] else 0)
    if kind == "polynomial":  # monomials of degree 2..d in 2k (or, per block, 2) variables
        d, D = spec["degree"], 2 * k if spec.get("cross_terms", True) else 2
        count = math.comb(D + d, d) - 1 - D
        return count if spec.get("cross_terms", True) else k * count
    if kind == "mlp":
        return spec["hidden"][-1]
    if kind == "even_powers":  # the square and the fourth power of each of the 2k components
        return 2 * 2 * k
    return {"user_basis:LogCosh": 6, "user_basis:GaussianBumps": 5}[kind]


@pytest.mark.parametrize("spec", REGISTERED, ids=_name)
@pytest.mark.parametrize("n_blocks", [1, 2, 3])
def test_every_basis_vanishes_with_its_gradient_at_the_origin(spec, n_blocks):
    from aci.basis import build_basis

    basis = build_basis(_cfg(**spec), n_blocks, 2)
    value, J = value_and_jacobian(basis, torch.zeros(4, 2 * n_blocks))
    # Exactly zero for monomials; Centered subtracts f(0) and f'(0) computed for one row, and a
    # batched matmul may round the same f(0) differently: a few ulps of O(1) numbers.
    assert value.abs().max() <= 1e-14 and J.abs().max() <= 1e-14


@pytest.mark.parametrize("n_blocks, n_states, degree, cross", [
    (1, 2, 3, True), (2, 2, 4, True), (2, 2, 4, False), (3, 2, 3, True), (2, 3, 5, False), (1, 1, 6, True)])
def test_polynomial_size_is_the_binomial_count(n_blocks, n_states, degree, cross):
    from aci.basis import PolynomialBasis

    monomials = PolynomialBasis.monomials(n_blocks, n_states, degree, cross)
    flat = [tuple(sorted(t)) for k in monomials for t in monomials[k]]
    assert len(set(flat)) == len(flat)  # no monomial twice
    assert all(len(t) == k for k in monomials for t in monomials[k])
    D = n_blocks * n_states
    expected = math.comb(D + degree, degree) - 1 - D if cross else \
        n_blocks * (math.comb(n_states + degree, degree) - 1 - n_states)
    assert len(flat) == expected == PolynomialBasis.size(n_blocks, n_states, degree, cross)
    basis = PolynomialBasis(n_blocks, n_states, degree=degree, cross_terms=cross)
    assert basis(torch.randn(7, D)).shape == (7, expected) and basis.n_basis == expected
    if not cross:  # every monomial within one block
        assert all(len({p // n_states for p in t}) == 1 for t in flat)


def test_polynomial_matches_a_hand_written_cubic():
    from aci.basis import PolynomialBasis

    E = torch.randn(9, 2)
    e1, e2 = E.unbind(-1)
    hand = torch.stack([e1**2, e2**2, e1 * e2, e1**3, e1**2 * e2, e1 * e2**2, e2**3], dim=-1)
    torch.testing.assert_close(PolynomialBasis(1, 2, degree=3)(E), hand, rtol=1e-15, atol=0)


@pytest.mark.parametrize("cross", [True, False])
def test_polynomial_of_degree_two_is_the_quadratic_basis(cross):
    from aci.basis import PolynomialBasis

    E = torch.randn(6, 3, 4)
    torch.testing.assert_close(PolynomialBasis(2, 2, degree=2, cross_terms=cross)(E),
                               QuadraticBasis(2, 2, cross_terms=cross)(E), rtol=0, atol=0)
    # and a higher degree starts with the same monomials, in the same order
    torch.testing.assert_close(PolynomialBasis(2, 2, degree=4, cross_terms=cross)(E)[..., :10 if cross else 6],
                               QuadraticBasis(2, 2, cross_terms=cross)(E), rtol=0, atol=0)


def test_mlp_is_fixed_seeded_and_centred():
    from aci.basis import Centered, MLPBasis, build_basis

    basis = build_basis(_cfg(kind="mlp", hidden=[7, 5], activation="tanh", seed=11), 2, 2)
    assert isinstance(basis, Centered) and isinstance(basis.inner, MLPBasis)
    assert list(basis.parameters()) == []  # nothing trainable: the learnt weights are ODE states
    same = build_basis(_cfg(kind="mlp", hidden=[7, 5], activation="tanh", seed=11), 2, 2)
    other = build_basis(_cfg(kind="mlp", hidden=[7, 5], activation="tanh", seed=12), 2, 2)
    for name, t in basis.named_buffers():
        assert torch.equal(t, dict(same.named_buffers())[name])
    assert not torch.equal(basis.inner.weight_0, other.inner.weight_0)
    # The documented init: uniform in [-1/sqrt(fan_in), 1/sqrt(fan_in)] (fan_in 4, then 7).
    assert basis.inner.weight_0.shape == (7, 4) and basis.inner.weight_0.abs().max() <= 0.5
    assert basis.inner.weight_1.shape == (5, 7) and basis.inner.bias_1.abs().max() <= 7**-0.5
    # sigma = f(E) - f(0) - f'(0) E with the inner network f.
    E = torch.randn(10, 4)
    f0, J0 = value_and_jacobian(basis.inner, torch.zeros(4))
    torch.testing.assert_close(basis(E), basis.inner(E) - f0 - E @ J0.T, rtol=0, atol=1e-15)


def test_user_class_is_centred_only_when_needed():
    from user_basis import GaussianBumps, LogCosh

    from aci.basis import Centered, build_basis

    log_cosh = build_basis(_cfg(kind="user_basis:LogCosh", options={"n_features": 3, "seed": 2}), 2, 2)
    assert isinstance(log_cosh, LogCosh) and log_cosh.directions.shape == (3, 4)
    bumps = build_basis(_cfg(kind="user_basis:GaussianBumps"), 1, 2)
    assert isinstance(bumps, Centered) and isinstance(bumps.inner, GaussianBumps)


def test_identical_mlp_bases_share_one_evaluation(five_agent_graph):
    from aci.basis import build_basis

    sizes = five_agent_graph.neighbourhood_sizes  # [2, 1, 2, 2, 2]
    net = NetworkBasis([build_basis(_cfg(kind="mlp", hidden=[6]), int(k), 2) for k in sizes], sizes, 2)
    assert sorted(map(sorted, net.groups)) == [[0, 2, 3, 4], [1]]


def test_the_even_powers_basis_added_by_its_file_and_one_registry_line():
    # docs/architecture.md#add-a-basis: aci/bases/even_powers.py and one line of BASES
    import copy

    from conftest import ROOT

    from aci.basis import build_basis
    from aci.config import ConfigError, from_dict, load_raw

    E = torch.tensor([[0.5, -2.0, 3.0]], dtype=torch.float64)
    sigma = build_basis(_cfg(kind="even_powers"), 3, 1)(E)
    assert sigma.tolist() == [[0.25, 4.0, 9.0, 0.0625, 16.0, 81.0]]  # exact in binary
    raw = load_raw(ROOT / "configs" / "single_agent.yaml")
    agent = raw["agents"][1]
    agent["basis"] = {"kind": "even_powers"}
    agent["critic"]["initial_weights"] = [0.5] * 3  # the basis has 2 n = 4 features
    with pytest.raises(ConfigError, match="the basis has 4 functions"):
        from_dict(raw)
    agent["critic"]["initial_weights"] = agent["actor"]["initial_weights"] = 0.5
    from_dict(raw)  # sized by evaluation: independent, zero with a zero gradient at the origin
    bad = copy.deepcopy(raw)
    bad["agents"][1]["basis"]["degree"] = 4
    with pytest.raises(ConfigError, match=r"basis\.degree: not used by basis kind 'even_powers'"):
        from_dict(bad)


@pytest.mark.parametrize("spec", REGISTERED, ids=_name)
def test_weighted_gradient_is_the_jacobian_contracted_with_the_weights(spec):
    """``d (w' sigma) / d E`` in closed form (polynomial, MLP, Centered) or by the fallback (user
    bases) equals the forward-mode jacobian times ``w``; a row at scale 20 puts softplus's inputs
    above its threshold 20, where torch's softplus is the identity."""
    from aci.basis import build_basis, weighted_gradient

    basis = build_basis(_cfg(**spec), 3, 2).double()
    gen = torch.Generator().manual_seed(0)
    E = torch.randn(9, 6, generator=gen, dtype=torch.float64) * torch.tensor([0.3, 1.0, 3.0] * 3)[:, None]
    E = torch.cat([E, 20 * torch.ones(1, 6, dtype=torch.float64)])
    _, jac = value_and_jacobian(basis, E)
    w = torch.randn(E.shape[0], jac.shape[-2], generator=gen, dtype=torch.float64)
    expected = torch.einsum("bm,bmd->bd", w, jac)
    got = weighted_gradient(basis, E, w)
    # Two evaluations of the same derivative: rounding of sums of O(|E|^3 |w|) terms.
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12 * float(expected.abs().max()))


def test_the_block_quartic_experiment_basis():
    """experiments/block_quartic.py: the quadratic's monomials first, then per block the degree-4
    monomials of its own errors only; zero with a zero jacobian at E = 0, and its closed-form
    weighted gradient equals the forward-mode jacobian contracted with the weights."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    from block_quartic import BlockQuartic

    basis = BlockQuartic(3, 2)
    assert basis.n_basis == 21 + 3 * 5
    E = torch.randn(4, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    sigma = basis(E)
    torch.testing.assert_close(sigma[:, :21], QuadraticBasis(3, 2)(E), rtol=0, atol=0)
    # agent-block b's quartic e_{b,1}^a e_{b,2}^(4-a), a = 4 .. 0
    for b in range(3):
        x, y = E[:, 2 * b], E[:, 2 * b + 1]
        expected = torch.stack([x**4, x**3 * y, x**2 * y**2, x * y**3, y**4], -1)
        torch.testing.assert_close(sigma[:, 21 + 5 * b:26 + 5 * b], expected, rtol=1e-14, atol=0)
    value, jac = value_and_jacobian(basis, torch.zeros(6, dtype=torch.float64))
    assert not value.any() and not jac.any()
    w = torch.randn(4, basis.n_basis, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    _, jac = value_and_jacobian(basis, E)
    torch.testing.assert_close(basis.weighted_gradient(E, w), (w[..., None] * jac).sum(-2), rtol=1e-12, atol=1e-12)
