"""User basis classes for the tests, given in configs as ``kind: "user_basis:Class"``.

:class:`LogCosh` is the README's example ("Writing your own basis"), verbatim: each feature is
smooth, even and ~ (a_m' E)^2 / 2 near 0, so it vanishes with its gradient at the origin and ACI
uses it as it is.
"""

import torch
from torch import nn


class LogCosh(nn.Module):
    """sigma_m(E) = log cosh(a_m' E) for fixed random directions a_m."""

    def __init__(self, n_blocks, n_states, *, n_features=8, seed=0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        a = torch.randn(n_features, n_blocks * n_states, generator=gen, dtype=torch.float64)
        self.register_buffer("directions", a)  # a buffer: fixed during the run

    def forward(self, E):  # (..., K_i * n) -> (..., n_features)
        return torch.log(torch.cosh(E @ self.directions.T))


class GaussianBumps(nn.Module):
    """``exp(-||E - c_m||^2 / 2)``: neither zero nor flat at the origin, so ACI centres it."""

    def __init__(self, n_blocks, n_states, *, n_features=5):
        super().__init__()
        gen = torch.Generator().manual_seed(1)
        self.register_buffer("centres", torch.randn(n_features, n_blocks * n_states, generator=gen,
                                                    dtype=torch.float64))

    def forward(self, E):
        d = E[..., None, :] - self.centres
        return torch.exp(-0.5 * (d * d).sum(-1))


class NotAModule:
    """Not an ``nn.Module``: rejected."""

    def __init__(self, n_blocks, n_states):
        pass


class BatchMixing(nn.Module):
    """Normalises over the batch: not row-wise, rejected."""

    def __init__(self, n_blocks, n_states):
        super().__init__()

    def forward(self, E):
        sq = E * E
        return sq / (1 + sq.mean(dim=tuple(range(sq.ndim - 1)), keepdim=True)) if sq.ndim > 1 else sq / (1 + sq)


class Duplicated(nn.Module):
    """The same square twice: linearly dependent features, rejected."""

    def __init__(self, n_blocks, n_states):
        super().__init__()

    def forward(self, E):
        return torch.stack([E[..., 0] ** 2, E[..., 0] ** 2, E[..., 1] ** 2], dim=-1)
