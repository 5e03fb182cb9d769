"""The ``quadratic`` basis: the paper's table of products of error components (:class:`QuadraticBasis`),
and the whole network's quadratic bases stacked into one call (:class:`StackedQuadraticBasis`)."""

from __future__ import annotations

import itertools

import torch
from torch import nn


class QuadraticBasis(nn.Module):
    """Quadratic monomials of the neighbourhood error: ``sigma_m(E) = E' C_m E``.

    The monomials, for neighbourhood blocks ``a < b`` (agents in increasing index) with ``n``
    components each, come in the paper's table order:

    - per block ``a``: ``a_1^2 .. a_n^2``, then ``a_j a_k`` for ``j < k``;
    - with ``cross_terms``, per pair of blocks ``(a, b)``: ``a_j b_j`` for each ``j``, then
      ``a_j b_k`` for ``j != k`` in lexicographic order.

    For ``n = 2`` this is ``[a1^2, a2^2, a1 a2, b1^2, b2^2, b1 b2, a1 b1, a2 b2, a1 b2, a2 b1]``,
    the table of the paper's Sec. VI.

    Buffer ``coefficients`` (M, D, D), symmetric, with ``D = n_blocks * n``, defines the basis;
    the evaluation uses the equivalent index buffers ``first``/``second`` (M,),
    ``sigma_m = E[first_m] E[second_m]``: M products instead of a dense M x D x D contraction.
    """

    def __init__(self, n_blocks: int, n_states: int, *, cross_terms: bool = True,
                 dtype=torch.float64):
        super().__init__()
        self.n_blocks, self.n_states, self.cross_terms = n_blocks, n_states, cross_terms
        pairs = self.monomials(n_blocks, n_states, cross_terms)
        d = n_blocks * n_states
        first = torch.tensor([p for p, _ in pairs], dtype=torch.long)
        second = torch.tensor([q for _, q in pairs], dtype=torch.long)
        c = torch.zeros(len(pairs), d, d, dtype=dtype)
        rows = torch.arange(len(pairs))
        half = torch.full((len(pairs),), 0.5, dtype=dtype)
        c.index_put_((rows, first, second), half, accumulate=True)
        c.index_put_((rows, second, first), half, accumulate=True)
        self.register_buffer("coefficients", c)
        self.register_buffer("first", first)
        self.register_buffer("second", second)

    @staticmethod
    def monomials(n_blocks: int, n_states: int, cross_terms: bool) -> list[tuple[int, int]]:
        """Index pairs ``(p, q)`` into the flattened ``E``, one per monomial ``E_p E_q``."""
        n = n_states
        out: list[tuple[int, int]] = []
        for a in range(n_blocks):
            out += [(a * n + j, a * n + j) for j in range(n)]
            out += [(a * n + j, a * n + k) for j, k in itertools.combinations(range(n), 2)]
        if cross_terms:
            for a, b in itertools.combinations(range(n_blocks), 2):
                out += [(a * n + j, b * n + j) for j in range(n)]
                out += [(a * n + j, b * n + k) for j in range(n) for k in range(n) if j != k]
        return out

    @property
    def n_basis(self) -> int:
        return self.coefficients.shape[0]

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        # = einsum("...d,mde,...e->...m", E, coefficients, E), exactly: C_m has 1/2 at (p, q)
        # and (q, p), and 1/2 fl(E_p E_q) + 1/2 fl(E_q E_p) = fl(E_p E_q).
        return E[..., self.first] * E[..., self.second]

    @classmethod
    def batched(cls, bases, neighbourhood_sizes, n_states: int) -> StackedQuadraticBasis:
        """One module evaluating several agents' quadratic bases in one call (any sizes)."""
        return StackedQuadraticBasis(bases, neighbourhood_sizes, n_states)


class StackedQuadraticBasis(nn.Module):
    """Quadratic bases of several agents, evaluated together on padded neighbourhood errors.

    Agent ``g`` of the stack (with ``K_g`` blocks) maps the padded ``E`` (..., G, K * n) to
    ``sigma_g`` padded to ``M = max_g M_g`` features: ``sigma_{g,m} = E_ext[first_{g,m}]
    E_ext[second_{g,m}]`` with ``E_ext`` = ``E`` and one appended zero, at which the padded
    monomials point. The first ``K_g * n`` entries of agent ``g``'s row are its own ``E_g``,
    so a basis is the same function here as alone, and so is its jacobian.

    Buffers ``first``, ``second`` (G, M).
    """

    def __init__(self, bases, neighbourhood_sizes, n_states: int):
        super().__init__()
        sizes = [int(k) for k in neighbourhood_sizes]
        self.width = max(sizes) * n_states  # K * n, the zero entry sits at this index
        M = max(b.n_basis for b in bases)
        first = torch.full((len(bases), M), self.width, dtype=torch.long)
        second = first.clone()
        for g, (b, k) in enumerate(zip(bases, sizes, strict=True)):
            if b.n_blocks != k or b.n_states != n_states:
                raise ValueError(f"basis {g}: {b.n_blocks} blocks of {b.n_states} states, but the "
                                 f"neighbourhood has {k} blocks of {n_states}")
            first[g, : b.n_basis] = b.first
            second[g, : b.n_basis] = b.second
        self.register_buffer("first", first)
        self.register_buffer("second", second)

    @property
    def n_basis(self) -> int:
        return self.first.shape[1]

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        """``E`` (..., G, K * n) -> (..., G, M)."""
        E_ext = torch.cat([E, torch.zeros_like(E[..., :1])], dim=-1)
        index = self.first.expand(*E.shape[:-1], -1)
        other = self.second.expand(*E.shape[:-1], -1)
        return torch.gather(E_ext, -1, index) * torch.gather(E_ext, -1, other)
