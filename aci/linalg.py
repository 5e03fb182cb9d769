"""Matrix functions that stay total inside a step: a non-finite matrix gives NaN, never an error.

When a run diverges inside a step, non-finite values reach ``eigh``, the spectral norm (an SVD)
or ``solve``, and LAPACK raises (``linalg.svd: ... non-finite values``, ``linalg.eigh ... failed
to converge``) or, for ``eigh``, may return finite nonsense. The run loop then never sees the
state that diverged. These wrappers evaluate a finite stand-in (the identity) for every matrix
with a non-finite entry and put NaN in its results, so the NaN reaches the state and the
divergence check names the agent and the quantity (:func:`aci.solver.diverged_rows`).

A finite matrix goes through the same LAPACK call on the same values (batched matrices are
factorised one by one), so its results are bitwise those of the plain ``torch.linalg`` call.
Branch-free: they run inside compiled steps.
"""

from __future__ import annotations

import torch


def _finite_stand_in(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A', finite)``: ``finite`` (...) marks the matrices of ``A`` (..., k, k) with only
    finite entries; ``A'`` is ``A`` there and the identity elsewhere."""
    finite = torch.isfinite(A).all(-1).all(-1)
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    return torch.where(finite[..., None, None], A, eye), finite


def _nan_where_not(finite: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """``value`` (finite.shape + (...)) with NaN in the entries of the non-finite matrices."""
    mask = finite.reshape(*finite.shape, *([1] * (value.ndim - finite.ndim)))
    return torch.where(mask, value, torch.full_like(value, float("nan")))


def eigvalsh(A: torch.Tensor) -> torch.Tensor:
    """``torch.linalg.eigvalsh(A)`` (..., k), ascending; NaN for a non-finite matrix."""
    safe, finite = _finite_stand_in(A)
    return _nan_where_not(finite, torch.linalg.eigvalsh(safe))


def eigh(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.linalg.eigh(A)``: eigenvalues (..., k) and eigenvectors (..., k, k); NaN for a
    non-finite matrix."""
    safe, finite = _finite_stand_in(A)
    values, vectors = torch.linalg.eigh(safe)
    return _nan_where_not(finite, values), _nan_where_not(finite, vectors)


def spectral_norm(A: torch.Tensor) -> torch.Tensor:
    """``torch.linalg.matrix_norm(A, ord=2)`` (...), the largest singular value; NaN for a
    non-finite matrix."""
    safe, finite = _finite_stand_in(A)
    return _nan_where_not(finite, torch.linalg.matrix_norm(safe, ord=2))


def solve(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``torch.linalg.solve(A, B)`` for ``A`` (..., k, k), ``B`` (..., k, r); NaN for a
    non-finite ``A``. (A non-finite ``B`` gives non-finite entries by itself.)"""
    safe, finite = _finite_stand_in(A)
    return _nan_where_not(finite, torch.linalg.solve(safe, B))
