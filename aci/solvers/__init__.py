"""Integration methods of the closed loop: one class per file, registered in :data:`aci.solver.METHODS`.

:class:`aci.solver.Integrator` owns the step grid and the discrete events; a method owns what
happens between two events: ``n`` steps of size ``h`` from the step ``k0``
(docs/architecture.md#add-a-solver-method).
"""

from __future__ import annotations


class Method:
    """The contract of an integration method; subclass it in ``aci/solvers/NAME.py``.

    The :class:`~aci.solver.Integrator` makes one per integrator, as
    ``Class(loop, compile=compile)``, with ``loop`` the closed loop (``loop(t, y)`` is the
    right-hand side, (B, D) -> (B, D)). Between two events it calls :meth:`march`; around the
    events and at the ends of :meth:`~aci.solver.Integrator.advance` it converts between the
    flat state ``y`` (B, D) and the method's own state with :meth:`split_state` and
    :meth:`merge_state`.
    """

    order: int = 1
    """The method's order of accuracy in the step."""
    stability_interval: float | None = None
    """The length of the method's stability interval on the negative real axis (a linear mode of
    rate ``lambda`` stays stable only if ``h lambda`` is at most this), for ``aci.check``'s
    stiffness warning; ``None``: no warning (a method that integrates the stiff critic exactly)."""
    state_stages: int | None = None
    """``s`` where the agents' states ``x`` are integrated by an explicit ``s``-stage method of
    order ``s <= 4``: a linear mode of the closed loop with eigenvalue ``lambda`` is multiplied
    at each step by ``R(h lambda) = sum_{k <= s} (h lambda)^k / k!``, and grows where
    ``|R| > 1`` (``aci.check``'s warning on the start's linearised loop,
    :func:`aci.check.largest_stable_step`); ``None``: no such warning."""
    many_steps: bool = False
    """Whether the compiled integrator may run the steps between two events as one compiled call
    (:class:`aci.multistep.MultiStep` around :meth:`one_step`)."""

    def split_state(self, y):
        """The method's state from the flat state ``y`` (B, D) (default: ``y`` itself)."""
        return y

    def merge_state(self, state):
        """The flat state (B, D) from the method's state (default: ``state`` itself)."""
        return state

    def march(self, state, k0: int, n_steps: int, h: float, cache, multistep):
        """``(state, cache)`` after the steps ``k = k0 .. k0 + n_steps - 1``, step ``k`` at
        ``t = k h``.

        ``cache``: what the last call returned for this state (``None``: start afresh; return
        ``None`` when the method carries nothing). ``multistep``: the
        :class:`~aci.multistep.MultiStep` of :meth:`one_step` to run the steps through, or
        ``None`` (eager, not compiled, or gradients on).
        """
        raise NotImplementedError

    def one_step(self, t, h, carry):
        """One step as :class:`~aci.multistep.MultiStep` takes it (``many_steps`` methods):
        ``t``, ``h`` 0-d tensors, ``carry`` a pytree of tensors; returns the next carry."""
        raise NotImplementedError
