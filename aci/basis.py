"""Critic bases ``sigma_i(E_i)`` (paper eq. (V*NN)) and their evaluation over a network.

A basis is any ``nn.Module`` mapping the flattened neighbourhood error ``E_i`` of shape
(..., K_i * n) to features (..., M_i). The critic is linear in its weights, ``Vhat_i = Wc_i'
sigma_i(E_i)``; what computes ``sigma_i`` is free. The jacobians ``d sigma_i / d e_k`` come from
forward-mode autograd (:mod:`aci.autodiff`), never from hand-written derivatives.

:class:`NetworkBasis` evaluates the bases of all agents: agents whose basis modules compute the
same function (same class, neighbourhood size and tensors) are evaluated in one batched call; the
outputs are zero-padded to ``M = max_i M_i`` features and ``K`` neighbourhood slots. A basis
class may also stack agents whose bases differ (``QuadraticBasis.batched``): the whole network of
quadratic bases, of any neighbourhood sizes and with or without cross terms, is then one call.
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
        """``groups``: agents computing the same function; ``units``: what one call evaluates.

        A basis class with a ``batched(bases, neighbourhood_sizes, n_states)`` classmethod
        evaluates all its agents in one call, whatever their sizes (one unit per class); other
        classes get one unit per group of identical bases.
        """
        groups: dict = {}
        for i in range(len(self.bases)):
            groups.setdefault(self._signature(i), []).append(i)
        self.groups = list(groups.values())
        by_class: dict = {}
        for members in self.groups:
            by_class.setdefault(type(self.bases[members[0]]), []).append(members)
        units = []  # (module, members, K_u, M_u)
        for cls, class_groups in by_class.items():
            if hasattr(cls, "batched") and len(class_groups) > 1:
                members = sorted(i for g in class_groups for i in g)
                sizes = [self.neighbourhood_sizes[i] for i in members]
                module = cls.batched([self.bases[i] for i in members], sizes, self.n_states)
                units.append((module, members, max(sizes),
                              max(self.n_basis_per_agent[i] for i in members)))
            else:
                for members in class_groups:
                    units.append((self.bases[members[0]], members,
                                  self.neighbourhood_sizes[members[0]],
                                  self.n_basis_per_agent[members[0]]))
        self.unit_modules = nn.ModuleList([u[0] for u in units])
        self.unit_members = [u[1] for u in units]
        self.unit_slots = [u[2] for u in units]
        self.unit_features = [u[3] for u in units]
        order = [i for members in self.unit_members for i in members]
        inverse = torch.empty(len(order), dtype=torch.long)
        inverse[torch.tensor(order)] = torch.arange(len(order))
        self.register_buffer("inverse_order", inverse)
        for u, members in enumerate(self.unit_members):
            self.register_buffer(f"unit_{u}_index", torch.tensor(members))
        # One unit over all agents in order, reading every slot: no gather, pad or reorder.
        self.single_unit = (len(units) == 1 and order == list(range(len(self.bases)))
                            and self.unit_slots[0] == self.max_neighbourhood)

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
        if self.single_unit:
            sig, jac = value_and_jacobian(self.unit_modules[0], E.flatten(-2))
            return sig, jac.reshape(B, -1, M, K, n)
        sigmas, jacobians = [], []
        for u, members in enumerate(self.unit_members):
            k_u, m_u = self.unit_slots[u], self.unit_features[u]
            index = getattr(self, f"unit_{u}_index")
            E_u = E[:, index, :k_u, :].reshape(B, len(members), k_u * n)
            sig, jac = value_and_jacobian(self.unit_modules[u], E_u)
            jac = jac.reshape(B, len(members), m_u, k_u, n)
            sigmas.append(nn.functional.pad(sig, (0, M - m_u)))
            jacobians.append(nn.functional.pad(jac, (0, 0, 0, K - k_u, 0, M - m_u)))
        if len(sigmas) == 1:
            sigma, jacobian = sigmas[0], jacobians[0]
        else:
            sigma, jacobian = torch.cat(sigmas, dim=1), torch.cat(jacobians, dim=1)
        return sigma[:, self.inverse_order], jacobian[:, self.inverse_order]


BASES = {"quadratic": QuadraticBasis}
