"""Point sets of Bellman-error extrapolation (docs/method.md#extrapolation): one class per file.

A point set gives, per scenario and draw index, offsets ``xi`` (P, N, n) in ``[-1, 1]``; the
hypothetical network states are ``X^k = s xi^k`` (``follows_state`` False) or
``X^k = x(t) + s xi^k`` (True), ``s`` the box. ``redraws`` says whether the extrapolation event
draws new offsets (keyed by the redraw index) or keeps the first. :data:`aci.extrapolation.POINT_SETS`
registers each file (docs/architecture.md#add-a-point-set).
"""

from __future__ import annotations

import numpy as np


class PointSet:
    """The contract of a point set; subclass it in ``aci/points/NAME.py``.

    Parameters
    ----------
    n_points, n_agents, n_states : int
        ``P``, ``N`` and ``n``.
    seed : int
        Keys random draws with the scenario and the draw index.
    """

    follows_state: bool = False
    """``X^k = x(t) + s xi^k`` (True) or ``X^k = s xi^k`` (False)."""
    redraws: bool = False
    """New offsets at every extrapolation event (True), or the first draw for the whole run."""

    def __init__(self, n_points: int, n_agents: int, n_states: int, seed: int = 0):
        self.check(n_points, n_agents * n_states)
        self.n_points, self.n_agents, self.n_states, self.seed = n_points, n_agents, n_states, seed

    @classmethod
    def check(cls, n_points: int, n_components: int) -> None:
        """Raise ValueError (the message is reported under ``extrapolation.n_points``) when
        ``n_points`` cannot be this set's size for a network state of ``n_components``."""

    def offsets(self, scenario: int, index: int) -> np.ndarray:
        """``xi`` (P, N, n) for ``scenario`` at draw ``index`` (0: the first draw)."""
        raise NotImplementedError


def uniform_draw(seed: int, scenario: int, index: int, shape) -> np.ndarray:
    """Uniform in ``[-1, 1]``, keyed by ``(seed, scenario, index)``: the same numbers on every
    machine and every resume."""
    return np.random.default_rng([seed, int(scenario), int(index)]).uniform(-1.0, 1.0, size=shape)
