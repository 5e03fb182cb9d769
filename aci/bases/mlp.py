"""The ``mlp`` basis: a fixed random network of one or more hidden layers (:class:`MLPBasis`),
wrapped in :class:`~aci.bases.centered.Centered` by its builder in :mod:`aci.basis`."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn


def _softplus(x):
    return nn.functional.softplus(x)


ACTIVATIONS = {"tanh": torch.tanh, "sigmoid": torch.sigmoid, "softplus": _softplus,
               "silu": nn.functional.silu, "gelu": nn.functional.gelu}


def _softplus_derivative(z):
    # torch's softplus is z itself above its threshold 20 (beta 1): derivative 1 there, as its autograd
    return torch.where(z > 20.0, torch.ones_like(z), torch.sigmoid(z))


def _silu_derivative(z):
    s = torch.sigmoid(z)
    return s * (1 + z * (1 - s))


def _gelu_derivative(z):
    # the exact (erf) gelu, nn.functional.gelu's default: Phi(z) + z phi(z)
    return 0.5 * (1 + torch.erf(z / math.sqrt(2.0))) + z * torch.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)


ACTIVATION_DERIVATIVES = {"tanh": lambda z: 1 - torch.tanh(z) ** 2,
                          "sigmoid": lambda z: torch.sigmoid(z) * (1 - torch.sigmoid(z)),
                          "softplus": _softplus_derivative, "silu": _silu_derivative, "gelu": _gelu_derivative}
"""``act'(z)`` of each activation in closed form (:meth:`MLPBasis.weighted_gradient`)."""
"""Hidden-layer activations of :class:`MLPBasis`: smooth ones only. The actor uses ``d sigma / d e``
and the theory a continuously differentiable basis; ``relu`` is not, and after
:class:`Centered` removes the linear part its features would be piecewise linear with no
curvature at all."""


class MLPBasis(nn.Module):
    """A fixed random multilayer perceptron: the features are its last hidden layer.

    ``h_0 = E``, ``h_l = act(W_l h_{l-1} + b_l)`` for the widths ``hidden = [w_1, .., w_L]``;
    ``f(E) = h_L`` (``M = w_L``). The hidden layers are buffers, fixed during the run (the
    learnt weights are the critic's ``Wc``, ODE states, never ``nn.Parameter``).

    Initialisation (seeded, reproducible across torch versions): a ``torch.Generator`` seeded
    with ``seed`` draws, layer after layer, ``W_l`` then ``b_l``, every entry uniform in
    ``[-1/sqrt(fan_in), 1/sqrt(fan_in)]`` (the bound of torch's default ``nn.Linear`` init),
    in float64, then cast to ``dtype``. Agents with the same ``seed`` and neighbourhood size get
    the same network, so :class:`NetworkBasis` evaluates them in one call.

    ``f`` does not vanish at 0 and has a non-zero gradient there; :func:`build_basis` wraps
    it in :class:`Centered`. The default activation is softplus: a centred softplus unit is
    convex and non-negative, with curvature ``sigmoid'(b) > 0`` at the origin, like a value
    function; a centred tanh unit's curvature ``-2 tanh(b) sech(b)^2`` changes sign with the bias
    and is small under this init (the fits in ``experiments/deeper_critic.py`` need larger
    weights with tanh).
    """

    def __init__(self, n_inputs: int, hidden: Sequence[int], *, activation: str = "softplus", seed: int = 0,
                 dtype=torch.float64):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; valid: {', '.join(ACTIVATIONS)}")
        self.activation, self.seed, self.widths = activation, seed, [n_inputs, *hidden]
        gen = torch.Generator().manual_seed(seed)
        for layer, (fan_in, fan_out) in enumerate(itertools.pairwise(self.widths)):
            bound = 1.0 / math.sqrt(fan_in)
            weight = (2 * torch.rand(fan_out, fan_in, generator=gen, dtype=torch.float64) - 1) * bound
            bias = (2 * torch.rand(fan_out, generator=gen, dtype=torch.float64) - 1) * bound
            self.register_buffer(f"weight_{layer}", weight.to(dtype))
            self.register_buffer(f"bias_{layer}", bias.to(dtype))

    def extra_repr(self) -> str:
        return f"widths={self.widths}, activation={self.activation!r}, seed={self.seed}"

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        act = ACTIVATIONS[self.activation]
        h = E
        for layer in range(len(self.widths) - 1):
            h = act(h @ getattr(self, f"weight_{layer}").T + getattr(self, f"bias_{layer}"))
        return h

    def weighted_gradient(self, E: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``d (w' f(E)) / d E`` (..., D) for weights ``w`` (..., M): backpropagation in closed
        form, ``g_L = w``, ``g_{l-1} = (g_l * act'(z_l)) W_l`` with ``z_l = W_l h_{l-1} + b_l``
        (the frozen gauge's path; equal to the forward-mode jacobian contracted with ``w``)."""
        act, derivative = ACTIVATIONS[self.activation], ACTIVATION_DERIVATIVES[self.activation]
        h, pre = E, []
        for layer in range(len(self.widths) - 1):
            pre.append(h @ getattr(self, f"weight_{layer}").T + getattr(self, f"bias_{layer}"))
            h = act(pre[-1])
        grad = weights
        for layer in reversed(range(len(self.widths) - 1)):
            grad = (grad * derivative(pre[layer])) @ getattr(self, f"weight_{layer}")
        return grad
