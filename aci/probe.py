"""Probing signals added to the applied input for persistence of excitation (paper Sec. VI).

The paper asks for "an exponentially decreasing probing signal" and gives no formula. The signal
of public re-implementations of the single-agent ACI (docs/method.md#five-agent-network) is

``n(t) = sin(t)^2 cos(t) + sin(2t)^2 cos(0.1t) + sin(-1.2t)^2 cos(0.5t) + sin(t)^5``.

Here agent ``i`` receives ``amplitude_i * exp(-decay * t) * n(t + shift * i)`` on every input
channel while ``t < off_after``, and zero afterwards.
"""

from __future__ import annotations

import torch
from torch import nn


def sum_of_sines(t: torch.Tensor) -> torch.Tensor:
    """``n(t)`` of docs/method.md#five-agent-network."""
    return (torch.sin(t) ** 2 * torch.cos(t) + torch.sin(2 * t) ** 2 * torch.cos(0.1 * t)
            + torch.sin(-1.2 * t) ** 2 * torch.cos(0.5 * t) + torch.sin(t) ** 5)


class Probe(nn.Module):
    """``probe_i(t)`` (N, m) for all agents."""

    def __init__(self, n_agents: int, n_inputs: int, *, amplitude=1.0,
                 decay: float = 0.0, off_after: float = float("inf"), shift: float = 0.0,
                 dtype=torch.float64):
        super().__init__()
        self.n_inputs = n_inputs
        self.decay, self.off_after = decay, off_after
        amplitude = torch.as_tensor(amplitude, dtype=dtype)
        self.register_buffer("amplitude", amplitude.expand(n_agents).clone()
                             if amplitude.ndim == 0 else amplitude)
        self.register_buffer("shifts", shift * torch.arange(1, n_agents + 1, dtype=dtype))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` of any shape (a scalar, or one time per scenario) -> (*t.shape, N, m)."""
        t = torch.as_tensor(t, dtype=self.shifts.dtype, device=self.shifts.device)[..., None]
        value = self.amplitude * torch.exp(-self.decay * t) * sum_of_sines(t + self.shifts)
        value = torch.where(t < self.off_after, value, torch.zeros_like(value))
        return value[..., None].expand(*value.shape, self.n_inputs)
