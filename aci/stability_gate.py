r"""A stability-gated actor target for policy evaluation at points (``extrapolation.stability_gate``).

With the ``evaluation`` update every critic is set by least squares at the points every
``redraw_every`` seconds and the actor follows it, ``Wa_i' = -eta_a (Wa_i - Wc_i)``
(:mod:`aci.extrapolation`). Nothing in that keeps the policies stabilising: on random graphs a
fit at points far from the origin (a box around a state of norm 3 to 7) can give a critic whose
greedy policy makes the network's linearisation at the origin unstable, and the actor then
follows it there (docs/results/random-graphs.md#failures).

The gate moves each actor only towards a target that keeps the linearised closed loop stable: a
backtracking line search on the segment from the actor's weights ``Wa_i`` to the evaluated
critic ``Wc_i``. At every evaluation, for the agents ``i = 1 .. N`` in turn, the target is

    ``T_i = Wa_i + s_i (Wc_i - Wa_i)``, ``s_i`` the largest of ``1, 1/2, ..., 2^-K``

for which the loop linearised at the origin with the actor weights ``T_1 .. T_i, Wa_{i+1} ..
Wa_N`` has largest real part at most ``max(-margin, lambda_0)``, ``lambda_0`` that of the
actors' own weights (so from an unstable start a step may not make it worse); ``s_i = 0`` (the
target is the actor itself: it stands still) when none does. (Where the full step of every
agent at once passes, that is the target, without the search.) The critic weights are then set to
``T`` and the actor flows towards them as before; so with the gate, ``critic_weights`` after an
evaluation hold the gated target, equal to the least-squares fit wherever ``s_i = 1``.

The linearisation is that of :func:`aci.check.linearised_jacobian` (the test ``aci.check``
applies to a start), with the identifier's off-trajectory model in place of the plant:

    ``J = blockdiag(A_j) + blockdiag(g_j(0)) du/dx(0)``, ``A_j = d fhat_j / d x_j (0)``,

``du_i/dx(0) = -1/2 R_i^-1 g_i(0)' (d L_sigma_i / dx)(0) Wa_i`` is linear in ``Wa_i`` (every basis
has ``d sigma / d E (0) = 0``, so the derivative of ``g_i(x)`` does not enter), and is computed once
by autograd for unit weights. ``A_j`` is the model's (the true drift with the ``exact``
identifier, ``Y theta_hat``'s with the concurrent one) at every evaluation.

Information: the test needs every agent's model linearisation, ``g_j(0)`` and current weights,
i.e. a central checker (or every agent's messages to all); compute: ``N (K + 1)`` eigenvalue
problems of size ``N n`` per scenario and evaluation.
"""

from __future__ import annotations

import torch


class StabilityGate:
    """The line search above, for a :class:`aci.closed_loop.ClosedLoop`.

    Parameters
    ----------
    margin : float
        ``-margin`` is the largest real part a target may give the linearised loop (when the
        actors' own weights do better).
    halvings : int
        ``K``: the steps tried are ``1, 1/2, ..., 2^-K``.
    """

    def __init__(self, margin: float = 0.05, halvings: int = 6):
        self.margin, self.halvings = float(margin), int(halvings)
        self._policy_jacobian = None  # (N, m, N, n, M): du_i/dx_j (0) per unit weight

    def policy_jacobian(self, loop) -> torch.Tensor:
        """``d u_{i,a} / d x_{j,c}`` at ``x = 0`` for ``Wa_i = e_k``: (N, m, N, n, M), by autograd."""
        if self._policy_jacobian is None:
            N, n, m, M = loop.n_agents, loop.n_states, loop.n_inputs, loop.n_basis
            dtype, device = loop.state_weights.dtype, loop.state_weights.device
            unit = torch.eye(M, dtype=dtype, device=device)[:, None, :].expand(M, N, M)
            unit = unit * loop.critic.mask
            with torch.enable_grad():
                x = torch.zeros(M, N, n, dtype=dtype, device=device, requires_grad=True)
                u = loop.policy_terms(loop.ops.upsilon(x), x, unit)[-1]  # (M, N, m)
                rows = [torch.autograd.grad(u[:, i, a].sum(), x, retain_graph=True)[0]
                        for i in range(N) for a in range(m)]  # each (M, N, n)
            self._policy_jacobian = torch.stack(rows).reshape(N, m, M, N, n).permute(0, 1, 3, 4, 2)
        return self._policy_jacobian

    @staticmethod
    def drift_jacobian(loop, parts: dict) -> torch.Tensor:
        """``A_j = d fhat_j / d x_j`` at ``x = 0`` (B, N, n, n), the identifier's model
        (each agent's drift depends on its own state only)."""
        B, N, n = parts["x"].shape
        with torch.enable_grad():
            X = torch.zeros(B, 1, N, n, dtype=parts["x"].dtype, device=parts["x"].device,
                            requires_grad=True)
            f = loop.identifier.drift_model(X, parts)  # (B, 1, N, n)
            rows = [torch.autograd.grad(f[..., c].sum(), X, retain_graph=True)[0][:, 0]
                    for c in range(n)]  # each (B, N, n): row c of every A_j
        return torch.stack(rows, dim=-2).detach()

    def jacobian(self, loop, actor_weights: torch.Tensor, drift: torch.Tensor) -> torch.Tensor:
        """The linearised loop ``J`` (B, N n, N n) for ``actor_weights`` (B, N, M) and the drift
        linearisation ``drift`` (B, N, n, n)."""
        B, N, M = actor_weights.shape
        n = drift.shape[-1]
        du = torch.einsum("iajck,bik->biajc", self.policy_jacobian(loop), actor_weights)
        g0 = loop.dynamics.input_gain(torch.zeros(1, N, n, dtype=drift.dtype, device=drift.device))[0]
        J = torch.einsum("ida,biajc->bidjc", g0, du)  # (B, N, n, N, n)
        eye = torch.eye(N, dtype=drift.dtype, device=drift.device)
        J = J + torch.einsum("ij,bicd->bicjd", eye, drift)
        return J.reshape(B, N * n, N * n)

    def max_real_part(self, loop, actor_weights: torch.Tensor, drift: torch.Tensor) -> torch.Tensor:
        """The largest real part of ``J``'s eigenvalues (B,); NaN where ``J`` is not finite."""
        J = self.jacobian(loop, actor_weights, drift)
        finite = torch.isfinite(J).all(-1).all(-1)
        safe = torch.where(finite[:, None, None], J, -torch.eye(J.shape[-1], dtype=J.dtype, device=J.device))
        re = torch.linalg.eigvals(safe).real.amax(-1)
        return torch.where(finite, re, torch.full_like(re, float("nan")))

    def __call__(self, loop, parts: dict, critic_weights: torch.Tensor) -> torch.Tensor:
        """The gated targets (B, N, M) from the evaluated ``critic_weights`` and ``parts``'
        actor weights (module docstring)."""
        Wa = parts["actor_weights"]
        B, N, M = Wa.shape
        drift = self.drift_jacobian(loop, parts)
        steps = 2.0 ** -torch.arange(self.halvings + 1, dtype=Wa.dtype, device=Wa.device)  # (S,)
        S = steps.shape[0]
        bound = self.max_real_part(loop, Wa, drift).clamp_min(-self.margin)  # (B,)
        full = self.max_real_part(loop, critic_weights, drift) <= bound  # the common case: all at s = 1
        if bool(full.all()):
            return critic_weights
        target = Wa.clone()
        drift_s = drift[:, None].expand(B, S, *drift.shape[1:]).reshape(B * S, *drift.shape[1:])
        for i in range(N):
            candidates = target[:, None].repeat(1, S, 1, 1)  # (B, S, N, M)
            step = critic_weights[:, i] - Wa[:, i]  # (B, M)
            candidates[:, :, i] = Wa[:, None, i] + steps[None, :, None] * step[:, None]
            re = self.max_real_part(loop, candidates.reshape(B * S, N, M), drift_s).reshape(B, S)
            ok = re <= bound[:, None]  # NaN compares False
            first = ok.to(Wa.dtype).argmax(1)
            s = torch.where(ok.any(1), steps[first], torch.zeros_like(steps[first]))
            target[:, i] = Wa[:, i] + s[:, None] * step
        return torch.where(full[:, None, None], critic_weights, target)
