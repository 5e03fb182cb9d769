"""A lean, straightforward per-agent NumPy loop of the ACI right-hand side: a timing reference.

The benchmark's NumPy baseline (:mod:`benchmarks.numpy_baseline`) must be no slower than a plain
loop that someone would write from docs/method.md#graph in an afternoon, or the ratios against it
flatter aci. This is that loop, written separately from the baseline (it reads the config
itself): per agent, slices into one flat state precomputed once, the basis jacobian from
precomputed index arrays, and nothing vectorised across agents. It takes and returns the
baseline's agent-major flat layout (``NumpyACI``'s docstring), so that ``benchmarks/run.py`` can
check that both compute the same derivative before it times them in turn.

Only the paper's agent, quadratic bases, no projection bounds reached and no optional actor term
are handled (the benchmark's configuration); :func:`LeanLoop.from_config` refuses others.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def _monomials(n_blocks, n, cross):
    out = []
    for a in range(n_blocks):
        out += [(a * n + j, a * n + j) for j in range(n)]
        out += [(a * n + j, a * n + k) for j, k in itertools.combinations(range(n), 2)]
    if cross:
        for a, b in itertools.combinations(range(n_blocks), 2):
            out += [(a * n + j, b * n + j) for j in range(n)]
            out += [(a * n + j, b * n + k) for j in range(n) for k in range(n) if j != k]
    return out


def _mat(value, size):
    return float(value) * np.eye(size) if np.isscalar(value) else np.array(value, dtype=float)


class LeanLoop:
    """``rhs(t, y)`` of the five-agent closed loop with a Python loop over agents."""

    @classmethod
    def from_config(cls, cfg):
        if cfg.dynamics.kind != "paper":
            raise ValueError("the lean loop implements the paper's agent only")
        if any(a.actor.eta_a1 > 0 for a in cfg.agents):
            raise ValueError("the lean loop has no optional actor term (eta_a1 > 0)")
        self = cls()
        A = np.array(cfg.graph.adjacency, dtype=float)
        a0 = np.array(cfg.graph.pinning, dtype=float)
        N, n = len(A), 2
        ic = cfg.identifier
        self.dnn, Mf = ic.kind == "dnn", ic.n_hidden
        self.k_f, self.gain_v, self.beta = ic.k_f, ic.k_f * ic.alpha_f + ic.gamma_f, ic.beta_1f
        self.gwf, self.gvf = ic.gamma_wf, ic.gamma_vf
        p = cfg.probe
        self.amp = np.broadcast_to(np.asarray(p.amplitude, dtype=float), (N,))
        self.decay, self.off, self.shift = p.decay, p.off_after, p.shift
        self.N, self.Mf = N, Mf
        self.nbrs = [[(j, A[i, j]) for j in np.flatnonzero(A[i] > 0)] for i in range(N)]
        self.pin = a0
        self.agents, start = [], 0
        for i, a in enumerate(cfg.agents):
            hood = sorted({i, *np.flatnonzero(A[i] > 0).tolist()})
            pairs = _monomials(len(hood), n, a.basis.cross_terms)
            M = len(pairs)
            P = np.array([p for p, _ in pairs])
            Q = np.array([q for _, q in pairs])
            # L_sigma = sum over slots of coefficient * (d sigma / d e_slot)'
            coeff = np.repeat([a0[i] + A[i].sum() if j == i else -A[j, i] for j in hood], n)
            Qw = np.zeros((len(hood) * n, len(hood) * n))  # block-diagonal cost weight
            for slot, j in enumerate(hood):
                blk = slice(slot * n, slot * n + n)
                if j == i:
                    Qw[blk, blk] = _mat(a.Q, n)
                elif (j + 1) in a.Q_neighbours:
                    Qw[blk, blk] = A[i, j] * _mat(a.Q_neighbours[j + 1], n)
            R = float(np.asarray(a.R).reshape(-1)[0])
            sizes = [("x", n)]
            if self.dnn:
                sizes += [("xhat", n), ("W", (Mf + 1) * n), ("V", n * Mf), ("v", n), ("xt0", n)]
            sizes += [("Wc", M), ("G", M * M), ("Wa", M), ("cost", 1)]
            sl = {}
            for name, size in sizes:
                sl[name] = slice(start, start + size)
                start += size
            self.agents.append(dict(hood=hood, P=P, Q=Q, rows=np.arange(M), M=M, D=len(hood) * n,
                                    coeff=coeff, Qw=Qw, R=R, sl=sl, eta_c=a.critic.eta_c,
                                    nu=a.critic.nu, lam=a.critic.forgetting, eta_a=a.actor.eta_a,
                                    bound=a.actor.bound))
            if math.isfinite(ic.weight_bound):
                raise ValueError("the lean loop has no identifier projection (weight_bound)")
        self.size = start
        return self

    def rhs(self, t, y):
        N, n, Mf = self.N, 2, self.Mf
        ags = self.agents
        out = np.empty_like(y)
        x = [y[ag["sl"]["x"]] for ag in ags]
        e = []
        for i in range(N):
            ei = self.pin[i] * x[i]
            for j, w in self.nbrs[i]:
                ei = ei + w * (x[i] - x[j])
            e.append(ei)
        probing = t < self.off
        if probing:
            base = math.exp(-self.decay * t)
        F, ds_all, E_all, u_all = [], [], [], []
        for i, ag in enumerate(ags):
            sl = ag["sl"]
            E = np.concatenate([e[k] for k in ag["hood"]])
            P, Q = ag["P"], ag["Q"]
            ds = np.zeros((ag["M"], ag["D"]))
            ds[ag["rows"], P] += E[Q]
            ds[ag["rows"], Q] += E[P]
            grad = (ds.T @ y[sl["Wa"]]) * ag["coeff"]  # L_sigma Wa, blockwise, (D,)
            xi = x[i]
            c = math.cos(2 * xi[0]) + 2
            Lw = grad.reshape(-1, n).sum(0)  # L_sigma Wa (n,)
            u = -0.5 / ag["R"] * c * Lw[1]
            if probing:
                tt = t + self.shift * (i + 1)
                pr = self.amp[i] * base * (math.sin(tt) ** 2 * math.cos(tt)
                                           + math.sin(2 * tt) ** 2 * math.cos(0.1 * tt)
                                           + math.sin(-1.2 * tt) ** 2 * math.cos(0.5 * tt)
                                           + math.sin(tt) ** 5)
            else:
                pr = 0.0
            ua = u + pr
            f0 = -xi[0] + xi[1]
            f1 = -0.5 * xi[0] - 0.5 * xi[1] * (1 - c * c)
            out[sl["x"]] = (f0, f1 + c * ua)
            if self.dnn:
                xhat = y[sl["xhat"]]
                W = y[sl["W"]].reshape(Mf + 1, n)
                V = y[sl["V"]].reshape(n, Mf)
                xt = xi - xhat
                act = 1.0 / (1.0 + np.exp(-(xhat @ V)))
                slope = act * (1 - act)
                fhat = W[:Mf].T @ act + W[Mf]
                mu = self.k_f * (xt - y[sl["xt0"]]) + y[sl["v"]]
                xhat_dot = fhat + mu
                Fi = xhat_dot.copy()
                xhat_dot[1] += c * ua
                Fi[1] += c * u
                out[sl["xhat"]] = xhat_dot
                out[sl["v"]] = self.gain_v * xt + self.beta * np.sign(xt)
                a = np.zeros(Mf + 1)
                a[:Mf] = slope * (xhat_dot @ V)
                out[sl["W"]] = self.gwf * np.outer(a, xt).ravel()
                out[sl["V"]] = self.gvf * np.outer(xhat_dot, (W[:Mf] @ xt) * slope).ravel()
                out[sl["xt0"]] = 0.0
            else:
                Fi = np.array([f0, f1 + c * u])
            F.append(Fi), ds_all.append(ds), E_all.append(E), u_all.append(u)
        ups = []
        for k in range(N):
            uk = self.pin[k] * F[k]
            for j, w in self.nbrs[k]:
                uk = uk + w * (F[k] - F[j])
            ups.append(uk)
        for i, ag in enumerate(ags):
            sl, M = ag["sl"], ag["M"]
            omega = ds_all[i] @ np.concatenate([ups[k] for k in ag["hood"]])
            E = E_all[i]
            r = E @ ag["Qw"] @ E + ag["R"] * u_all[i] ** 2
            Wc, Wa = y[sl["Wc"]], y[sl["Wa"]]
            G = y[sl["G"]].reshape(M, M)
            delta = r + Wc @ omega
            go = G @ omega
            norm = 1.0 + ag["nu"] * (omega @ go)
            out[sl["Wc"]] = -ag["eta_c"] * delta / norm * go
            out[sl["G"]] = (ag["eta_c"] * ag["lam"] * G - ag["eta_c"] / norm * np.outer(go, go)).ravel()
            wa_dot = -ag["eta_a"] * (Wa - Wc)
            nw = Wa @ Wa
            if nw >= ag["bound"] ** 2 and Wa @ wa_dot > 0:
                wa_dot = wa_dot - (Wa @ wa_dot) / nw * Wa
            out[sl["Wa"]] = wa_dot
            out[sl["cost"]] = r
        return out
