"""``grid`` points: the authors' regular grid on the box around the origin (docs/method.md#extrapolation)."""

from __future__ import annotations

import numpy as np

from . import PointSet


def grid_nodes(n_points: int, n_components: int) -> int:
    """``g`` with ``g^n_components = n_points``, ``g >= 2``: the grid's nodes per component.

    Raises ValueError, naming the nearest valid counts, when ``n_points`` is not such a power.
    """
    g = max(2, round(n_points ** (1.0 / n_components)))
    if g ** n_components != n_points:
        below, above = max(2, g - 1) ** n_components, (g + 1) ** n_components
        raise ValueError(f"grid points need n_points = g^{n_components} (g nodes in each of the "
                         f"{n_components} components of the network state, g >= 2), got {n_points}; "
                         f"e.g. {below}, {g ** n_components} or {above}")
    return g


class GridPoints(PointSet):
    """``X^k = s xi^k`` with ``xi`` every node of a grid of ``g`` nodes on ``[-1, 1]`` in each of
    the ``N n`` components (``P = g^(N n)``), whatever the key (e.g. the authors' 5 x 5 on
    ``[-2, 2]^2`` for one agent: ``n_points: 25``, ``box: 2``)."""

    @classmethod
    def check(cls, n_points: int, n_components: int) -> None:
        grid_nodes(n_points, n_components)

    def offsets(self, scenario: int, index: int):
        nodes = np.linspace(-1.0, 1.0, grid_nodes(self.n_points, self.n_agents * self.n_states))
        # every combination of the N n components, the network state flattened agent by agent
        xi = np.stack(np.meshgrid(*[nodes] * (self.n_agents * self.n_states), indexing="ij"), -1)
        return xi.reshape(self.n_points, self.n_agents, self.n_states)
