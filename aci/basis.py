"""Critic bases ``sigma_i(E_i)`` (paper eq. (V*NN)) and their evaluation over a network.

A basis is any ``nn.Module`` mapping the flattened neighbourhood error ``E_i`` of shape
(..., K_i * n) to features (..., M_i). The critic is linear in its weights, ``Vhat_i = Wc_i'
sigma_i(E_i)``; what computes ``sigma_i`` is free. The jacobians ``d sigma_i / d e_k`` come from
forward-mode autograd (:mod:`aci.autodiff`), never from hand-written derivatives.

:class:`NetworkBasis` evaluates the bases of all agents: agents whose basis modules compute the
same function (same class, neighbourhood size and tensors) are evaluated in one batched call; the
outputs are zero-padded to ``M = max_i M_i`` features and ``K`` neighbourhood slots.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import nn

from .autodiff import value_and_jacobian


class QuadraticBasis(nn.Module):
    """Quadratic monomials of the neighbourhood error: ``sigma_m(E) = E' C_m E``.

    The monomials, for neighbourhood blocks ``a < b`` (agents in increasing index) with ``n``
    components each, come in the paper's table order:

    - per block ``a``: ``a_1^2 .. a_n^2``, then ``a_j a_k`` for ``j < k``;
    - with ``cross_terms``, per pair of blocks ``(a, b)``: ``a_j b_j`` for each ``j``, then
      ``a_j b_k`` for ``j != k`` in lexicographic order.

    For ``n = 2`` this is ``[a1^2, a2^2, a1 a2, b1^2, b2^2, b1 b2, a1 b1, a2 b2, a1 b2, a2 b1]``,
    the table of the paper's Sec. VI.

    Buffer ``coefficients`` (M, D, D), symmetric, with ``D = n_blocks * n``.
    """

    def __init__(self, n_blocks: int, n_states: int, *, cross_terms: bool = True,
                 dtype=torch.float64):
        super().__init__()
        self.n_blocks, self.n_states, self.cross_terms = n_blocks, n_states, cross_terms
        pairs = self.monomials(n_blocks, n_states, cross_terms)
        d = n_blocks * n_states
        c = torch.zeros(len(pairs), d, d, dtype=dtype)
        for m, (p, q) in enumerate(pairs):
            c[m, p, q] += 0.5
            c[m, q, p] += 0.5
        self.register_buffer("coefficients", c)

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
        return torch.einsum("...d,mde,...e->...m", E, self.coefficients, E)


class NetworkBasis(nn.Module):
    """All agents' bases, evaluated together with their jacobians.

    Parameters
    ----------
    bases : sequence of nn.Module, one per agent
        Agent ``i``'s basis maps (..., K_i * n) to (..., M_i).
    neighbourhood_sizes : sequence of int
        ``K_i = |{i} | N_i|``.
    n_states : int
        ``n``.
    """

    def __init__(self, bases: Sequence[nn.Module], neighbourhood_sizes: Sequence[int],
                 n_states: int, dtype=torch.float64):
        super().__init__()
        self.bases = nn.ModuleList(bases)
        self.n_states = n_states
        self.neighbourhood_sizes = [int(k) for k in neighbourhood_sizes]
        self.n_basis_per_agent = []
        for i, (basis, k) in enumerate(zip(self.bases, self.neighbourhood_sizes, strict=True)):
            with torch.no_grad():
                out = basis(torch.zeros(k * n_states, dtype=dtype))
            if out.ndim != 1:
                raise ValueError(
                    f"agent {i + 1}: the basis must map a vector of size {k * n_states} to a "
                    f"vector of features, got output shape {tuple(out.shape)}"
                )
            self.n_basis_per_agent.append(out.shape[0])
        self.n_basis = max(self.n_basis_per_agent)
        self.max_neighbourhood = max(self.neighbourhood_sizes)
        mask = torch.zeros(len(bases), self.n_basis, dtype=torch.bool)
        for i, m in enumerate(self.n_basis_per_agent):
            mask[i, :m] = True
        self.register_buffer("mask", mask)
        self._build_groups()

    def _signature(self, i):
        """Agents whose bases compute the same function share one batched evaluation."""
        basis = self.bases[i]
        tensors = tuple((name, tuple(t.shape), t.dtype, t.detach().cpu().numpy().tobytes())
                        for name, t in itertools.chain(basis.named_parameters(),
                                                       basis.named_buffers()))
        return type(basis), repr(basis), tensors, self.neighbourhood_sizes[i]

    def _build_groups(self):
        groups: dict = {}
        for i in range(len(self.bases)):
            groups.setdefault(self._signature(i), []).append(i)
        self.groups = list(groups.values())
        order = [i for g in self.groups for i in g]
        inverse = torch.empty(len(order), dtype=torch.long)
        inverse[torch.tensor(order)] = torch.arange(len(order))
        self.register_buffer("inverse_order", inverse)
        for g, members in enumerate(self.groups):
            self.register_buffer(f"group_{g}_index", torch.tensor(members))

    def forward(self, E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features and jacobians for every agent.

        Parameters
        ----------
        E : tensor (B, N, K, n)
            Padded neighbourhood errors (``GraphOperators.gather_neighbourhood(e)``).

        Returns
        -------
        sigma : tensor (B, N, M)
            ``sigma_i(E_i)``, zero beyond ``M_i``.
        jacobian : tensor (B, N, M, K, n)
            ``d sigma_i / d e_k`` for each neighbourhood slot ``k`` (forward-mode autograd), zero
            beyond ``M_i`` and ``K_i``.
        """
        n, M, K = self.n_states, self.n_basis, self.max_neighbourhood
        B = E.shape[0]
        if len(self.groups) == 1:
            k_g, m_g = self.neighbourhood_sizes[0], self.n_basis_per_agent[0]
            sig, jac = value_and_jacobian(self.bases[0], E[:, :, :k_g, :].flatten(-2))
            return sig, jac.reshape(B, -1, m_g, k_g, n)
        sigmas, jacobians = [], []
        for g, members in enumerate(self.groups):
            k_g = self.neighbourhood_sizes[members[0]]
            m_g = self.n_basis_per_agent[members[0]]
            index = getattr(self, f"group_{g}_index")
            E_g = E[:, index, :k_g, :].reshape(B, len(members), k_g * n)
            sig, jac = value_and_jacobian(self.bases[members[0]], E_g)
            jac = jac.reshape(B, len(members), m_g, k_g, n)
            sigmas.append(nn.functional.pad(sig, (0, M - m_g)))
            jacobians.append(nn.functional.pad(jac, (0, 0, 0, K - k_g, 0, M - m_g)))
        sigma = torch.cat(sigmas, dim=1)[:, self.inverse_order]
        jacobian = torch.cat(jacobians, dim=1)[:, self.inverse_order]
        return sigma, jacobian


BASES = {"quadratic": QuadraticBasis}
