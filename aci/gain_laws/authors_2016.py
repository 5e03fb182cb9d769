"""``authors_2016``: the authors' single-agent code: rho^2, rate beta, no points' term, no gain factor."""

from __future__ import annotations

import torch

from . import GainLaw


class Authors2016(GainLaw):
    """``gamma' = beta gamma - gamma (omega omega' / rho^2) gamma``, frozen while
    ``||gamma|| > gamma_bar``."""

    squared = bounded = True

    @staticmethod
    def coefficients(critic):
        return torch.ones_like(critic.eta_c), torch.zeros_like(critic.eta_c2), critic.beta
