"""The decentralized ACI network in JAX: the benchmark's second, fast baseline.

What a user who cares about speed would write instead of a NumPy loop: the equations of
docs/method.md (the paper's agent: docs/method.md#agent), vectorised over the agents with padding, under
``jax.jit``, the time loop a ``lax.scan`` and a batch of scenarios a ``jax.vmap``. It is written
independently of :mod:`aci`: nothing from aci or torch is imported, and the derivatives of the
bases and of the sigmoid are written by hand. ``tests/test_jax_baseline.py`` checks it against
aci (to 1e-9 over 1 s with the exact drift, over 0.25 s with the DNN identifier) and
``benchmarks/run.py`` times it against aci in the same run.

Two versions of the same equations: :class:`JaxACI`, the baseline (contractions as broadcast
multiplies and sums, neighbour lists, a flat state for Runge-Kutta where it pays; its docstring lists what
makes it fast), and :class:`EinsumJaxACI`, the first version (index gathers and ``einsum``, a
dense ``N x N`` Laplacian), kept so that the benchmark times the two in the same run.

JAX is an optional, benchmark-only dependency (``pip install -e '.[bench]'``). Importing this
module turns on float64 in JAX (``jax_enable_x64``).

State of one scenario: a dict of arrays with the agent axis first (the names of aci's layout,
shortened)::

    x (N, n) | xhat (N, n), W (N, M_f+1, n), V (N, n, M_f), v (N, n), xtilde0 (N, n)  <- DNN only
    | Wc (N, M) | gamma (N, M, M) | Wa (N, M) | cost (N,)

with ``M = max_i M_i``: agent ``i``'s basis is padded with features that are identically zero
(their weights never move, and the padded rows and columns of ``gamma`` stay zero). A batch of
scenarios is the same dict with a leading axis ``B``.

Integrators (fixed step):

- :meth:`JaxACI.rk4_step`: Kutta's 3/8 rule (torchdiffeq's ``rk4``, aci's ``rk4_fused``);
- :meth:`JaxACI.split_step`: Strang splitting ``A(h/2) B(h) A(h/2)`` with ``A`` the exact flow of
  the critic (``Wc``, ``gamma``) with everything else held and ``B`` classic RK4 of the rest with
  the critic frozen (aci's ``split_rk4``). ``A`` in closed form, re-derived from docs/method.md#critic-and-actor:
  with ``omega`` and ``r`` held and ``lambda = 0``, ``d(gamma^-1)/dt = c omega omega' / (1 + nu s)``,
  so ``gamma(t) = gamma0 - a/(1 + a s0) g0 g0'`` (Sherman-Morrison; ``g0 = gamma0 omega``,
  ``s0 = omega' g0``), ``Wc(t) = Wc0 - delta0 a/(1 + a s0) g0`` and ``a`` solves
  ``a + nu log(1 + a s0) = c t``; with ``q = log(1 + a s0)``: ``expm1(q) + nu s0 q = c t s0``,
  solved by 8 Newton steps from ``min(log1p(c t s0), c t / nu)``. A forgetting factor is split
  off as ``gamma <- exp(c lambda t / 2) gamma`` on both sides. The evaluation that gives
  ``omega`` and ``r`` for the first half flow is also RK4's first stage, with the actor's rate
  recomputed for the new ``Wc``: five evaluations a step.

The gain reset (docs/method.md#critic-and-actor) is a discrete event on the step grid: after every ``k``-th step,
``k = reset_every / h``, ``gamma_i <- gamma_i(0)`` where the smallest eigenvalue of its real block
is below the floor (:meth:`JaxACI.simulate`).
"""

from __future__ import annotations

import itertools
import math
from functools import partial

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

NEWTON_ITERATIONS = 8
IDENTIFIER_NAMES = ("xhat", "W", "V", "v", "xtilde0")
CRITIC_NAMES = ("Wc", "gamma")
COMPOSED_PAIRS_UP_TO = 64
"""Agents up to which :class:`JaxACI` reads the basis's factors through the composed lists
(one kernel; at N = 5 the number of kernels is the cost), beyond which in two steps (less
arithmetic: at N = 1000 the arithmetic is the cost)."""
DEFAULT_RESET_EVERY = 0.01
"""Seconds between gain resets when the config names none (aci's record interval)."""

# aci's state component names -> this module's
FRAMEWORK_NAMES = {"x": "x", "xhat": "xhat", "identifier_W": "W", "identifier_V": "V",
                   "rise_v": "v", "xtilde0": "xtilde0", "critic_weights": "Wc",
                   "critic_gain": "gamma", "actor_weights": "Wa", "cost": "cost"}


# ----------------------------------------------------------------------------- the paper's agent
def drift(x):
    """``f(x)`` of docs/method.md#agent for every agent, (..., n)."""
    x1, x2 = x[..., 0], x[..., 1]
    c = jnp.cos(2 * x1) + 2
    return jnp.stack([-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - c * c)], axis=-1)


def input_gain(x):
    """``g(x)`` (..., n, m = 1) of docs/method.md#agent."""
    c = jnp.cos(2 * x[..., 0]) + 2
    return jnp.stack([jnp.zeros_like(c), c], axis=-1)[..., None]


def probe_signal(t):
    """``n(t)`` of docs/method.md#five-agent-network."""
    return (jnp.sin(t) ** 2 * jnp.cos(t) + jnp.sin(2 * t) ** 2 * jnp.cos(0.1 * t)
            + jnp.sin(-1.2 * t) ** 2 * jnp.cos(0.5 * t) + jnp.sin(t) ** 5)


def monomials(n_blocks, n, cross_terms):
    """Index pairs ``(p, q)`` of the quadratic features ``E_p E_q`` in the table's order
    (docs/method.md#five-agent-network): per block its squares then its products; then, per
    pair of blocks, ``a_j b_j`` and ``a_j b_k`` (``j != k``)."""
    out = []
    for a in range(n_blocks):
        out += [(a * n + j, a * n + j) for j in range(n)]
        out += [(a * n + j, a * n + k) for j, k in itertools.combinations(range(n), 2)]
    if cross_terms:
        for a, b in itertools.combinations(range(n_blocks), 2):
            out += [(a * n + j, b * n + j) for j in range(n)]
            out += [(a * n + j, b * n + k) for j in range(n) for k in range(n) if j != k]
    return out


def _matrix(value, size):
    if np.isscalar(value):
        return float(value) * np.eye(size)
    return np.array(value, dtype=float)


# ----------------------------------------------------------------------------- the network
class EinsumJaxACI:
    """The closed loop of docs/method.md#graph, vectorised over the agents, in JAX: the first
    version, its contractions written as index gathers and ``einsum`` (kept to be timed against
    :class:`JaxACI`, which computes the same numbers in half the time or less).

    Build it with :meth:`from_config` from an ``aci.config.ExperimentConfig`` (only plain Python
    values are read from it). Every method works on one scenario; :meth:`simulate` maps a step
    over a leading scenario axis with ``batched=True``.
    """

    n = 2  # states per agent
    m = 1  # inputs per agent

    @classmethod
    def from_config(cls, cfg, *, reset_every: float | None = None):
        """``reset_every``: seconds between gain resets; by default the config's
        ``critic.reset_every`` where it has one, else :data:`DEFAULT_RESET_EVERY`."""
        if cfg.dynamics.kind != "paper":
            raise ValueError("the JAX baseline implements the paper's agent only")
        self = cls()
        n = self.n
        A = np.array(cfg.graph.adjacency, dtype=float)
        a0 = np.array(cfg.graph.pinning, dtype=float)
        N = A.shape[0]
        self.N = N
        # Upsilon(y) = (L + A0) y, L = D - A: dense, N is small
        self.pinned_laplacian = jnp.asarray(np.diag(a0 + A.sum(1)) - A)
        hoods = [sorted({i, *np.flatnonzero(A[i] > 0).tolist()}) for i in range(N)]
        K = max(len(h) for h in hoods)
        pairs = [monomials(len(h), n, a.basis.cross_terms) for h, a in zip(hoods, cfg.agents, strict=True)]
        M = max(len(p) for p in pairs)
        self.K, self.M = K, M
        hood_index = np.zeros((N, K), dtype=np.int32)  # padded slots read agent 0, masked out
        slot_mask = np.zeros((N, K))
        coeff = np.zeros((N, K))  # L_sigma: a_i0 + d_i at i's slot, -a_ji at j's
        Qw = np.zeros((N, K, n, n))  # Q_ii at i's slot, a_ij Q_ij at j's
        one_p = np.zeros((N, M, K * n))  # feature m = E[p_m] E[q_m] as one-hot rows
        one_q = np.zeros((N, M, K * n))
        basis_mask = np.zeros((N, M))
        for i, a in enumerate(cfg.agents):
            for slot, j in enumerate(hoods[i]):
                hood_index[i, slot], slot_mask[i, slot] = j, 1.0
                coeff[i, slot] = a0[i] + A[i].sum() if j == i else -A[j, i]
                if j == i:
                    Qw[i, slot] = _matrix(a.Q, n)
                elif (j + 1) in a.Q_neighbours:
                    Qw[i, slot] = A[i, j] * _matrix(a.Q_neighbours[j + 1], n)
            for k, (p, q) in enumerate(pairs[i]):
                one_p[i, k, p] = one_q[i, k, q] = basis_mask[i, k] = 1.0
        self.hood_index, self.slot_mask = jnp.asarray(hood_index), jnp.asarray(slot_mask)
        self.coeff, self.Qw = jnp.asarray(coeff), jnp.asarray(Qw)
        self.one_p, self.one_q = jnp.asarray(one_p), jnp.asarray(one_q)
        self.basis_mask = jnp.asarray(basis_mask)
        self.n_basis = [len(p) for p in pairs]
        R = np.stack([_matrix(a.R, self.m) for a in cfg.agents])
        self.R, self.R_inv = jnp.asarray(R), jnp.asarray(np.linalg.inv(R))

        col = lambda f: jnp.asarray(np.array([f(a) for a in cfg.agents], dtype=float))  # noqa: E731
        self.eta_c, self.nu = col(lambda a: a.critic.eta_c), col(lambda a: a.critic.nu)
        self.forgetting = col(lambda a: a.critic.forgetting)
        self.has_forgetting = bool(np.any(np.asarray(self.forgetting) > 0))
        self.initial_gain = col(lambda a: a.critic.initial_gain)
        self.reset_floor = col(lambda a: a.critic.reset_floor)
        self.has_reset = bool(np.any(np.asarray(self.reset_floor) > 0))
        self.eta_a, self.bound = col(lambda a: a.actor.eta_a), col(lambda a: a.actor.bound)
        self.eta_a1 = col(lambda a: a.actor.eta_a1)
        self.has_extra_actor_term = bool(np.any(np.asarray(self.eta_a1) > 0))
        if reset_every is None:
            reset_every = getattr(cfg.agents[0].critic, "reset_every", None) or DEFAULT_RESET_EVERY
        self.reset_every = float(reset_every)

        ic = cfg.identifier
        self.dnn = ic.kind == "dnn"
        self.M_f = ic.n_hidden
        self.k_f, self.alpha_f, self.gamma_f, self.beta_1f = ic.k_f, ic.alpha_f, ic.gamma_f, ic.beta_1f
        self.gamma_wf, self.gamma_vf = ic.gamma_wf, ic.gamma_vf
        self.weight_bound = float(ic.weight_bound)
        p = cfg.probe
        self.probe_amplitude = jnp.asarray(np.broadcast_to(np.asarray(p.amplitude, dtype=float), (N,)))
        self.probe_decay, self.probe_off = float(p.decay), float(p.off_after)
        self.probe_shift = jnp.asarray(float(p.shift) * np.arange(1, N + 1))
        return self

    # ------------------------------------------------------------------ states
    @property
    def names(self):
        return ("x", *(IDENTIFIER_NAMES if self.dnn else ()), "Wc", "gamma", "Wa", "cost")

    def from_framework(self, parts):
        """The state from aci's components (``StateLayout.unpack``, as NumPy arrays), with or
        without the leading scenario axis; components this model does not have are dropped."""
        out = {FRAMEWORK_NAMES[k]: jnp.asarray(v) for k, v in parts.items() if k in FRAMEWORK_NAMES}
        return {k: out[k] for k in self.names}

    # ------------------------------------------------------------------ right-hand side
    def _terms(self, t, s):
        """Everything an evaluation needs but the critic's rates; one scenario."""
        n, N = self.n, self.N
        x, Wa = s["x"], s["Wa"]
        e = self.pinned_laplacian @ x  # e_i = Upsilon_i(x), (N, n)
        E = e[self.hood_index] * self.slot_mask[..., None]  # (N, K, n)
        flat = E.reshape(N, -1)
        ep = jnp.einsum("imd,id->im", self.one_p, flat)  # E[p_m]
        eq = jnp.einsum("imd,id->im", self.one_q, flat)  # E[q_m]
        # d sigma_m / d E_d = [d == p_m] E[q_m] + [d == q_m] E[p_m]  (zero rows: padding)
        dsigma = (self.one_p * eq[..., None] + self.one_q * ep[..., None]).reshape(N, self.M, self.K, n)
        L_sigma = jnp.einsum("ik,imkd->idm", self.coeff, dsigma)  # (N, n, M)
        g = input_gain(x)  # (N, n, m)
        u = -0.5 * jnp.einsum("iab,idb,idm,im->ia", self.R_inv, g, L_sigma, Wa)  # (N, m)
        t = jnp.asarray(t, dtype=x.dtype)
        probe = jnp.where(t < self.probe_off, self.probe_amplitude * jnp.exp(-self.probe_decay * t)
                          * probe_signal(t + self.probe_shift), 0.0)
        u_applied = u + probe[:, None]
        f = drift(x)
        rates = {"x": f + (g @ u_applied[..., None])[..., 0]}
        if self.dnn:
            F_hat, ident = self._identifier(x, g, u, u_applied, s)
            rates.update(ident)
        else:
            F_hat = f + (g @ u[..., None])[..., 0]
        ups = (self.pinned_laplacian @ F_hat)[self.hood_index] * self.slot_mask[..., None]
        omega = jnp.einsum("imkd,ikd->im", dsigma, ups)  # (N, M)
        r = jnp.einsum("ikd,ikde,ike->i", E, self.Qw, E) + jnp.einsum("ia,iab,ib->i", u, self.R, u)
        rates["cost"] = r
        return rates, dict(omega=omega, r=r, L_sigma=L_sigma, g=g)

    def _identifier(self, x, g, u, u_applied, s):
        """``Fhat`` and the DNN+RISE identifier's rates (docs/method.md#identifier), all agents."""
        xhat, W, V, v = s["xhat"], s["W"], s["V"], s["v"]
        xtilde = x - xhat
        act = 1.0 / (1.0 + jnp.exp(-jnp.einsum("idh,id->ih", V, xhat)))  # sigmoid(V' xhat)
        slope = act * (1 - act)  # s' = [diag(slope); 0]
        feat = jnp.concatenate([act, jnp.ones_like(act[:, :1])], axis=1)
        fhat = jnp.einsum("ihd,ih->id", W, feat)
        mu = self.k_f * (xtilde - s["xtilde0"]) + v
        xhat_dot = fhat + (g @ u_applied[..., None])[..., 0] + mu
        F_hat = fhat + (g @ u[..., None])[..., 0] + mu
        v_dot = (self.k_f * self.alpha_f + self.gamma_f) * xtilde + self.beta_1f * jnp.sign(xtilde)
        a = slope * jnp.einsum("idh,id->ih", V, xhat_dot)  # s' V' xhat', without the bias row
        a = jnp.concatenate([a, jnp.zeros_like(a[:, :1])], axis=1)
        W_dot = self.gamma_wf * a[:, :, None] * xtilde[:, None, :]
        b = jnp.einsum("ihd,id->ih", W, xtilde)[:, :-1] * slope  # xtilde' W' s'
        V_dot = self.gamma_vf * xhat_dot[:, :, None] * b[:, None, :]
        if math.isfinite(self.weight_bound):
            W_dot = _project(W, W_dot, self.weight_bound)
            V_dot = _project(V, V_dot, self.weight_bound)
        return F_hat, {"xhat": xhat_dot, "W": W_dot, "V": V_dot, "v": v_dot,
                       "xtilde0": jnp.zeros_like(xtilde)}

    def _actor_rate(self, Wa, Wc, aux):
        """``Wa' = proj(-eta_a (Wa - Wc) [- eta_a1 ...])`` (docs/method.md#critic-and-actor)."""
        diff = Wa - Wc
        rate = -self.eta_a[:, None] * diff
        if self.has_extra_actor_term:
            omega = aux["omega"]
            delta = aux["r"] + jnp.sum(Wc * omega, -1)
            gl = jnp.einsum("idb,idm->ibm", aux["g"], aux["L_sigma"])  # g' L_sigma (N, m, M)
            G_sigma = jnp.einsum("ibm,ibc,icl->iml", gl, self.R_inv, gl)
            scale = self.eta_a1 / jnp.sqrt(1 + jnp.sum(omega * omega, -1)) * delta
            rate = rate - scale[:, None] * jnp.einsum("iml,il->im", G_sigma, diff)
        return _project_vector(Wa, rate, self.bound)

    def rhs(self, t, s):
        """``y' = F(t, y)`` of one scenario, as a dict like the state."""
        rates, aux = self._terms(t, s)
        omega, Wc, gamma = aux["omega"], s["Wc"], s["gamma"]
        delta = aux["r"] + jnp.sum(Wc * omega, -1)
        g_omega = jnp.einsum("imk,ik->im", gamma, omega)
        norm = 1.0 + self.nu * jnp.sum(omega * g_omega, -1)
        rates["Wc"] = -(self.eta_c * delta / norm)[:, None] * g_omega
        rates["gamma"] = (self.eta_c * self.forgetting)[:, None, None] * gamma \
            - (self.eta_c / norm)[:, None, None] * g_omega[:, :, None] * g_omega[:, None, :]
        rates["Wa"] = self._actor_rate(s["Wa"], Wc, aux)
        return {k: rates[k] for k in self.names}

    # ------------------------------------------------------------------ integrators
    def rk4_step(self, t, s, h):
        """Kutta's 3/8 rule (torchdiffeq's ``rk4``), one step of size ``h`` from time ``t``."""
        f = self.rhs
        k1 = f(t, s)
        k2 = f(t + h / 3, _axpy(s, h / 3, k1))
        k3 = f(t + 2 * h / 3, _axpy(s, h, _lin(k2, -1 / 3, k1)))
        k4 = f(t + h, _axpy(s, h, jax.tree.map(lambda a, b, c: a - b + c, k1, k2, k3)))
        total = jax.tree.map(lambda a, b, c, d: a + 3 * (b + c) + d, k1, k2, k3, k4)
        return _axpy(s, h * 0.125, total)

    def _nonstiff(self, t, s):
        """Rates of everything but the critic (critic frozen), and omega, r for its flow."""
        rates, aux = self._terms(t, s)
        rates["Wa"] = self._actor_rate(s["Wa"], s["Wc"], aux)
        return rates, aux

    def _critic_flow(self, s, aux, h):
        """The exact critic flow over ``h`` with ``omega`` and ``r`` of ``aux`` held."""
        omega, Wc, gamma = aux["omega"], s["Wc"], s["gamma"]
        if self.has_forgetting:
            half = jnp.exp(0.5 * self.eta_c * self.forgetting * h)[:, None, None]
            gamma = gamma * half
        g0 = jnp.einsum("imk,ik->im", gamma, omega)
        s0 = jnp.maximum(jnp.sum(omega * g0, -1), 0.0)
        delta0 = aux["r"] + jnp.sum(Wc * omega, -1)
        ct, nu = self.eta_c * h, self.nu
        q = jnp.minimum(jnp.log1p(ct * s0), ct / nu)
        for _ in range(NEWTON_ITERATIONS):  # expm1(q) + nu s0 q - c t s0 = 0, convex: monotone
            em1 = jnp.expm1(q)
            q = q - (em1 + nu * s0 * q - ct * s0) / (em1 + 1 + nu * s0)
        shrink = (ct - nu * q) * jnp.exp(-q)  # alpha / (1 + alpha s0)
        Wc = Wc - (delta0 * shrink)[:, None] * g0
        gamma = gamma - shrink[:, None, None] * g0[:, :, None] * g0[:, None, :]
        if self.has_forgetting:
            gamma = gamma * half
        return dict(s, Wc=Wc, gamma=gamma)

    def split_step(self, t, s, h):
        """Strang splitting: exact critic flow over h/2, RK4 of the rest over h, critic h/2."""
        k1, aux = self._nonstiff(t, s)
        s = self._critic_flow(s, aux, 0.5 * h)
        k1 = dict(k1, Wa=self._actor_rate(s["Wa"], s["Wc"], aux))  # for the new Wc
        k2, _ = self._nonstiff(t + 0.5 * h, _axpy(s, 0.5 * h, k1))
        k3, _ = self._nonstiff(t + 0.5 * h, _axpy(s, 0.5 * h, k2))
        k4, _ = self._nonstiff(t + h, _axpy(s, h, k3))
        total = jax.tree.map(lambda a, b, c, d: a + 2 * b + 2 * c + d, k1, k2, k3, k4)
        s = _axpy(s, h / 6.0, total)
        _, aux = self._terms(t + h, s)
        return self._critic_flow(s, aux, 0.5 * h)

    def reset_gains(self, s):
        """``gamma_i <- gamma_i(0)`` where ``lambda_min`` of its real block is below the floor.

        The padded rows and columns (zero) are lifted above the real block's spectrum (by its
        largest absolute row sum, a bound of every eigenvalue) so that they are never the minimum.
        """
        if not self.has_reset:
            return s
        gamma, mask = s["gamma"], self.basis_mask
        lift = jnp.abs(gamma).sum(-1).max(-1) + 1
        lifted = gamma + jax.vmap(jnp.diag)((1 - mask) * lift[:, None])
        smallest = jnp.linalg.eigvalsh(lifted)[:, 0]
        reset = (smallest < self.reset_floor) & (self.reset_floor > 0)
        fresh = jax.vmap(jnp.diag)(mask * self.initial_gain[:, None])
        return dict(s, gamma=jnp.where(reset[:, None, None], fresh, gamma))

    def stepper(self, method):
        return {"rk4": self.rk4_step, "split_rk4": self.split_step}[method]

    # ------------------------------------------------------------------ runs
    @partial(jax.jit, static_argnums=(0, 4, 5, 6, 7))
    def simulate(self, s, t0, h, method="split_rk4", n_intervals=1, steps_per_interval=1,
                 batched=False):
        """``n_intervals`` intervals of ``steps_per_interval`` steps of ``h`` from ``t0``, the
        gain reset after each (give ``steps_per_interval = reset_every / h``). Returns the state
        at the end and the states at the end of every interval (leading axis ``n_intervals``).

        ``batched``: ``s`` has a leading scenario axis (one time for all).
        """
        step = self.stepper(method)
        reset = self.reset_gains
        if batched:
            step = jax.vmap(step, in_axes=(None, 0, None))
            reset = jax.vmap(reset)

        def one_step(carry, k):
            state, t_start = carry
            return (step(t_start + k * h, state, h), t_start), None

        def interval(state, j):
            t_start = t0 + j * steps_per_interval * h
            (state, _), _ = lax.scan(one_step, (state, t_start), jnp.arange(steps_per_interval))
            state = reset(state)
            return state, state

        return lax.scan(interval, s, jnp.arange(n_intervals))

    def run(self, s, duration, h, *, method="split_rk4", t0=0.0, startup_duration=0.0,
            startup_substeps=1, batched=False):
        """``duration`` seconds from ``t0`` with the gain reset every ``reset_every`` seconds on
        the step grid; the first ``startup_duration`` seconds at ``h / startup_substeps`` (aci's
        startup layer). Returns the final state and the states at every reset time."""
        records = []
        if startup_duration > 0 and startup_substeps > 1:
            hs = h / startup_substeps
            n = round(startup_duration / self.reset_every)
            s, rec = self.simulate(s, t0, hs, method, n, round(self.reset_every / hs), batched)
            records.append(rec)
            t0 = t0 + n * self.reset_every
            duration = duration - n * self.reset_every
        n = round(duration / self.reset_every)
        s, rec = self.simulate(s, t0, h, method, n, round(self.reset_every / h), batched)
        records.append(rec)
        return s, jax.tree.map(lambda *r: jnp.concatenate(r), *records)


# ----------------------------------------------------------------------------- the fast version
class JaxACI(EinsumJaxACI):
    """The same network as :class:`EinsumJaxACI`, written for speed: the benchmark's JAX baseline.

    The numbers are the same to rounding (tests/test_jax_baseline.py checks both against aci);
    what differs is how they are computed (timed against each other in benchmarks/run.py section 5):

    - every contraction is a broadcast multiply and a sum, which XLA fuses into a few loops
      (an ``einsum`` of small operands is a dot call of its own, with its own overhead);
      ``E[p_m]`` and ``E[q_m]`` are read with one gather (at 1000 agents 1.2x faster than a
      one-hot sum, at five the same);
    - the constant part of the basis's derivative is folded once: with ``sigma_m = E[p_m] E[q_m]``
      (``E`` the neighbourhood's errors, flat), ``L_sigma`` row ``m`` is ``E[q_m] C_p[m] + E[p_m]
      C_q[m]`` with ``C_p[m] = sum_k coeff_k [slot k, component of p_m]`` (N, M, n), and
      ``omega_m = E[q_m] U[p_m] + E[p_m] U[q_m]`` with ``U`` the neighbourhood's
      ``Upsilon(Fhat)``: no (M, K, n) jacobian is formed;
    - ``g(x) = [0, c(x)]'`` with ``m = 1`` is used as such: ``u_i`` is one number per agent;
    - ``Upsilon`` is a weighted sum over the padded neighbour list, not a dense (N, N) product,
      so that N = 1000 costs ~ N, not N^2 (for five agents the dense broadcast product was no
      faster);
    - the state that Runge-Kutta moves is one flat vector where XLA fuses its concatenate (up
      to 8 components: the split step, extrapolation's step), so that a stage's ``y + c h k`` is
      one fused loop, not one per component; beyond (RK4 with the DNN identifier, 9) a dict of
      the components stacked by shape (:meth:`_is_flat`);
    - what a config does not use is not computed: the probe when every amplitude is zero; with
      extrapolation's ``evaluation`` update (the critic is set at events and does not flow),
      neither ``omega`` nor the critic's rates, and ``gamma`` is not in the state;
    - the split step carries its end evaluation into the next step's first stage (as aci's
      does): four evaluations a step instead of five;
    - for five agents the number of XLA kernels, ~0.13 us each, not the arithmetic, is the
      cost, so: the sums over the basis are one reduction (``g' L_sigma . Wa`` for ``u``,
      ``E' Qw E`` written in the basis's coordinates as ``sum_m r_basis[m] E[p_m] E[q_m]``,
      and proj's ``||Wa||^2`` and ``Wa . rate``); ``gamma omega`` and ``Wc . omega`` are one
      (``Wc`` as an extra row of ``gamma``); the critic's gain ``eta_c / norm`` is its one
      divide; up to :data:`COMPOSED_PAIRS_UP_TO` agents ``E[p_m]``, ``E[q_m]`` are read from
      ``x`` with one gather through the composed linear maps (Upsilon, the neighbourhood, the
      pick), beyond it in two steps, which is less arithmetic;
    - not done, because slower: one concatenate for fewer than 9 components (XLA's CPU
      compiler fuses a concatenate of at most 8 operands with their producers and the fused
      loop evaluates every operand's expression at every element: RK4 with ``x``, ``xhat``,
      ``v`` stacked had 55 kernels, not 85, and was 1.1x slower); ``omega``'s factors read
      from ``Fhat`` through the composed lists (XLA fuses ``Fhat`` into the gather and
      recomputes its cosine for each of the 2 M K reads).
    """

    @classmethod
    def from_config(cls, cfg, *, reset_every: float | None = None):
        if cfg.identifier.kind not in ("dnn", "exact"):
            raise ValueError(f"the JAX baseline has the dnn and exact identifiers, not {cfg.identifier.kind!r}")
        ex = cfg.extrapolation
        if ex.enabled and ex.update != "evaluation":
            raise ValueError("the JAX baseline has extrapolation's evaluation update only (its step)")
        self = super().from_config(cfg, reset_every=reset_every)
        n, N, K, M = self.n, self.N, self.K, self.M
        self.evaluation = bool(ex.enabled)
        Lp = np.asarray(self.pinned_laplacian)
        hood, mask = np.asarray(self.hood_index), np.asarray(self.slot_mask)
        self.hood_weights = jnp.asarray(Lp[np.arange(N)[:, None], hood] * mask)  # row i of L + A0 (N, K)
        del self.pinned_laplacian  # (N, N): not used here
        one_p = np.asarray(self.one_p).reshape(N, M, K, n)
        one_q = np.asarray(self.one_q).reshape(N, M, K, n)
        coeff = np.asarray(self.coeff)[:, None, :, None]
        self.C_p = jnp.asarray((coeff * one_p).sum(2))  # (N, M, n)
        self.C_q = jnp.asarray((coeff * one_q).sum(2))
        one_pq = np.concatenate([one_p, one_q], 1).reshape(N, 2 * M, K * n)
        self.pq_index = jnp.asarray(one_pq.argmax(-1))  # p_m then q_m, into the flat (K n) values
        self.pq_mask = jnp.asarray(one_pq.max(-1))  # 0 for the padded features
        # Upsilon, the neighbourhood gather and the pick of E[p_m], E[q_m] are linear in the
        # agents' values: composed once into one padded list per feature, so that
        # (E[p_m], E[q_m]) = sum_k pq_weight[i, m, k] v_flat[pq_source[i, m, k]] is one gather
        # and one sum from v (x, or Fhat for omega) instead of three dependent kernels
        pq = np.asarray(self.pq_index)  # (N, 2M): slot * n + component
        slot, comp = pq // n, pq % n
        h = hood[np.arange(N)[:, None], slot]  # the agent whose Upsilon feature m reads
        Lh = np.asarray(self.hood_weights)
        self.pq_source = jnp.asarray(hood[h] * n + comp[..., None])  # (N, 2M, K) into v.ravel()
        pick = mask[np.arange(N)[:, None], slot] * np.asarray(self.pq_mask)  # 0: a padded slot or feature
        self.pq_weight = jnp.asarray(Lh[h] * pick[..., None])
        self.pq_agent, self.pq_pick = jnp.asarray(h * n + comp), jnp.asarray(pick)  # the same from Upsilon(v)
        self.compose_pairs = N <= COMPOSED_PAIRS_UP_TO
        self.C_p1, self.C_q1 = self.C_p[..., 1], self.C_q[..., 1]  # g = [0, c]': only row 1 of L_sigma is read
        # sum_k E_k' Qw_k E_k in the basis's coordinates: sum_m r_basis[m] E[p_m] E[q_m], with
        # Q_dd on a square and Q_de + Q_ed on a product (every slot's own monomials are in the basis)
        Qw = np.asarray(self.Qw)[np.arange(N)[:, None], slot[:, :M], comp[:, :M], comp[:, M:]]
        own_block = (slot[:, :M] == slot[:, M:]) & (np.asarray(self.pq_mask)[:, :M] > 0)
        self.r_basis = jnp.asarray(np.where(own_block, Qw * (1 + (comp[:, :M] != comp[:, M:])), 0.0))
        self.r_scalar = jnp.asarray(np.asarray(self.R)[:, 0, 0])
        self.r_inv_scalar = jnp.asarray(np.asarray(self.R_inv)[:, 0, 0])
        self.probe_on = bool(np.any(np.asarray(self.probe_amplitude) != 0))
        self.needs_omega = not self.evaluation or self.has_extra_actor_term
        return self

    @property
    def names(self):
        critic = ("Wc",) if self.evaluation else ("Wc", "gamma")
        return ("x", *(IDENTIFIER_NAMES if self.dnn else ()), *critic, "Wa", "cost")

    # ------------------------------------------------------------------ right-hand side
    def _pairs(self, v):
        """``(Upsilon(v)[p_m], Upsilon(v)[q_m])`` of every agent's neighbourhood, from the agents'
        values ``v`` (N, n), two (N, M). Few agents: one gather and one sum through the composed
        lists (``pq_source``, ``pq_weight``: 2 M K reads an agent, one kernel); many: ``Upsilon(v)``
        first (K reads an agent and component), then the pick (2 M reads), which is less
        arithmetic (1000 agents: 1.3x faster)."""
        if self.compose_pairs:
            vpq = jnp.sum(v.reshape(-1)[self.pq_source] * self.pq_weight, -1)
        else:
            vpq = self._upsilon(v).reshape(-1)[self.pq_agent] * self.pq_pick
        return vpq[:, :self.M], vpq[:, self.M:]

    def _upsilon(self, v):
        """``Upsilon(v) = (L + A0) v`` (N, n) through the padded neighbour list."""
        return jnp.sum(self.hood_weights[..., None] * v[self.hood_index], 1)

    def _terms(self, t, s):
        x, Wa, Wc = s["x"], s["Wa"], s["Wc"]
        x1, x2 = x[:, 0], x[:, 1]
        c = jnp.cos(2 * x1) + 2  # g(x) = [0, c]'
        ep, eq = self._pairs(x)  # E[p_m], E[q_m] (N, M)
        gL_c = eq * self.C_p1 + ep * self.C_q1  # g' L_sigma / c (N, M)
        actor = -self.eta_a[:, None] * (Wa - Wc)  # the actor's rate before proj
        # the sums over the basis in one reduction (one kernel, not four): gL_c . Wa (u),
        # E' Qw E in the basis's coordinates (r), and ||Wa||^2, Wa . rate for proj
        terms = [gL_c * Wa, self.r_basis * ep * eq, Wa * Wa]
        if not self.has_extra_actor_term:
            terms.append(Wa * actor)
        sums = jnp.sum(jnp.stack(terms, 1), -1)
        u = -0.5 * self.r_inv_scalar * c * sums[:, 0]  # (N,)
        u_applied = u
        if self.probe_on:
            t = jnp.asarray(t, dtype=x.dtype)
            amplitude = self.probe_amplitude * jnp.exp(-self.probe_decay * t) if self.probe_decay \
                else self.probe_amplitude
            u_applied = u + jnp.where(t < self.probe_off, amplitude * _probe_signal(t + self.probe_shift), 0.0)
        f0, f1 = -x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - c * c)
        rates = {"x": jnp.stack([f0, f1 + c * u_applied], -1)}
        if self.dnn:
            F_hat, ident = self._identifier(x, c, u, u_applied, s)
            rates.update(ident)
        else:
            F_hat = jnp.stack([f0, f1 + c * u], -1)
        r = sums[:, 1] + self.r_scalar * u * u
        rates["cost"] = r
        aux = dict(r=r, gL=c[:, None] * gL_c, Wc=Wc, actor=actor, Wa_norm2=sums[:, 2])
        if not self.has_extra_actor_term:
            aux["Wa_outward"] = sums[:, 3]
        if self.needs_omega:
            # Upsilon(Fhat) first, then the pairs from it: XLA fuses Fhat into the gather that
            # reads it, and from Fhat itself each of the 2 M K values read would recompute its
            # cosine (200 an evaluation for five agents, 1.5x slower than these 20)
            upq = self._upsilon(F_hat).reshape(-1)[self.pq_agent] * self.pq_pick
            up, uq = upq[:, :self.M], upq[:, self.M:]
            aux["omega"] = eq * up + ep * uq  # (N, M)
        return rates, aux

    def _identifier(self, x, c, u, u_applied, s):
        xhat, W, V, v = s["xhat"], s["W"], s["V"], s["v"]
        xtilde = x - xhat
        act = 1.0 / (1.0 + jnp.exp(-jnp.sum(V * xhat[:, :, None], 1)))  # sigmoid(V' xhat) (N, M_f)
        slope = act * (1 - act)
        fhat = jnp.sum(W[:, :-1] * act[..., None], 1) + W[:, -1]  # W' [act; 1]
        mu = self.k_f * (xtilde - s["xtilde0"]) + v
        base = fhat + mu
        xhat_dot = jnp.stack([base[:, 0], base[:, 1] + c * u_applied], -1)
        F_hat = jnp.stack([base[:, 0], base[:, 1] + c * u], -1)
        v_dot = (self.k_f * self.alpha_f + self.gamma_f) * xtilde + self.beta_1f * jnp.sign(xtilde)
        a = slope * jnp.sum(V * xhat_dot[:, :, None], 1)  # s' V' xhat', without the bias row
        a = jnp.concatenate([a, jnp.zeros_like(a[:, :1])], axis=1)
        W_dot = self.gamma_wf * a[:, :, None] * xtilde[:, None, :]
        b = jnp.sum(W[:, :-1] * xtilde[:, None, :], -1) * slope  # xtilde' W' s'
        V_dot = self.gamma_vf * xhat_dot[:, :, None] * b[:, None, :]
        if math.isfinite(self.weight_bound):
            W_dot = _project(W, W_dot, self.weight_bound)
            V_dot = _project(V, V_dot, self.weight_bound)
        return F_hat, {"xhat": xhat_dot, "W": W_dot, "V": V_dot, "v": v_dot,
                       "xtilde0": jnp.zeros_like(xtilde)}

    def _actor_rate(self, Wa, Wc, aux):
        """``Wc = None``: the critic of the evaluation's state, whose sums for proj came with
        the evaluation (``aux``); else the rate for another ``Wc`` (the split step's, after its
        first half flow)."""
        if Wc is None and "Wa_outward" in aux:
            return _project_vector(Wa, aux["actor"], self.bound, aux["Wa_norm2"], aux["Wa_outward"])
        Wc = aux["Wc"] if Wc is None else Wc
        diff = Wa - Wc
        rate = -self.eta_a[:, None] * diff
        if self.has_extra_actor_term:
            omega = aux["omega"]
            delta = aux["r"] + jnp.sum(Wc * omega, -1)
            gL = aux["gL"]  # G_sigma diff = g'L_sigma R^-1 (g'L_sigma . diff)
            scale = self.eta_a1 / jnp.sqrt(1 + jnp.sum(omega * omega, -1)) * delta * self.r_inv_scalar
            rate = rate - (scale * jnp.sum(gL * diff, -1))[:, None] * gL
        return _project_vector(Wa, rate, self.bound)

    def _nonstiff(self, t, s):
        rates, aux = self._terms(t, s)
        rates["Wa"] = self._actor_rate(s["Wa"], None, aux)
        return rates, aux

    def rhs(self, t, s):
        """``y' = F(t, y)`` of one scenario, as a dict like the state (with the ``evaluation``
        update, without ``Wc``: it does not flow)."""
        rates, aux = self._terms(t, s)
        Wc = s["Wc"]
        rates["Wa"] = self._actor_rate(s["Wa"], None, aux)
        if self.evaluation:
            return {k: rates[k] for k in self.names if k != "Wc"}
        omega, gamma = aux["omega"], s["gamma"]
        # gamma omega and Wc . omega in one reduction: Wc as an extra row of gamma
        g_ext = jnp.sum(jnp.concatenate([gamma, Wc[:, None, :]], 1) * omega[:, None, :], -1)
        g_omega, delta = g_ext[:, :-1], aux["r"] + g_ext[:, -1]
        gain = self.eta_c / (1.0 + self.nu * jnp.sum(omega * g_omega, -1))  # eta_c / norm: one divide
        rates["Wc"] = -(delta * gain)[:, None] * g_omega
        gamma_dot = -gain[:, None, None] * g_omega[:, :, None] * g_omega[:, None, :]
        if self.has_forgetting:
            gamma_dot = gamma_dot + (self.eta_c * self.forgetting)[:, None, None] * gamma
        rates["gamma"] = gamma_dot
        return {k: rates[k] for k in self.names}

    # ------------------------------------------------------------------ integrators
    def _critic_flow(self, s, aux, h):
        omega, Wc, gamma = aux["omega"], s["Wc"], s["gamma"]
        if self.has_forgetting:
            half = jnp.exp(0.5 * self.eta_c * self.forgetting * h)[:, None, None]
            gamma = gamma * half
        g0 = jnp.sum(gamma * omega[:, None, :], -1)
        s0 = jnp.maximum(jnp.sum(omega * g0, -1), 0.0)
        delta0 = aux["r"] + jnp.sum(Wc * omega, -1)
        ct, nu = self.eta_c * h, self.nu
        q = jnp.minimum(jnp.log1p(ct * s0), ct / nu)
        for _ in range(NEWTON_ITERATIONS):
            em1 = jnp.expm1(q)
            q = q - (em1 + nu * s0 * q - ct * s0) / (em1 + 1 + nu * s0)
        shrink = (ct - nu * q) * jnp.exp(-q)
        Wc = Wc - (delta0 * shrink)[:, None] * g0
        gamma = gamma - shrink[:, None, None] * g0[:, :, None] * g0[:, None, :]
        if self.has_forgetting:
            gamma = gamma * half
        return dict(s, Wc=Wc, gamma=gamma)

    # The integrators work on the components that Runge-Kutta moves (the ``moving`` ones, in
    # the order of :attr:`names`) as one flat vector where XLA fuses its concatenate (up to 8
    # components: a stage's ``y + c h k`` is then one fused loop), else as a dict
    # (:meth:`_is_flat`). The others (``held``:
    # ``xtilde0``; the critic in a split step, which its exact flow moves; with the evaluation
    # update ``Wc``) stay a dict.
    def _shapes(self):
        N, n, M, Mf = self.N, self.n, self.M, self.M_f
        return {"x": (N, n), "xhat": (N, n), "W": (N, Mf + 1, n), "V": (N, n, Mf), "v": (N, n),
                "xtilde0": (N, n), "Wc": (N, M), "gamma": (N, M, M), "Wa": (N, M), "cost": (N,)}

    def _moving(self, split):
        held = {"xtilde0", "Wc", "gamma"} if split or self.evaluation else {"xtilde0"}
        return tuple(k for k in self.names if k not in held)

    def _is_flat(self, names):
        """Flat up to 8 components, a dict beyond: XLA's CPU compiler fuses a concatenate of at
        most 8 operands into one loop with the rates' expressions (the split step's 7: 1.04x
        faster than a dict), and a larger one is a copy of its own after one kernel a component
        (RK4 with the DNN identifier's 9: a dict, whose stages XLA fuses into their readers,
        is 1.1x faster). The dict holds the components of one shape stacked (``x``, ``xhat``,
        ``v``; ``Wc``, ``Wa``): one kernel for their rates and one for their final update, not
        one each (RK4: 62 kernels a step, not 71; 1.04x faster)."""
        return len(names) <= 8

    def _blocks(self, names):
        """``names`` grouped by shape, in order of first appearance."""
        shapes, blocks = self._shapes(), {}
        for k in names:
            blocks.setdefault(shapes[k], []).append(k)
        return list(blocks.values())

    def _flat(self, parts, names):
        if not self._is_flat(names):
            return {"+".join(b): jnp.stack([parts[k] for k in b]) for b in self._blocks(names)}
        return jnp.concatenate([parts[k].reshape(-1) for k in names])

    def _parts(self, y, names):
        if not self._is_flat(names):
            return {k: y["+".join(b)][j] for b in self._blocks(names) for j, k in enumerate(b)}
        shapes, out, start = self._shapes(), {}, 0
        for k in names:
            size = math.prod(shapes[k])
            out[k] = y[start:start + size].reshape(shapes[k])
            start += size
        return out

    def split_start(self, t, y, held):
        """The first evaluation of a split step at ``(t, y, held)``: what :meth:`split_carried` carries."""
        return self._terms(t, {**held, **self._parts(y, self._moving(True))})

    def split_carried(self, t, y, held, h, carried):
        """The split step (:meth:`EinsumJaxACI.split_step`) of the state ``(y, held)``
        with its first evaluation given (``carried``: the end evaluation of the step before, or
        :meth:`split_start`); returns the state and the end evaluation. The actor's rate is
        recomputed after the first half flow; the gain reset between two steps changes only
        ``gamma``, which no evaluation reads."""
        names = self._moving(True)
        rates, aux = carried
        held = self._critic_flow(held, aux, 0.5 * h)
        Wa = self._parts(y, names)["Wa"]

        def f(t, y):
            rates, aux = self._nonstiff(t, {**held, **self._parts(y, names)})
            return self._flat(rates, names)

        k1 = self._flat(dict(rates, Wa=self._actor_rate(Wa, held["Wc"], aux)), names)
        k2 = f(t + 0.5 * h, jax.tree.map(lambda y, k1: y + 0.5 * h * k1, y, k1))
        k3 = f(t + 0.5 * h, jax.tree.map(lambda y, k2: y + 0.5 * h * k2, y, k2))
        k4 = f(t + h, jax.tree.map(lambda y, k3: y + h * k3, y, k3))
        y = jax.tree.map(lambda y, k1, k2, k3, k4: y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), y, k1, k2, k3, k4)
        end = self._terms(t + h, {**held, **self._parts(y, names)})
        return y, self._critic_flow(held, end[1], 0.5 * h), end

    def rk4_carried(self, t, y, held, h, carried=None):
        """Kutta's 3/8 rule (:meth:`EinsumJaxACI.rk4_step`) on the state ``(y, held)``."""
        names = self._moving(False)

        def f(t, y):
            return self._flat(self.rhs(t, {**held, **self._parts(y, names)}), names)

        k1 = f(t, y)
        k2 = f(t + h / 3, jax.tree.map(lambda y, k1: y + h / 3 * k1, y, k1))
        k3 = f(t + 2 * h / 3, jax.tree.map(lambda y, k1, k2: y + h * (k2 + -1 / 3 * k1), y, k1, k2))
        k4 = f(t + h, jax.tree.map(lambda y, k1, k2, k3: y + h * (k1 - k2 + k3), y, k1, k2, k3))
        return jax.tree.map(lambda y, k1, k2, k3, k4: y + h * 0.125 * (k1 + 3 * (k2 + k3) + k4),
                     y, k1, k2, k3, k4), held, None

    def split_step(self, t, s, h):
        names = self._moving(True)
        y, held = self._flat(s, names), {k: v for k, v in s.items() if k not in names}
        y, held, _ = self.split_carried(t, y, held, h, self.split_start(t, y, held))
        return {**held, **self._parts(y, names)}

    def rk4_step(self, t, s, h):
        names = self._moving(False)
        y, held = self._flat(s, names), {k: v for k, v in s.items() if k not in names}
        y, held, _ = self.rk4_carried(t, y, held, h)
        return {**held, **self._parts(y, names)}

    @partial(jax.jit, static_argnums=(0, 4, 5, 6, 7))
    def simulate(self, s, t0, h, method="split_rk4", n_intervals=1, steps_per_interval=1,
                 batched=False):
        """As :meth:`EinsumJaxACI.simulate`, on the moving state (:meth:`_is_flat`); the split steps carry their end
        evaluation into the next step."""
        split = method == "split_rk4"
        names = self._moving(split)
        start = self.split_start if split else (lambda t, y, held: None)
        step = self.split_carried if split else self.rk4_carried
        flat, parts = (lambda p: self._flat(p, names)), (lambda y: self._parts(y, names))
        reset = self.reset_gains
        if batched:
            start = jax.vmap(start, in_axes=(None, 0, 0))
            step = jax.vmap(step, in_axes=(None, 0, 0, None, 0))
            flat, parts, reset = jax.vmap(flat), jax.vmap(parts), jax.vmap(reset)

        def one_step(carry, k):
            y, held, carried, t_start = carry
            y, held, carried = step(t_start + k * h, y, held, h, carried)
            return (y, held, carried, t_start), None

        def interval(carry, j):
            y, held, carried = carry
            t_start = t0 + j * steps_per_interval * h
            (y, held, carried, _), _ = lax.scan(one_step, (y, held, carried, t_start),
                                                jnp.arange(steps_per_interval))
            if "gamma" in held:
                held = reset(held)
            elif self.has_reset:  # RK4 moves gamma: reset it inside the moving state
                y = flat(reset(parts(y)))
            return (y, held, carried), {**held, **parts(y)}

        y, held = flat(s), {k: v for k, v in s.items() if k not in names}
        (y, held, _), records = lax.scan(interval, (y, held, start(t0, y, held)),
                                         jnp.arange(n_intervals))
        final = {**held, **parts(y)}
        return {k: final[k] for k in self.names}, {k: records[k] for k in self.names}


# ----------------------------------------------------------------------------- helpers
def _axpy(s, h, rate):
    """``s + h * rate`` for the components ``rate`` has (the others, the critic in a split
    stage, are left as they are)."""
    return {k: (v + h * rate[k]) if k in rate else v for k, v in s.items()}


def _lin(a, c, b):
    """``a + c * b`` component by component."""
    return jax.tree.map(lambda x, y: x + c * y, a, b)


def _probe_signal(t):
    """:func:`probe_signal` with five transcendental functions instead of seven
    (``sin(2t)^2 = 4 sin(t)^2 cos(t)^2``, ``sin(-1.2t)^2 = sin(1.2t)^2``)."""
    s, c = jnp.sin(t), jnp.cos(t)
    s2 = s * s
    return s2 * c + 4 * s2 * c * c * jnp.cos(0.1 * t) + jnp.sin(1.2 * t) ** 2 * jnp.cos(0.5 * t) + s2 * s2 * s


def _project(weights, rate, bound):
    """Frobenius-norm projection of a matrix rate per agent: drop the outward radial part on
    the boundary ``||weights|| = bound``."""
    norm2 = jnp.sum(weights * weights, axis=(-2, -1))
    outward = jnp.sum(weights * rate, axis=(-2, -1))
    active = (norm2 >= bound**2) & (outward > 0)
    radial = jnp.where(active, outward / jnp.maximum(norm2, 1e-300), 0.0)
    return rate - radial[:, None, None] * weights


def _project_vector(weights, rate, bound, norm2=None, outward=None):
    """``proj`` of docs/method.md#critic-and-actor for ``Wa`` (N, M): keeps ``||Wa_i|| <= bound_i``.
    ``norm2 = ||weights||^2`` and ``outward = weights . rate`` per agent, if the caller has them."""
    norm2 = jnp.sum(weights * weights, -1) if norm2 is None else norm2
    outward = jnp.sum(weights * rate, -1) if outward is None else outward
    active = (norm2 >= bound**2) & (outward > 0)
    radial = jnp.where(active, outward / jnp.maximum(norm2, 1e-300), 0.0)
    return rate - radial[:, None] * weights


def quantity_difference(a: dict, b: dict, agent_axis: int = 0) -> float:
    """Max over components and agents of ``max |a - b| / max(1, max |b|)`` (``b`` the
    reference), for two states or records with the same keys; ``agent_axis`` is the agent axis
    of every component (1 with a leading scenario or record axis, 2 with both). Per quantity,
    not entry by entry, for the reason ``benchmarks/agreement.py`` gives."""
    worst = 0.0
    for k, ref in b.items():
        got = np.moveaxis(np.asarray(a[k]), agent_axis, 0)
        ref = np.moveaxis(np.asarray(ref), agent_axis, 0)
        for i in range(ref.shape[0]):
            scale = max(1.0, float(np.abs(ref[i]).max()))
            worst = max(worst, float(np.abs(got[i] - ref[i]).max()) / scale)
    return worst
