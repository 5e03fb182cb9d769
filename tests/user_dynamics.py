"""User model classes for the tests, given in configs as ``kind: "user_dynamics:Class"``.

:class:`Pendulum` is docs/extending.md's example ("Writing your own model"), verbatim.
"""

import torch

from aci.dynamics import ControlAffine


class Pendulum(ControlAffine):
    """A damped pendulum driven by a torque, hanging at rest at the origin.

    State ``x = [angle, angular velocity]`` (rad, rad/s), input ``u`` = torque (N m):
    ``angle'' = -(gravity / length) sin(angle) - damping / (mass length^2) angle'
    + u / (mass length^2)``, so ``f(x) = [x2, -(gravity / length) sin(x1) - c x2]`` and
    ``g(x) = [0, 1 / (mass length^2)]'`` with ``c = damping / (mass length^2)``.
    Regressor: ``f(x) = Y(x) theta`` with ``Y = [[x2, 0, 0], [0, sin(x1), x2]]`` and
    ``theta = [1, -gravity / length, -c]``.
    """

    n_states = 2
    n_inputs = 1

    def __init__(self, *, length=1.0, mass=1.0, damping=0.1, gravity=9.81):
        super().__init__()
        if length <= 0 or mass <= 0:
            raise ValueError(f"length and mass must be positive, got {length}, {mass}")
        self.length, self.mass, self.damping, self.gravity = length, mass, damping, gravity
        inertia = mass * length**2
        self.register_buffer("theta", torch.tensor([1.0, -gravity / length, -damping / inertia]))
        self.input_scale = 1.0 / inertia

    def drift(self, x):  # (..., N, 2) -> (..., N, 2)
        angle, velocity = x[..., 0], x[..., 1]
        return torch.stack([velocity, self.theta[1] * torch.sin(angle) + self.theta[2] * velocity],
                           dim=-1)

    def input_gain(self, x):  # (..., N, 2) -> (..., N, 2, 1)
        column = torch.tensor([0.0, self.input_scale], dtype=x.dtype, device=x.device)
        return column.expand(*x.shape[:-1], 2)[..., None]

    def regressor(self, x):  # (..., N, 2) -> (..., N, 2, 3)
        angle, velocity = x[..., 0], x[..., 1]
        zero = torch.zeros_like(angle)
        return torch.stack([torch.stack([velocity, zero, zero], dim=-1),
                            torch.stack([zero, torch.sin(angle), velocity], dim=-1)], dim=-2)


class NotControlAffine(torch.nn.Module):
    """An nn.Module that is not an aci.dynamics.ControlAffine."""

    n_states, n_inputs = 2, 1

    def forward(self, x):
        return x


class ThreeStates(ControlAffine):
    """A linear model with n = 3 (for the "same n in one network" check)."""

    n_states, n_inputs = 3, 1

    def drift(self, x):
        return -x

    def input_gain(self, x):
        return torch.ones(*x.shape, 1, dtype=x.dtype)


class WrongShape(ControlAffine):
    """``drift`` returns one number per agent instead of n."""

    n_states, n_inputs = 2, 1

    def drift(self, x):
        return x.sum(-1)

    def input_gain(self, x):
        return torch.ones(*x.shape, 1, dtype=x.dtype)


class Offset(ControlAffine):
    """``drift(0) != 0``: the origin is not an equilibrium."""

    n_states, n_inputs = 2, 1

    def drift(self, x):
        return x + 1.0

    def input_gain(self, x):
        return torch.ones(*x.shape, 1, dtype=x.dtype)


class Damped(ThreeStates):
    """``x' = -x + u`` with n = 2, valid but with no regressor (the concurrent identifier cannot
    use it)."""

    n_states = 2


class TransposedRegressor(Damped):
    """A regressor of shape (..., N, p, n) instead of (..., N, n, p)."""

    theta = torch.tensor([-1.0, -1.0, 0.0])

    def regressor(self, x):
        zero = torch.zeros_like(x[..., 0])
        return torch.stack([torch.stack([x[..., 0], zero], -1), torch.stack([zero, x[..., 1]], -1),
                            torch.stack([zero, zero], -1)], dim=-2)


class WrongParameters(Damped):
    """A regressor whose ``Y(x) theta`` is not the drift (theta's sign is wrong)."""

    theta = torch.tensor([1.0])

    def regressor(self, x):
        return x[..., None]
