"""``split_rk4``: Strang splitting of the exact critic flow and RK4 (:class:`aci.split.SplitRK4`)."""

from __future__ import annotations

from ..multistep import dense_tree
from ..split import SplitRK4, as_time
from . import Method


class SplitRK4Method(SplitRK4, Method):
    """:class:`~aci.split.SplitRK4` as an integration method: second order, stable for the stiff
    critic at any step (no stability interval).

    Its carry is ``(state, rate, aux)``: the split state and the evaluation that the next step
    starts from (``cache`` is ``(rate, aux)``, from :meth:`~aci.split.SplitRK4.start` when none
    is carried).
    """

    many_steps = True
    state_stages = 4  # every component but the critic, the states among them, by classic RK4

    def split_state(self, y):
        return self._split_state(y)

    def merge_state(self, state):
        return self._merge_state(state)

    def one_step(self, t, h, carry):
        state, rate, aux = carry
        return self.step(t, state, h, rate, aux)

    def march(self, state, k0: int, n_steps: int, h: float, cache, multistep):
        like = state[0] if isinstance(state, tuple) else state
        rate, aux = self.start(as_time(k0 * h, like=like), state) if cache is None else cache
        if multistep is not None:
            state, rate, aux = multistep(k0, n_steps, h, (state, rate, aux))
            return state, (rate, aux)
        # row-major, as the compiled step returns them: the guards that steady_state keeps
        # tell compiled versions apart, so a state whose strides no earlier call had (a
        # critic sliced out of the flat state after an eager event) must not reach it
        state, rate, aux = dense_tree((state, rate, aux))
        for k in range(k0, k0 + n_steps):
            # the configured step itself, not a difference of times: that float differs in
            # its last bits from step to step, and torch.compile would recompile for each
            state, rate, aux = self._step(as_time(k * h, like=like), state, h, rate, aux)
        return state, (rate, aux)

