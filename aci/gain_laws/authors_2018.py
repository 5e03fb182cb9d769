"""``authors_2018``: the authors' network code: rho^2, rate beta, the points' mean inside, no gain factors."""

from __future__ import annotations

import torch

from . import GainLaw


class Authors2018(GainLaw):
    """``gamma' = beta gamma - gamma (omega omega' / rho^2) gamma - (1/P) sum_k gamma
    (omega^k omega^k' / (rho^k)^2) gamma``, frozen while ``||gamma|| > gamma_bar``."""

    squared = bounded = True

    @staticmethod
    def coefficients(critic):
        one = torch.ones_like(critic.eta_c)
        return one, one, critic.beta
