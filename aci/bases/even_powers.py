"""The even-powers basis: the square and the fourth power of every error component, no cross terms."""

from __future__ import annotations

import torch
from torch import nn

from . import BasisError


class EvenPowers(nn.Module):
    """``sigma(E) = [E_1^2, ..., E_D^2, E_1^4, ..., E_D^4]``: (..., D) -> (..., 2 D).

    ``Vhat_i = Wc_i' sigma(E_i)`` is then a sum of even functions of each component of the
    neighbourhood's errors, ``sum_k (w_k e_k^2 + v_k e_k^4)``: zero with a zero gradient at the
    origin, as :func:`aci.basis.basis_size` requires, with a quartic term for each square.
    """

    def __init__(self, size: int, dtype=torch.float64):
        super().__init__()
        self.size, self.dtype = size, dtype

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        squares = E * E
        return torch.cat([squares, squares * squares], dim=-1)


def even_powers_basis(cfg, n_blocks: int, n_states: int, dtype) -> nn.Module:
    """``kind: even_powers``; it has no fields (``cross_terms`` does not apply)."""
    for name in ("degree", "hidden", "activation", "seed", "options"):
        if getattr(cfg, name) is not None:
            raise BasisError(name, f"not used by basis kind 'even_powers' (got {getattr(cfg, name)!r}); "
                                   f"remove it")
    return EvenPowers(n_blocks * n_states, dtype)
