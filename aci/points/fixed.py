"""``fixed`` points: one uniform draw in the box around the origin, kept for the whole run."""

from __future__ import annotations

from . import PointSet, uniform_draw


class FixedPoints(PointSet):
    """``X^k = s xi^k``, ``xi`` uniform in ``[-1, 1]`` drawn once (docs/method.md#extrapolation)."""

    def offsets(self, scenario: int, index: int):
        return uniform_draw(self.seed, scenario, index, (self.n_points, self.n_agents, self.n_states))
