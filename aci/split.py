r"""A stiffness-aware integrator: Strang splitting of the exact critic flow and RK4.

The stiff part
--------------
Hold everything but the critic fixed. Then the regressor ``omega`` and the cost ``r`` are
constants (they depend on ``x``, the identifier and ``Wa``, not on ``Wc`` or ``gamma``), and per
agent, with ``c = eta_c`` (docs/method.md#critic-and-actor)::

    Wc'    = -c gamma omega (r + Wc' omega) / (1 + nu omega' gamma omega)
    gamma' =  c lambda gamma - c gamma omega omega' gamma / (1 + nu omega' gamma omega)

Its rate along ``omega`` reaches ``c / nu`` (40,000 /s for the paper's agent 1), which is what
makes explicit RK4 need ``dt ~ 5e-5``. For ``lambda = 0`` the flow has a closed form. With
``P = gamma^{-1}``, ``P' = c omega omega' / (1 + nu s)`` with ``s = omega' gamma omega``, so
``P(t) = P0 + alpha(t) omega omega'`` and, by Sherman-Morrison, with ``g0 = gamma0 omega`` and
``s0 = omega' g0``::

    gamma(t) = gamma0 - alpha / (1 + alpha s0) g0 g0'          s(t) = s0 / (1 + alpha s0)

``gamma omega = g0 / (1 + alpha s0)`` keeps its direction, so ``Wc = Wc0 + kappa g0``; the Bellman
error ``delta = r + Wc' omega`` obeys ``d delta / d alpha = -s0 delta / (1 + alpha s0)``, hence::

    delta(t) = delta0 / (1 + alpha s0)        Wc(t) = Wc0 - delta0 alpha / (1 + alpha s0) g0

and ``alpha' = c (1 + alpha s0) / (1 + alpha s0 + nu s0)`` integrates to the scalar equation
``alpha + nu log(1 + alpha s0) = c t``. In ``q = log(1 + alpha s0)`` it reads
``H(q) = expm1(q) + nu s0 q - c t s0 = 0``, convex and increasing; Newton's method started at the
upper bound ``q0 = min(log1p(c t s0), c t / nu)`` converges monotonically, and then
``alpha = c t - nu q``. Its error obeys ``e_{k+1} <= e_k^2 / 2`` (``H'' <= H'`` between the root
and the iterate); :data:`NEWTON_ITERATIONS` = 8 reach the root to rounding for ``c t s0`` and
``nu s0`` anywhere in ``[1e-12, 1e12]`` (7 suffice there; tests/test_split.py checks it against
bisection). No matrix is inverted, ``gamma`` stays positive definite for any ``t``
(``s(t) > 0``) and ``|delta|`` only shrinks: the update is stable for any step.

The forgetting term ``c lambda gamma`` is non-stiff (rate ``c lambda``); it is split off inside
the critic flow as ``gamma <- exp(c lambda t / 2) gamma`` before and after the least-squares flow
(Strang), which is exact when ``lambda = 0``.

The scheme
----------
With ``A`` the critic flow and ``B`` the rest of the closed loop (RK4, critic frozen), one step is
Strang's ``y <- A(h/2) B(h) A(h/2) y``. It is second order in ``h`` (the splitting error is
``O(h^3)`` per step; the exact ``A`` and fourth-order ``B`` add nothing lower). The identifier's
RISE loop (eigenvalues near ``-300 +/- 300i``) stays inside RK4's region at ``h = 1e-3``
(``|h lambda| ~ 0.42``). ``A`` changes neither ``omega`` nor ``r``, so the evaluation that gives
them at the end of a step is also the next step's first RK4 stage once the actor's rate is
refreshed for the new ``Wc``: a step costs four right-hand-side evaluations, like RK4 alone.

Everything is written in torch with a fixed number of Newton iterations, so gradients flow
through the scheme.
"""

from __future__ import annotations

import torch

from .compiling import compiled

NEWTON_ITERATIONS = 8
"""Newton steps on ``H(q) = 0`` (module docstring): 7 reach rounding over 24 decades of inputs."""


def log_growth(ct, s0, nu):
    """``q = log(1 + alpha s0)``: the root of ``H(q) = expm1(q) + nu s0 q - c t s0`` (module docstring).

    ``ct = c t`` and ``nu`` (N,) or broadcastable, ``s0 >= 0`` (B, N). Newton's method from the
    upper bound ``min(log1p(c t s0), c t / nu)``, :data:`NEWTON_ITERATIONS` steps.
    """
    q = torch.minimum(torch.log1p(ct * s0), ct / nu)
    for _ in range(NEWTON_ITERATIONS):
        # H' = exp(q) + nu s0 from the same expm1: one transcendental per step, not two
        em1 = torch.expm1(q)
        q = q - (em1 + nu * s0 * q - ct * s0) / (em1 + 1 + nu * s0)
    return q


def _least_squares_flow(weights, gain, omega, r, h, eta_c, nu):
    """Exact ``lambda = 0`` critic flow over ``h``; shapes (B, N, M), (B, N, M, M), (B, N, M), (B, N)."""
    g0 = (gain @ omega[..., None])[..., 0]
    s0 = (omega * g0).sum(-1).clamp_min(0.0)
    delta0 = r + (weights * omega).sum(-1)
    ct = eta_c * h
    q = log_growth(ct, s0, nu)
    alpha = ct - nu * q
    shrink = alpha * torch.exp(-q)  # alpha / (1 + alpha s0)
    new_weights = weights - (delta0 * shrink)[..., None] * g0
    new_gain = gain - shrink[..., None, None] * (g0[..., :, None] * g0[..., None, :])
    return new_weights, new_gain


def critic_flow(weights, gain, omega, r, h, *, eta_c, nu, forgetting):
    """The critic's flow over time ``h`` with ``omega`` and ``r`` held (module docstring).

    ``eta_c``, ``nu``, ``forgetting`` are per agent (N,). Exact for ``forgetting = 0`` (pass
    ``None`` when every agent's is 0, which keeps the step free of data-dependent branches);
    otherwise the forgetting factor is split off symmetrically (second order).
    """
    if forgetting is not None:
        half = torch.exp(0.5 * eta_c * forgetting * h)[:, None, None]
        gain = gain * half
        weights, gain = _least_squares_flow(weights, gain, omega, r, h, eta_c, nu)
        return weights, gain * half
    return _least_squares_flow(weights, gain, omega, r, h, eta_c, nu)


class SplitProblem:
    """What :class:`SplitRK4` needs of a problem ``y' = A(y; aux) + B(t, y)``.

    - ``nonstiff(t, y) -> (rate, aux)``: ``B(t, y)`` and whatever the stiff flow needs (for the
      closed loop: ``omega`` and ``r``), which must not depend on the stiff components;
    - ``stiff(y, aux, h) -> y``: the flow of ``A`` over ``h`` with ``aux`` held;
    - ``refresh(rate, aux, y) -> rate``: ``B`` at ``y`` from a rate computed before the stiff
      components changed to their values in ``y`` (identity when ``B`` ignores them);
    - ``advance(y, rate, h) -> y``: ``y`` moved by ``h * rate`` along ``B`` (default
      ``y + h * rate``). A problem whose ``B`` leaves the stiff components alone may keep them
      apart: ``rate`` then covers only the rest, and the Runge-Kutta stages never touch them;
    - ``split_state(y)`` / ``merge_state(state)``: from the caller's ``y`` to the state the
      other methods take and back (default: ``y`` itself).
    """

    def nonstiff(self, t, y):  # pragma: no cover - protocol
        raise NotImplementedError

    def stiff(self, y, aux, h):  # pragma: no cover - protocol
        raise NotImplementedError

    def refresh(self, rate, aux, y):
        return rate

    def advance(self, y, rate, h):
        return y + h * rate

    def split_state(self, y):
        return y

    def merge_state(self, state):
        return state


def _method(problem, name):
    """``problem.name``, or :class:`SplitProblem`'s default for a problem that lacks it."""
    bound = getattr(problem, name, None)
    if bound is not None:
        return bound
    return getattr(SplitProblem, name).__get__(problem)


class SplitRK4:
    """Strang splitting: the exact stiff flow ``A`` and classic RK4 for the rest ``B``.

    A step is ``A(h/2) B(h) A(h/2)``: second order. ``problem`` follows :class:`SplitProblem`
    (:class:`~aci.closed_loop.ClosedLoop` does). With ``compile`` the step goes through
    ``torch.compile``. :meth:`start` stays eager: one evaluation per run (and per event that
    changes the rates) costs ~1 ms, its compile ~8 s on a fresh cache
    (docs/results/performance.md#cold-start).

    The evaluation at the end of a step, ``B`` at ``(t + h, y)`` before the last half of ``A``,
    gives the data of that half (``A`` changes neither ``omega`` nor ``r``), and, once
    ``refresh`` has updated the part that reads the stiff components, the next step's first
    stage: so a step costs four evaluations, like RK4. :meth:`step` takes that evaluation from
    the step before (or from :meth:`start`) and returns the one it ends with. Whatever changes
    the state between two steps in a way the rate depends on (an event, a freeze, a resume) must
    start again from :meth:`start`.
    """

    order = 2

    def __init__(self, problem, *, compile: bool = False):
        self.problem = problem
        self._advance = _method(problem, "advance")
        self._refresh = _method(problem, "refresh")
        self._split_state = _method(problem, "split_state")
        self._merge_state = _method(problem, "merge_state")
        self._step = compiled(self.step) if compile else self.step

    def start(self, t, y):
        """``(rate, aux)`` of ``B`` at ``(t, y)``: what the first of a run of :meth:`step` needs."""
        return self.problem.nonstiff(t, y)

    def step(self, t, y, h: float, rate, aux):
        """One step of size ``h`` from ``y`` (in the problem's split state) at time ``t``.

        ``rate, aux``: ``B`` at ``(t, y)`` as :meth:`start` gives it, or as the previous step
        returned it (evaluated before that step's last stiff half). Returns ``(y, rate, aux)`` at
        ``t + h``.
        """
        p, advance = self.problem, self._advance
        y = p.stiff(y, aux, 0.5 * h)
        k1 = self._refresh(rate, aux, y)
        k2, _ = p.nonstiff(t + 0.5 * h, advance(y, k1, 0.5 * h))
        k3, _ = p.nonstiff(t + 0.5 * h, advance(y, k2, 0.5 * h))
        k4, _ = p.nonstiff(t + h, advance(y, k3, h))
        y = advance(y, k1 + 2 * k2 + 2 * k3 + k4, h / 6.0)
        rate, aux = p.nonstiff(t + h, y)
        return p.stiff(y, aux, 0.5 * h), rate, aux

    def integrate(self, t0, y, h, n_steps):
        """Advance ``y`` from ``t0`` by ``n_steps`` steps of size ``h`` (no events)."""
        t0 = as_time(t0, like=y)
        state = self._split_state(y)
        rate, aux = self.start(t0, state)
        for k in range(n_steps):
            state, rate, aux = self._step(t0 + k * h, state, h, rate, aux)
        return self._merge_state(state)


def as_time(t0, *, like: torch.Tensor) -> torch.Tensor:
    """``t0`` (float or 0-d tensor) as a 0-d tensor of ``like``'s dtype and device, made there:
    no host-to-device copy (and no synchronisation) on a GPU."""
    if torch.is_tensor(t0):
        return t0.to(dtype=like.dtype, device=like.device)
    return torch.full((), t0, dtype=like.dtype, device=like.device)


def march(step, t0, state, h: float, n_steps: int, *, like: torch.Tensor):
    """``state`` after ``n_steps`` calls ``state = step(t0 + k h, state, h)``, ``k = 0, 1, ...``.

    ``t0`` (float or 0-d tensor) becomes a 0-d tensor of ``like``'s dtype and device, made there:
    no host-to-device copy (and no synchronisation) on a GPU.
    """
    t0 = as_time(t0, like=like)
    for k in range(n_steps):
        state = step(t0 + k * h, state, h)
    return state
