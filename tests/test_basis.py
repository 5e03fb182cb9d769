"""The critic bases of the paper's table (SPEC section 6) and their autograd jacobians."""

from __future__ import annotations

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
