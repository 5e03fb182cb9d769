"""A plain NumPy implementation of the decentralized ACI network: the benchmark's baseline.

Written the way the field's public ACI scripts are: small NumPy arrays per agent, one Python loop
over the agents per right-hand-side evaluation, hand-written derivatives of the bases and of the
sigmoid, and a fixed-step Runge-Kutta loop over one flat state vector. It implements the same
equations as :mod:`aci` (docs/method.md#graph), independently: nothing from :mod:`aci` or torch is
imported here, so it can serve as a cross-check of the framework (``tests/test_numpy_baseline.py``
and ``benchmarks/run.py`` assert agreement to 1e-9) as well as a timing reference.

It is kept as fast as such a loop can be without vectorising across agents, so that ratios
against it do not flatter aci: per-agent slices are computed once, the basis jacobian enters only
through its products (index arithmetic, no M x D matrix), and the paper's ``g(x) = [0, c]'`` is
used as a scalar. ``benchmarks/run.py`` times it against a lean loop written apart
(``benchmarks/numpy_lean.py``) in the same run.

Per agent the state is one contiguous block (agent-major, unlike the framework's component-major
layout)::

    x (n) | xhat (n) | W_f (M_f+1, n) | V_f (n, M_f) | v (n) | xtilde0 (n)   <- DNN identifier only
    | Wc (M_i) | gamma (M_i, M_i) | Wa (M_i) | cost (1)

Only the paper's agent (docs/method.md#agent) and quadratic bases are implemented: that is what the
benchmark runs.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


# ----------------------------------------------------------------------------- the paper's agent
def drift(x):
    """``f(x)`` of docs/method.md#agent."""
    c = np.cos(2 * x[0]) + 2
    return np.array([-x[0] + x[1], -0.5 * x[0] - 0.5 * x[1] * (1 - c**2)])


def input_gain(x):
    """``g(x)`` (2, 1) of docs/method.md#agent."""
    return np.array([[0.0], [np.cos(2 * x[0]) + 2]])


def probe_signal(t):
    """``n(t)`` of docs/method.md#five-agent-network."""
    return (np.sin(t) ** 2 * np.cos(t) + np.sin(2 * t) ** 2 * np.cos(0.1 * t)
            + np.sin(-1.2 * t) ** 2 * np.cos(0.5 * t) + np.sin(t) ** 5)


def sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


# ----------------------------------------------------------------------------- quadratic bases
def quadratic_monomials(n_blocks, n, cross_terms):
    """Index pairs ``(p, q)`` of the monomials ``E_p E_q``, in the paper's table order."""
    out = []
    for a in range(n_blocks):
        out += [(a * n + j, a * n + j) for j in range(n)]
        out += [(a * n + j, a * n + k) for j, k in itertools.combinations(range(n), 2)]
    if cross_terms:
        for a, b in itertools.combinations(range(n_blocks), 2):
            out += [(a * n + j, b * n + j) for j in range(n)]
            out += [(a * n + j, b * n + k) for j in range(n) for k in range(n) if j != k]
    return out


def quadratic_basis(E, P, Q):
    """``sigma(E)`` (M,) and its hand-written jacobian ``d sigma / d E`` (M, D).

    ``sigma_m = E[P_m] E[Q_m]``, so ``d sigma_m / d E_k = [k == P_m] E[Q_m] + [k == Q_m] E[P_m]``.
    """
    sigma = E[P] * E[Q]
    dsigma = np.zeros((len(P), len(E)))
    rows = np.arange(len(P))
    dsigma[rows, P] += E[Q]
    dsigma[rows, Q] += E[P]
    return sigma, dsigma


def _matrix(value, size):
    if np.isscalar(value):
        return float(value) * np.eye(size)
    return np.array(value, dtype=float)


# ----------------------------------------------------------------------------- the network
class NumpyACI:
    """The closed loop of docs/method.md#graph with a Python loop over the agents.

    Build it with :meth:`from_config` from an :class:`aci.config.ExperimentConfig` (only plain
    Python values are read from it).
    """

    n = 2  # states per agent
    m = 1  # inputs per agent

    @classmethod
    def from_config(cls, cfg):
        if cfg.dynamics.kind != "paper":
            raise ValueError("the NumPy baseline implements the paper's agent only")
        self = cls()
        A = np.array(cfg.graph.adjacency, dtype=float)
        a0 = np.array(cfg.graph.pinning, dtype=float)
        N, n = A.shape[0], self.n
        self.N, self.A, self.a0 = N, A, a0
        self.neighbours = [list(np.flatnonzero(A[i] > 0)) for i in range(N)]
        self.hood = [sorted({i, *self.neighbours[i]}) for i in range(N)]
        self.dnn = cfg.identifier.kind == "dnn"
        ic = cfg.identifier
        self.M_f = ic.n_hidden
        self.k_f, self.alpha_f, self.gamma_f, self.beta_1f = ic.k_f, ic.alpha_f, ic.gamma_f, ic.beta_1f
        self.gamma_wf, self.gamma_vf, self.weight_bound = ic.gamma_wf, ic.gamma_vf, ic.weight_bound
        p = cfg.probe
        # one amplitude per agent (the config may give a scalar or a list)
        self.probe = (np.broadcast_to(np.asarray(p.amplitude, dtype=float), (N,)), p.decay,
                      p.off_after, p.shift)
        self.agents = []
        for i, a in enumerate(cfg.agents):
            hood = self.hood[i]
            pairs = quadratic_monomials(len(hood), n, a.basis.cross_terms)
            Qw = []  # the state weight of each neighbourhood slot
            for j in hood:
                if j == i:
                    Qw.append(_matrix(a.Q, n))
                elif (j + 1) in a.Q_neighbours:
                    Qw.append(A[i, j] * _matrix(a.Q_neighbours[j + 1], n))
                else:
                    Qw.append(np.zeros((n, n)))
            coeff = [a0[i] + A[i].sum() if j == i else -A[j, i] for j in hood]
            R = _matrix(a.R, self.m)
            self.agents.append(dict(
                P=np.array([p for p, _ in pairs]), Q=np.array([q for _, q in pairs]),
                M=len(pairs), Qw=Qw, coeff=coeff, R=R, R_inv=np.linalg.inv(R),
                eta_c=a.critic.eta_c, nu=a.critic.nu, lam=a.critic.forgetting,
                gamma0=a.critic.initial_gain, floor=a.critic.reset_floor, eta_a=a.actor.eta_a,
                eta_a1=a.actor.eta_a1, bound=a.actor.bound))
        # offsets of every agent's block in the flat state
        self.offsets = [0]
        for ag in self.agents:
            self.offsets.append(self.offsets[-1] + self._block_size(ag["M"]))
        self.size = self.offsets[-1]
        return self

    def _block_size(self, M):
        n, Mf = self.n, self.M_f
        ident = (n + (Mf + 1) * n + n * Mf + n + n) if self.dnn else 0
        return n + ident + M + M * M + M + 1

    # ------------------------------------------------------------------ state (un)packing
    def unpack_agent(self, y, i):
        """Agent ``i``'s block of ``y`` as a dict of arrays (views)."""
        n, Mf, M = self.n, self.M_f, self.agents[i]["M"]
        b = y[self.offsets[i]:self.offsets[i + 1]]
        out, k = {}, 0
        shapes = [("x", (n,))]
        if self.dnn:
            shapes += [("xhat", (n,)), ("W", (Mf + 1, n)), ("V", (n, Mf)), ("v", (n,)),
                       ("xtilde0", (n,))]
        shapes += [("Wc", (M,)), ("gamma", (M, M)), ("Wa", (M,)), ("cost", (1,))]
        for name, shape in shapes:
            size = math.prod(shape)
            out[name] = b[k:k + size].reshape(shape)
            k += size
        return out

    def reset_gains(self, y):
        """The critic's covariance reset, a discrete event between steps (docs/method.md#critic-and-actor):
        ``gamma_i <- gamma_i(0) I`` for every agent whose smallest eigenvalue is below its floor.
        Works in place on ``y`` and returns it."""
        for i, ag in enumerate(self.agents):
            if ag["floor"] > 0:
                gamma = self.unpack_agent(y, i)["gamma"]  # a view into y
                if np.linalg.eigvalsh(gamma).min() < ag["floor"]:
                    gamma[...] = ag["gamma0"] * np.eye(ag["M"])
        return y

    def pack_agent(self, d):
        names = ["x"] + (["xhat", "W", "V", "v", "xtilde0"] if self.dnn else []) \
            + ["Wc", "gamma", "Wa", "cost"]
        return np.concatenate([np.ravel(d[k]) for k in names])

    def initial_state(self, x0, *, critic_weights, actor_weights, identifier_W=None,
                      identifier_V=None):
        """The flat state: ``x0`` (N, n); weights as lists of per-agent arrays."""
        blocks = []
        for i, ag in enumerate(self.agents):
            M = ag["M"]
            d = {"x": x0[i], "Wc": critic_weights[i], "gamma": ag["gamma0"] * np.eye(M),
                 "Wa": actor_weights[i], "cost": np.zeros(1)}
            if self.dnn:
                d.update(xhat=x0[i], W=identifier_W[i], V=identifier_V[i],
                         v=np.zeros(self.n), xtilde0=np.zeros(self.n))
            blocks.append(self.pack_agent(d))
        return np.concatenate(blocks)

    def from_framework(self, parts):
        """The flat state from the framework's components of one scenario.

        ``parts``: ``aci.state.StateLayout.unpack`` of one row, as NumPy arrays with the agent
        axis first and the critic's padding (``M = max_i M_i``) still in place.
        """
        blocks = []
        for i, ag in enumerate(self.agents):
            M = ag["M"]
            d = {"x": parts["x"][i], "Wc": parts["critic_weights"][i, :M],
                 "gamma": parts["critic_gain"][i, :M, :M], "Wa": parts["actor_weights"][i, :M],
                 "cost": parts["cost"][i]}
            if self.dnn:
                d.update(xhat=parts["xhat"][i], W=parts["identifier_W"][i],
                         V=parts["identifier_V"][i], v=parts["rise_v"][i],
                         xtilde0=parts["xtilde0"][i])
            blocks.append(self.pack_agent(d))
        return np.concatenate(blocks)

    # ------------------------------------------------------------------ right-hand side
    def _prepare(self):
        """Per-agent constants of :meth:`rhs`, computed once: the slices of every component in
        the flat state, the basis' index arrays, ``L_sigma``'s slot coefficients repeated per
        component and the block-diagonal state weight of ``E_i``."""
        n, Mf = self.n, self.M_f
        names = ["x"] + (["xhat", "W", "V", "v", "xtilde0"] if self.dnn else []) \
            + ["Wc", "gamma", "Wa", "cost"]
        for i, ag in enumerate(self.agents):
            M, K = ag["M"], len(self.hood[i])
            shapes = {"x": (n,), "xhat": (n,), "W": (Mf + 1, n), "V": (n, Mf), "v": (n,),
                      "xtilde0": (n,), "Wc": (M,), "gamma": (M, M), "Wa": (M,), "cost": (1,)}
            k, sl = self.offsets[i], {}
            for name in names:
                size = math.prod(shapes[name])
                sl[name] = slice(k, k + size)
                k += size
            Qw = np.zeros((K * n, K * n))
            for slot in range(K):
                Qw[slot * n:(slot + 1) * n, slot * n:(slot + 1) * n] = ag["Qw"][slot]
            ag.update(slices=sl, coeff_per_entry=np.repeat(ag["coeff"], n),
                      Qw_block=Qw, R_inv_scalar=float(ag["R_inv"][0, 0]),
                      R_scalar=float(ag["R"][0, 0]))
        self._prepared = True

    def rhs(self, t, y):
        """``y' = F(t, y)`` for the flat state ``y`` (one scenario).

        One Python loop over the agents per stage of the evaluation, NumPy inside each agent;
        ``g(x) = [0, c]'`` with ``c = cos(2 x1) + 2`` and ``m = 1`` are used as scalars (the
        paper's agent, docs/method.md#agent).
        """
        if not getattr(self, "_prepared", False):
            self._prepare()
        N, n = self.N, self.n
        A, a0 = self.A, self.a0
        out = np.empty_like(y)
        x = [y[ag["slices"]["x"]] for ag in self.agents]

        # local errors e_i = sum_j a_ij (x_i - x_j) + a_i0 x_i
        e = []
        for i in range(N):
            ei = a0[i] * x[i]
            for j in self.neighbours[i]:
                ei = ei + A[i, j] * (x[i] - x[j])
            e.append(ei)

        amp, decay, off, shift = self.probe
        probing = t < off
        envelope = math.exp(-decay * t) if probing else 0.0
        E, dsig, c, u, Fhat = [], [], [], [], []  # dsig: (E[P], E[Q]) per agent
        for i in range(N):
            ag, sl = self.agents[i], self.agents[i]["slices"]
            Ei = np.concatenate([e[k] for k in self.hood[i]])
            # d sigma_m / d E_k = [k == P_m] E[Q_m] + [k == Q_m] E[P_m] (quadratic_basis), used
            # through its products only: (d sigma / d E)' Wa = bincount of Wa E[Q] at P, Wa E[P]
            # at Q; (d sigma / d E) v = E[Q] v[P] + E[P] v[Q].
            P, Q, D = ag["P"], ag["Q"], len(Ei)
            EP, EQ = Ei[P], Ei[Q]
            Wa = y[sl["Wa"]]
            ds_T_Wa = np.bincount(P, Wa * EQ, D) + np.bincount(Q, Wa * EP, D)
            # L_sigma Wa = sum over slots of coeff_slot (d sigma / d e_slot)' Wa
            L_Wa = (ds_T_Wa * ag["coeff_per_entry"]).reshape(-1, n).sum(0)
            x1, x2 = x[i]
            ci = math.cos(2 * x1) + 2  # g(x) = [0, ci]'
            ui = -0.5 * ag["R_inv_scalar"] * ci * L_Wa[1]  # -1/2 R^-1 g' L_sigma Wa
            if probing:
                ts = t + shift * (i + 1)
                pr = amp[i] * envelope * (math.sin(ts) ** 2 * math.cos(ts)
                                          + math.sin(2 * ts) ** 2 * math.cos(0.1 * ts)
                                          + math.sin(-1.2 * ts) ** 2 * math.cos(0.5 * ts)
                                          + math.sin(ts) ** 5)
            else:
                pr = 0.0
            ua = ui + pr
            f1, f2 = -x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - ci * ci)
            out[sl["x"]] = (f1, f2 + ci * ua)
            if self.dnn:
                F = self._identifier(x[i], ci, ui, ua, y, sl, out)
            else:
                F = np.array([f1, f2 + ci * ui])
            E.append(Ei), dsig.append((EP, EQ)), c.append(ci), u.append(ui), Fhat.append(F)

        # Upsilon(Fhat): needs Fhat of the in-neighbours (the second hop)
        ups = []
        for k in range(N):
            uk = a0[k] * Fhat[k]
            for j in self.neighbours[k]:
                uk = uk + A[k, j] * (Fhat[k] - Fhat[j])
            ups.append(uk)

        for i in range(N):
            ag, sl = self.agents[i], self.agents[i]["slices"]
            M = ag["M"]
            EP, EQ = dsig[i]
            ups_i = np.concatenate([ups[k] for k in self.hood[i]])
            omega = EQ * ups_i[ag["P"]] + EP * ups_i[ag["Q"]]  # (d sigma / d E) Upsilon(Fhat)
            r = E[i] @ ag["Qw_block"] @ E[i] + ag["R_scalar"] * u[i] * u[i]
            Wc, Wa = y[sl["Wc"]], y[sl["Wa"]]
            G = y[sl["gamma"]].reshape(M, M)
            delta = r + Wc @ omega
            g_omega = G @ omega
            norm = 1.0 + ag["nu"] * (omega @ g_omega)
            out[sl["Wc"]] = -ag["eta_c"] * delta / norm * g_omega
            G_dot = (-ag["eta_c"] / norm * g_omega)[:, None] * g_omega  # outer product
            if ag["lam"] != 0:
                G_dot += ag["eta_c"] * ag["lam"] * G
            out[sl["gamma"]] = G_dot.ravel()
            diff = Wa - Wc
            Wa_dot = -ag["eta_a"] * diff
            if ag["eta_a1"] > 0:
                # G_sigma = L_sigma' g R^-1 g' L_sigma; g' L_sigma = c * (second row of L_sigma)
                # g' L_sigma = c (d sigma / d E) w, w = the slot coefficients at component 2
                w = np.zeros(len(EP))
                w[1::n] = ag["coeff"]
                gl = c[i] * (EQ * w[ag["P"]] + EP * w[ag["Q"]])
                G_sigma = ag["R_inv_scalar"] * np.outer(gl, gl)
                Wa_dot = Wa_dot - ag["eta_a1"] / np.sqrt(1 + omega @ omega) * delta * (G_sigma @ diff)
            norm_a = Wa @ Wa
            if norm_a >= ag["bound"] ** 2 and Wa @ Wa_dot > 0:
                Wa_dot = Wa_dot - (Wa @ Wa_dot) / norm_a * Wa
            out[sl["Wa"]] = Wa_dot
            out[sl["cost"]] = r
        return out

    def _identifier(self, x, c, u, u_applied, y, sl, out):
        """``Fhat`` of one agent; its DNN identifier's derivatives go into ``out`` (docs/method.md#identifier).

        ``g(x) = [0, c]'``; ``s = [sigmoid(V' xhat); 1]``, ``s' = [diag(a (1 - a)); 0]``.
        """
        Mf, n = self.M_f, self.n
        xhat = y[sl["xhat"]]
        W = y[sl["W"]].reshape(Mf + 1, n)
        V = y[sl["V"]].reshape(n, Mf)
        xtilde = x - xhat
        a = sigmoid(xhat @ V)  # V' xhat
        slope = a * (1 - a)
        fhat = a @ W[:Mf] + W[Mf]  # W' s, the bias row last
        mu = self.k_f * (xtilde - y[sl["xtilde0"]]) + y[sl["v"]]
        F = fhat + mu
        xhat_dot = F.copy()
        F[1] += c * u  # + g u (the policy, no probe)
        xhat_dot[1] += c * u_applied  # + g u_applied
        out[sl["xhat"]] = xhat_dot
        out[sl["v"]] = (self.k_f * self.alpha_f + self.gamma_f) * xtilde \
            + self.beta_1f * np.sign(xtilde)
        ds_v_xd = np.zeros(Mf + 1)
        ds_v_xd[:Mf] = slope * (xhat_dot @ V)  # s' V' xhat'
        W_dot = (self.gamma_wf * ds_v_xd)[:, None] * xtilde  # outer products
        V_dot = (self.gamma_vf * xhat_dot)[:, None] * ((W[:Mf] @ xtilde) * slope)  # xhat' xtilde' W' s'
        if self.weight_bound < math.inf:  # projection (inactive without a bound)
            for w, rate in ((W, W_dot), (V, V_dot)):
                if np.sum(w * w) >= self.weight_bound ** 2 and np.sum(w * rate) > 0:
                    rate -= np.sum(w * rate) / np.sum(w * w) * w
        out[sl["W"]] = W_dot.ravel()
        out[sl["V"]] = V_dot.ravel()
        out[sl["xtilde0"]] = 0.0
        return F


# ----------------------------------------------------------------------------- time stepping
def rk4_step(f, t, y, h):
    """Kutta's 3/8 rule: torchdiffeq's ``rk4`` (``rk4_alt_step_func``), which aci uses."""
    k1 = f(t, y)
    k2 = f(t + h / 3, y + h * k1 / 3)
    k3 = f(t + 2 * h / 3, y + h * (k2 - k1 / 3))
    k4 = f(t + h, y + h * (k1 - k2 + k3))
    return y + (k1 + 3 * (k2 + k3) + k4) * h * 0.125


def classic_rk4_step(f, t, y, h):
    """The classic RK4 step (same cost, four evaluations)."""
    k1 = f(t, y)
    k2 = f(t + h / 2, y + h / 2 * k1)
    k3 = f(t + h / 2, y + h / 2 * k2)
    k4 = f(t + h, y + h * k3)
    return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def integrate(f, y, t0, t1, h, *, step=rk4_step):
    """``round((t1 - t0) / h)`` fixed steps of ``step`` from ``t0``; returns ``y(t1)``."""
    n_steps = max(1, round((t1 - t0) / h))
    h = (t1 - t0) / n_steps
    for k in range(n_steps):
        y = step(f, t0 + k * h, y, h)
    return y
