"""``scaled_forgetting``: the specification's first line (not the authors' code): rho^2, rate beta, eta factors."""

from __future__ import annotations

from . import GainLaw


class ScaledForgetting(GainLaw):
    """``gamma' = beta gamma - gamma [eta_c omega omega' / rho^2 + (eta_c2 / P) sum_k
    omega^k omega^k' / (rho^k)^2] gamma``, frozen while ``||gamma|| > gamma_bar``."""

    squared = bounded = True

    @staticmethod
    def coefficients(critic):
        return critic.eta_c, critic.eta_c2, critic.beta
