"""``seed``: section 4's least-squares law with forgetting, the points' term added."""

from __future__ import annotations

from . import GainLaw


class Seed(GainLaw):
    """``gamma' = eta_c lambda gamma - gamma [eta_c omega omega' / rho + (eta_c2 / P) sum_k
    omega^k omega^k' / rho^k] gamma``: unbounded (the gain reset keeps it in check)."""

    @staticmethod
    def coefficients(critic):
        return critic.eta_c, critic.eta_c2, critic.eta_c * critic.forgetting
