"""A user basis for the random-graph benchmark's gauge study: the quadratic with cross terms,
plus each block's monomials of degree 4 (docs/results/random-graphs.md#gauge).

Usage::

    PYTHONPATH=$PWD/experiments:$PWD python experiments/random_graphs.py --out OUT --only 30 \\
        --step auto --keep-trajectories 50 --set agent_defaults.basis.kind=block_quartic:BlockQuartic \\
        --set extrapolation.n_points=250 --set extrapolation.box=3

The paper's agents are odd (``f(-x) = -f(x)``, ``g(-x) = g(x)``) and the costs even, so a value
is even: no degree-3 monomials. Degree 4 within each block only: across blocks the monomials
grow as the fourth power of the upstream set (``M = 1,807`` for six agents of two states).
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from aci.bases.polynomial import PolynomialBasis
from aci.bases.quadratic import QuadraticBasis


class BlockQuartic(PolynomialBasis):
    """``sigma(E)``: :class:`QuadraticBasis`'s monomials (cross terms included), then per block
    the ``n + 3 choose 4`` monomials of degree 4 of its ``n`` errors; (..., K n) -> (..., M)."""

    def __init__(self, n_blocks: int, n_states: int):
        nn.Module.__init__(self)
        self.n_blocks, self.n_states, self.degree, self.cross_terms = n_blocks, n_states, 4, True
        n = n_states
        quartic = [c for a in range(n_blocks)
                   for c in itertools.combinations_with_replacement(range(a * n, (a + 1) * n), 4)]
        # PolynomialBasis.forward and weighted_gradient run over index_2 .. index_degree
        for k, tuples in {2: QuadraticBasis.monomials(n_blocks, n, True), 3: [], 4: quartic}.items():
            self.register_buffer(f"index_{k}", torch.tensor(tuples, dtype=torch.long).reshape(-1, k))
