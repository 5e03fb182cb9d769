"""``around_state`` points: uniform draws around the current state, redrawn at every event."""

from __future__ import annotations

from . import PointSet, uniform_draw


class AroundStatePoints(PointSet):
    """``X^k = x(t) + s xi^k``, ``xi`` uniform in ``[-1, 1]``, redrawn at every extrapolation
    event keyed by its index, held across a step's stages (docs/method.md#extrapolation)."""

    follows_state = True
    redraws = True

    def offsets(self, scenario: int, index: int):
        return uniform_draw(self.seed, scenario, index, (self.n_points, self.n_agents, self.n_states))
