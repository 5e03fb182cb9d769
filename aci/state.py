"""Layout of the closed loop's ODE state in one flat tensor.

The state of a batch of ``B`` scenarios is a tensor (B, D). It is the concatenation, component by
component, of per-scenario tensors whose leading axis is the agent axis ``N``::

    x (N, n) | <identifier components> | critic_weights (N, M) | critic_gain (N, M, M)
             | actor_weights (N, M) | cost (N,)

where the identifier's components are those of its ``state_shapes`` (for the DNN identifier:
``xhat (N, n)``, ``identifier_W (N, M_f+1, n)``, ``identifier_V (N, n, M_f)``, ``rise_v (N, n)``,
``xtilde0 (N, n)``). ``critic_gain`` is there only where the critic flows
(:attr:`aci.closed_loop.ClosedLoop.carries_gain`): extrapolation's ``evaluation`` update sets the
critic by least squares and never moves ``gamma`` from ``gamma(0)``, so it carries none.
Extrapolation appends ``extrapolation_offsets`` (N, P, n); messages (:mod:`aci.channels`) append
each agent's views ``view_x``, ``view_fhat`` (N, N, n), under extrapolation ``view_actor``
(N, N, M), ``view_stamp``, ``channel_alive``, ``channel_attempts``, ``channel_delivered`` (N, N)
(receiver, then the agent held or the sender) and with a delay ``channel_buffer``
(N, d, N, 2 n [+ M] + 1) (sender, slot, agent held).
:class:`StateLayout` converts between the flat tensor and a dict of views.
"""

from __future__ import annotations

import math

import torch


class StateLayout:
    """Named, shaped slices of the flat state (B, D)."""

    def __init__(self, n_agents: int, shapes: dict[str, tuple[int, ...]]):
        self.n_agents = n_agents
        self.shapes = {k: (n_agents, *v) for k, v in shapes.items()}
        self.slices = {}
        start = 0
        for name, shape in self.shapes.items():
            size = math.prod(shape)
            self.slices[name] = slice(start, start + size)
            start += size
        self.size = start

    def unpack(self, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, D) -> {name: (B, *shape)} views."""
        return {name: y[:, s].reshape(y.shape[0], *self.shapes[name])
                for name, s in self.slices.items()}

    def pack(self, parts: dict[str, torch.Tensor]) -> torch.Tensor:
        """{name: (B, *shape)} -> (B, D); every component must be given."""
        missing = set(self.shapes) - set(parts)
        if missing:
            raise KeyError(f"missing state components: {sorted(missing)}")
        B = next(iter(parts.values())).shape[0]
        return torch.cat([parts[name].reshape(B, -1) for name in self.shapes], dim=1)

    def __contains__(self, name: str) -> bool:
        return name in self.shapes
