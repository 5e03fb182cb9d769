"""The ``polynomial`` basis: monomials of the neighbourhood error of total degree 2 to d."""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from .quadratic import QuadraticBasis


class PolynomialBasis(nn.Module):
    """Monomials of the neighbourhood error of total degree ``2 .. degree``.

    No constant (``V(0) = 0``) and no degree-1 monomials: a linear feature gives ``Vhat`` a
    non-zero gradient at ``E = 0`` for generic weights, hence a control ``u = -1/2 R^-1 g'
    grad Vhat`` that does not vanish at ``e = 0``, and the origin would no longer be an
    equilibrium of the closed loop.

    Order: degree 2 first, exactly :class:`QuadraticBasis`'s monomials in the paper's table
    order (so ``degree = 2`` is the same function as ``QuadraticBasis``, and the quadratic
    weights of a higher degree keep their meaning); then each degree ``k >= 3``: per block the
    monomials within that block (index tuples in lexicographic order), then, with
    ``cross_terms``, those that mix blocks (lexicographic). Without cross terms every monomial
    lies within one block.

    ``M = C(D + d, d) - 1 - D`` with ``D = n_blocks * n``, with cross terms; without them
    ``n_blocks * (C(n + d, d) - 1 - n)``.

    Buffers ``index_k`` (M_k, k) for each degree ``k``: ``sigma = prod_j E[index_k[:, j]]``.
    """

    def __init__(self, n_blocks: int, n_states: int, *, degree: int, cross_terms: bool = True,
                 dtype=torch.float64):
        super().__init__()
        self.n_blocks, self.n_states, self.degree, self.cross_terms = n_blocks, n_states, degree, cross_terms
        for k, tuples in self.monomials(n_blocks, n_states, degree, cross_terms).items():
            self.register_buffer(f"index_{k}", torch.tensor(tuples, dtype=torch.long).reshape(-1, k))

    @staticmethod
    def monomials(n_blocks: int, n_states: int, degree: int, cross_terms: bool) -> dict[int, list[tuple]]:
        """``{k: [index tuples of the degree-k monomials]}`` for ``k = 2 .. degree``, in order."""
        n, D = n_states, n_blocks * n_states
        out = {2: QuadraticBasis.monomials(n_blocks, n_states, cross_terms)}
        for k in range(3, degree + 1):
            tuples = []
            for a in range(n_blocks):
                tuples += list(itertools.combinations_with_replacement(range(a * n, (a + 1) * n), k))
            if cross_terms:
                tuples += [c for c in itertools.combinations_with_replacement(range(D), k)
                           if len({p // n for p in c}) > 1]
            out[k] = tuples
        return out

    @staticmethod
    def size(n_blocks: int, n_states: int, degree: int, cross_terms: bool) -> int:
        """``M`` by the binomial formula (see the class docstring)."""
        if cross_terms:
            D = n_blocks * n_states
            return math.comb(D + degree, degree) - 1 - D
        return n_blocks * (math.comb(n_states + degree, degree) - 1 - n_states)

    @property
    def n_basis(self) -> int:
        return sum(getattr(self, f"index_{k}").shape[0] for k in range(2, self.degree + 1))

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        parts = []
        for k in range(2, self.degree + 1):
            index = getattr(self, f"index_{k}")
            term = E[..., index[:, 0]]
            for j in range(1, k):  # products, not torch.prod: its derivative divides by E
                term = term * E[..., index[:, j]]
            parts.append(term)
        return torch.cat(parts, dim=-1)

    def weighted_gradient(self, E: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``d (w' sigma(E)) / d E`` (..., D) for weights ``w`` (..., M), in closed form.

        ``d/dE_d prod_j E_{i_j} = sum_{p: i_p = d} prod_{j != p} E_{i_j}``: per degree and factor
        position ``p``, the product of the other factors times ``w``, added at ``E_{i_p}``. The
        frozen gauge evaluates it at every RK4 stage (aci.shooting); it equals the forward-mode
        jacobian contracted with ``w`` (tests/test_basis.py).
        """
        grad = torch.zeros_like(E)
        offset = 0
        for k in range(2, self.degree + 1):
            index = getattr(self, f"index_{k}")
            w = weights[..., offset:offset + index.shape[0]]
            offset += index.shape[0]
            for p in range(k):
                term = w
                for j in range(k):
                    if j != p:
                        term = term * E[..., index[:, j]]
                grad = grad.index_add(-1, index[:, p], term)
        return grad
