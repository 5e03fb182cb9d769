r"""Critic gain laws of extrapolation's ``flow`` update: one class per file, registered in :data:`aci.critic.GAIN_LAWS`.

A law sets agent ``i``'s gain rate in the family (docs/method.md#extrapolation)::

    gamma' = g gamma - gamma [a omega omega' / rho^p + (b / P) sum_k omega^k omega^k' / (rho^k)^p] gamma

with ``rho = 1 + nu omega' gamma omega`` (and ``rho^k`` at the point ``k``), and, for a bounded law,
``gamma' = 0`` while ``||gamma||_2 > gamma_bar``. The critic's weights follow the same
``Wc' = -gamma [eta_c omega delta / rho + (eta_c2 / P) sum_k omega^k delta^k / rho^k]`` under
every law (:meth:`aci.critic.Critic.extrapolated_derivatives`). Agents may follow different laws.
"""

from __future__ import annotations

from ..values import ConfigError


class GainLaw:
    """The contract of a gain law; subclass it in ``aci/gain_laws/NAME.py``.

    The law's coefficients are computed inside the compiled right-hand side, from the critic's
    per-agent gains (buffers of shape (N,): ``eta_c``, ``eta_c2``, ``nu``, ``forgetting`` (the
    paper's ``lambda``), ``beta``, ``gamma_bar``), with torch operations.
    """

    squared: bool = False
    """``p = 2``: the collapse terms normalised by ``rho^2`` (else ``p = 1``, by ``rho``)."""
    bounded: bool = False
    """The gain freezes (``gamma' = 0``) while its spectral norm exceeds ``gamma_bar``."""

    @staticmethod
    def coefficients(critic):
        """``(a, b, g)``, each (N,) or broadcastable to it: the scales of the own and of the
        points' collapse terms, and the growth rate (module docstring)."""
        raise NotImplementedError

    @classmethod
    def check(cls, name: str, critic_cfg, where: str) -> None:
        """Raise :class:`~aci.values.ConfigError` when agent ``where``'s (``agents.i``) critic
        section cannot use this law (named ``name``). A bounded law needs no gain reset."""
        if cls.bounded and critic_cfg.reset_floor > 0:
            raise ConfigError(f"{where}.critic.reset_floor: the {name} gain law is bounded by "
                              f"gamma_bar and needs no reset; set reset_floor: 0 (got "
                              f"{critic_cfg.reset_floor:g})")
