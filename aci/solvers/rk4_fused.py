"""``rk4_fused``: torchdiffeq's ``rk4`` (the 3/8 rule) as one step function, compiled whole."""

from __future__ import annotations

from ..compiling import compiled
from ..multistep import dense
from ..split import as_time, march
from . import Method

_ONE_THIRD, _TWO_THIRDS = 1 / 3, 2 / 3  # torchdiffeq's constants, for the same rounding


class FusedRK4(Method):
    """torchdiffeq's ``rk4`` (the 3/8 rule, fourth order) as one step function.

    The same arithmetic as ``torchdiffeq._impl.rk_common.rk4_alt_step_func``, stage for stage, so
    the two agree to rounding (tests/test_solver.py). What differs is the cost: torchdiffeq runs
    each step's bookkeeping in Python and compiles only the right-hand side, four calls a step;
    here the whole step is one function, so ``torch.compile`` fuses the four stages into one call.
    At RK4's accurate step for the paper's gains (2.5e-5, 1.2 M steps for 30 s) that overhead is
    most of the cost. Its carry is the flat state ``y``.
    """

    order = 4
    stability_interval = 2.7853
    state_stages = 4
    many_steps = True

    def __init__(self, rhs, *, compile: bool = False):
        self.rhs = rhs
        self._step = compiled(self.step) if compile else self.step

    def step(self, t, y, h: float):
        """One step of size ``h`` from ``y`` at time ``t`` (a 0-d tensor)."""
        f = self.rhs
        k1 = f(t, y)
        k2 = f(t + h * _ONE_THIRD, y + h * k1 * _ONE_THIRD)
        k3 = f(t + h * _TWO_THIRDS, y + h * (k2 - k1 * _ONE_THIRD))
        k4 = f(t + h, y + h * (k1 - k2 + k3))
        return y + (k1 + 3 * (k2 + k3) + k4) * h * 0.125

    def integrate(self, t0, y, h, n_steps):
        """Advance ``y`` from ``t0`` by ``n_steps`` steps of size ``h`` (no events)."""
        return march(self._step, t0, y, h, n_steps, like=y)

    def one_step(self, t, h, carry):
        return self.step(t, carry, h)

    def march(self, state, k0: int, n_steps: int, h: float, cache, multistep):
        if multistep is not None:
            return multistep(k0, n_steps, h, state), None
        state = dense(state)
        for k in range(k0, k0 + n_steps):
            state = self._step(as_time(k * h, like=state), state, h)
        return state, None
