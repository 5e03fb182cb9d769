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

Structure: ``u_i`` reads the states ``D_i`` (``i`` and, for ``k`` in its support ``S_i``, ``k``
and ``k``'s in-neighbours), so ``J``'s block row ``i`` is zero outside ``D_i``, and ``J`` is block
lower-triangular in the strongly connected components (SCCs) of "``i`` reads ``j``" in topological
order: its eigenvalues are those of the SCC diagonal blocks. The policy Jacobian is kept per agent
on ``D_i`` only, (N, m, D, n, M) with ``D = max |D_i|`` (one backward per input component and
colour of agents with disjoint ``D_i``), the largest real part is the largest over the SCC blocks,
and agent ``i``'s line-search step re-solves only ``i``'s SCC. This is the dense computation's
answer to rounding, and the targets (comparisons with the bound) are the same
(tests/test_stability_gate_scc.py).

Information: the test needs every agent's model linearisation, ``g_j(0)`` and current weights
in its SCC, and every SCC's largest real part, i.e. a central checker (or every agent's messages
to all); compute: per scenario and evaluation one eigenvalue problem per SCC (size ``n |SCC|``),
and where the full step fails, ``K + 2`` more of size ``n |SCC_i|`` per agent ``i``. Where one
SCC holds most agents that is still ``N (K + 2)`` problems of nearly the dense size
(docs/results/random-graphs.md#a-thousand-agents).

Large SCCs (``extrapolation.gate_joint_above``, more than 20 agents by default): the agents of such
an SCC take one common step, ``T_c = Wa_c + s_c (Wc_c - Wa_c)`` for all its members ``c`` at once
(at the position of its first member in the sweep), ``s_c`` the largest of ``1, ..., 2^-K`` that
passes, tried in turn: at most ``K + 1`` eigenvalue problems of size ``n |SCC|`` per evaluation,
not ``|SCC| (K + 2)``. An SCC of more than ``extrapolation.gate_sparse_above`` agents (200) has its
rightmost eigenvalue from ``scipy.sparse.linalg.eigs(which='LR')`` on the sparse block (ARPACK,
a fixed start vector, so runs repeat), dense where ARPACK does not converge. Both apply to no SCC
of the small networks (the paper's five agents, the random graphs of 4-10 agents), whose gate is
the per-agent search above.
"""

from __future__ import annotations

import numpy as np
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
    joint_above : int
        An SCC of more agents takes one common step (module docstring).
    sparse_above : int
        An SCC of more agents: its rightmost eigenvalue by the sparse solver.
    """

    def __init__(self, margin: float = 0.05, halvings: int = 6, joint_above: int = 20, sparse_above: int = 200):
        self.margin, self.halvings = float(margin), int(halvings)
        self.joint_above, self.sparse_above = int(joint_above), int(sparse_above)
        self._structure = None

    # ------------------------------------------------------------------ structure, once
    @staticmethod
    def dependencies(loop) -> list[list[int]]:
        """``D_i``: the agents whose states ``u_i`` reads, sorted: ``i`` itself and, for ``k`` in
        the support ``S_i``, ``k`` and its in-neighbours (``e_k`` is ``Upsilon_k``)."""
        N = loop.n_agents
        hood = loop.ops.neighbourhood_index.cpu().numpy()
        heard = loop.ops.in_index.cpu().numpy()
        deps = []
        for i in range(N):
            d = {i}
            for k in hood[i]:
                if k < N:  # N pads
                    d.add(int(k))
                    d.update(int(j) for j in heard[k] if j < N)
            deps.append(sorted(d))
        return deps

    def structure(self, loop) -> dict:
        """The sparse policy Jacobian and the SCC blocks, computed once per loop.

        ``dep`` (N, D): ``D_i`` padded with ``N``; ``own`` (N,): the slot of ``i`` in ``D_i``;
        ``policy`` (N, m, D, n, M): ``d u_{i,a} / d x_{dep[i,d],c}`` at ``x = 0`` for ``Wa_i = e_k``
        (zero on padding); ``blocks``: per SCC size ``s`` the SCCs' members (G, s) and, for members
        ``p, q``, the slot of ``q`` in ``D_p`` or ``D`` (a zero slot) (G, s, s); ``scc`` (N,) the
        flat SCC of each agent, ``where`` per agent its (size group, SCC in group, position)."""
        if self._structure is not None:
            return self._structure
        N = loop.n_agents
        dtype, device = loop.state_weights.dtype, loop.state_weights.device
        deps = self.dependencies(loop)
        D = max(len(d) for d in deps)
        dep = np.full((N, D), N, dtype=np.int64)
        for i, d in enumerate(deps):
            dep[i, : len(d)] = d
        own = np.array([d.index(i) for i, d in enumerate(deps)])
        policy = self._sparse_policy_jacobian(loop, deps, D, dtype, device)
        # scipy only here: a run without the gate (and ``import aci``) needs none (pyproject: the lqr extra)
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import connected_components

        # J_{ij} != 0 only for j in D_i: its SCCs (in any order) give its eigenvalues
        rows = np.repeat(np.arange(N), [len(d) for d in deps])
        edges = csr_matrix((np.ones(len(rows)), (rows, np.concatenate(deps))), shape=(N, N))
        n_scc, label = connected_components(edges, directed=True, connection="strong")
        members = [np.flatnonzero(label == c) for c in range(n_scc)]
        blocks, where, flat = [], [None] * N, np.empty(N, dtype=np.int64)
        offset = 0
        for s in sorted({len(c) for c in members}):
            group = [c for c in members if len(c) == s]
            slots = np.full((len(group), s, s), D, dtype=np.int64)
            for g, c in enumerate(group):
                for p, a in enumerate(c):
                    pos = {j: d for d, j in enumerate(deps[a])}
                    for q, b in enumerate(c):
                        slots[g, p, q] = pos.get(int(b), D)
                    where[a] = (len(blocks), g, p)
                    flat[a] = offset + g
            blocks.append((torch.as_tensor(np.stack(group), device=device), torch.as_tensor(slots, device=device)))
            offset += len(group)
        self._structure = {"dep": torch.as_tensor(dep, device=device), "own": torch.as_tensor(own, device=device),
                           "policy": policy, "blocks": blocks, "where": where, "scc": flat, "n_scc": offset}
        return self._structure

    @staticmethod
    def _sparse_policy_jacobian(loop, deps, D, dtype, device) -> torch.Tensor:
        """(N, m, D, n, M) by autograd, one backward per input component and colour: agents with
        disjoint ``D_i`` share a backward (each ``x_j`` then has one agent's derivative only)."""
        N, n, m, M = loop.n_agents, loop.n_states, loop.n_inputs, loop.n_basis
        colours, used = [], []
        for i, d in enumerate(deps):
            c = next((c for c, reads in enumerate(used) if not reads[d].any()), None)
            if c is None:
                c = len(used)
                colours.append([])
                used.append(np.zeros(N, dtype=bool))
            colours[c].append(i)
            used[c][d] = True
        policy = torch.zeros(N, m, D, n, M, dtype=dtype, device=device)
        unit = torch.eye(M, dtype=dtype, device=device)[:, None, :].expand(M, N, M) * loop.critic.mask
        with torch.enable_grad():
            x = torch.zeros(M, N, n, dtype=dtype, device=device, requires_grad=True)
            u = loop.policy_terms(loop.ops.upsilon(x), x, unit)[-1]  # (M, N, m)
            for agents, reads in zip(colours, used, strict=True):
                for a in range(m):
                    grad = torch.autograd.grad(u[:, agents, a].sum(), x, retain_graph=True)[0]  # (M, N, n)
                    if bool((grad[:, torch.as_tensor(~reads, device=device)] != 0).any()):
                        raise RuntimeError("stability gate: a policy reads states outside the agents "
                                           "StabilityGate.dependencies names; extend it")
                    for i in agents:
                        policy[i, a, : len(deps[i])] = grad[:, deps[i]].permute(1, 2, 0)
        return policy.detach()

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

    # ------------------------------------------------------------------ the linearisation
    def rows(self, loop, actor_weights: torch.Tensor, drift: torch.Tensor, agents=None) -> torch.Tensor:
        """Rows of ``J`` in the sparse layout (B, A, n, D + 1, n): ``J_{i, dep[i, d]}`` at slot ``d``,
        slot ``D`` zero; ``actor_weights`` (B, A, M) and ``drift`` (B, A, n, n) of ``agents``
        (default all ``N``)."""
        st = self.structure(loop)
        idx = slice(None) if agents is None else agents
        P, own = st["policy"][idx], st["own"][idx]
        du = torch.einsum("iajck,bik->biajc", P, actor_weights)  # (B, A, m, D, n)
        n = drift.shape[-1]
        g0 = loop.dynamics.input_gain(torch.zeros(1, loop.n_agents, n, dtype=drift.dtype,
                                                  device=drift.device))[0][idx]  # (A, n, m)
        J = torch.einsum("ida,biajc->bidjc", g0, du)
        J = torch.cat([J, torch.zeros_like(J[..., :1, :])], dim=-2)
        A = J.shape[1]
        own_slot = own[None, :, None, None, None].expand(J.shape[0], A, n, 1, n)
        return J.scatter_add(-2, own_slot, drift[..., None, :])

    def jacobian(self, loop, actor_weights: torch.Tensor, drift: torch.Tensor) -> torch.Tensor:
        """The linearised loop ``J`` (B, N n, N n), dense, for ``actor_weights`` (B, N, M) and the
        drift linearisation ``drift`` (B, N, n, n)."""
        st = self.structure(loop)
        R = self.rows(loop, actor_weights, drift)[..., :-1, :]  # (B, N, n, D, n)
        B, N, n, D, _ = R.shape
        J = torch.zeros(N, N + 1, B, n, n, dtype=R.dtype, device=R.device)  # column N takes the padding
        J[torch.arange(N, device=R.device)[:, None], st["dep"]] = R.permute(1, 3, 0, 2, 4)
        return J[:, :N].permute(2, 0, 3, 1, 4).reshape(B, N * n, N * n)

    @staticmethod
    def _largest_real_part(blocks: torch.Tensor) -> torch.Tensor:
        """(..., k, k) -> (...,): NaN where a block is not finite."""
        finite = torch.isfinite(blocks).all(-1).all(-1)
        eye = -torch.eye(blocks.shape[-1], dtype=blocks.dtype, device=blocks.device)
        re = torch.linalg.eigvals(torch.where(finite[..., None, None], blocks, eye)).real.amax(-1)
        return torch.where(finite, re, torch.full_like(re, float("nan")))

    @staticmethod
    def _sparse_largest_real_part(blocks: torch.Tensor) -> torch.Tensor:
        """(..., k, k) -> (...,) by ARPACK (``which='LR'``, one eigenvalue, 40 Lanczos-Arnoldi vectors,
        tolerance 1e-12, a fixed start vector), each block in turn; dense where ARPACK does not
        converge; NaN where a block is not finite. On the thousand-agent graph's 1058 x 1058 block
        ~0.1 s against 0.3-1.5 s dense, within 1e-13 of the dense rightmost real part."""
        from scipy.sparse import csr_matrix  # scipy only here, as in structure()
        from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, eigs

        flat = blocks.reshape(-1, *blocks.shape[-2:])
        k = flat.shape[-1]
        start = np.random.default_rng(0).standard_normal(k)
        out = []
        for block in flat:
            if not bool(torch.isfinite(block).all()):
                out.append(float("nan"))
                continue
            try:
                values = eigs(csr_matrix(block.cpu().numpy()), k=1, which="LR", ncv=min(k, 40), tol=1e-12,
                              maxiter=20 * k, v0=start, return_eigenvectors=False)
                out.append(float(values.real.max()))
            except (ArpackNoConvergence, ArpackError):
                out.append(float(torch.linalg.eigvals(block).real.amax()))
        return torch.tensor(out, dtype=blocks.dtype, device=blocks.device).reshape(blocks.shape[:-2])

    def _block_real_part(self, blocks: torch.Tensor, n_states: int) -> torch.Tensor:
        """(..., s n, s n) -> (...,): dense, or sparse for an SCC of more than ``sparse_above`` agents."""
        size = blocks.shape[-1] // n_states
        sparse = size > self.sparse_above and blocks.shape[-1] > 2
        return self._sparse_largest_real_part(blocks) if sparse else self._largest_real_part(blocks)

    @staticmethod
    def _gather(R: torch.Tensor, members: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """SCC blocks (B, G, s n, s n) from rows ``R`` (B, N, n, D + 1, n)."""
        B, _, n = R.shape[:3]
        G, s = members.shape
        blocks = R.permute(1, 3, 0, 2, 4)[members[:, :, None], slots]  # (G, s, s, B, n, n)
        return blocks.permute(3, 0, 1, 4, 2, 5).reshape(B, G, s * n, s * n)

    def scc_real_parts(self, loop, R: torch.Tensor) -> torch.Tensor:
        """Each SCC block's largest real part (B, n_scc), flat order of ``structure()['scc']``."""
        return torch.cat([self._block_real_part(self._gather(R, mem, sl), loop.n_states)
                          for mem, sl in self.structure(loop)["blocks"]], dim=1)

    @staticmethod
    def _total(scc_parts: torch.Tensor, row_finite: torch.Tensor) -> torch.Tensor:
        re = scc_parts.amax(1)  # NaN propagates
        return torch.where(row_finite.all(1), re, torch.full_like(re, float("nan")))

    @staticmethod
    def _row_finite(R: torch.Tensor) -> torch.Tensor:
        return torch.isfinite(R).flatten(2).all(-1)  # (B, A)

    def max_real_part(self, loop, actor_weights: torch.Tensor, drift: torch.Tensor) -> torch.Tensor:
        """The largest real part of ``J``'s eigenvalues (B,), that of its SCC blocks; NaN where
        ``J`` is not finite."""
        R = self.rows(loop, actor_weights, drift)
        return self._total(self.scc_real_parts(loop, R), self._row_finite(R))

    def __call__(self, loop, parts: dict, critic_weights: torch.Tensor) -> torch.Tensor:
        """The gated targets (B, N, M) from the evaluated ``critic_weights`` and ``parts``'
        actor weights (module docstring)."""
        Wa = parts["actor_weights"]
        if torch.equal(critic_weights, Wa):  # every actor stands still (e.g. no model ready): nothing to gate
            return critic_weights
        B, N, M = Wa.shape
        drift = self.drift_jacobian(loop, parts)
        st = self.structure(loop)
        steps = 2.0 ** -torch.arange(self.halvings + 1, dtype=Wa.dtype, device=Wa.device)  # (S,)
        S = steps.shape[0]
        R = self.rows(loop, Wa, drift)
        parts_re, finite = self.scc_real_parts(loop, R), self._row_finite(R)
        bound = self._total(parts_re, finite).clamp_min(-self.margin)  # (B,)
        R_full = self.rows(loop, critic_weights, drift)
        full_re = self.scc_real_parts(loop, R_full)
        full = self._total(full_re, self._row_finite(R_full)) <= bound
        if bool(full.all()):  # the common case: all at s = 1
            return critic_weights
        target = Wa.clone()
        tried = torch.cat([steps, steps.new_zeros(1)])  # s = 0 last: the target where no step passes
        alone = self._single_agent_candidates(loop, Wa, critic_weights, drift, tried)
        for i in range(N):
            g, c, p = st["where"][i]
            members, slots = st["blocks"][g][0][c], st["blocks"][g][1][c]
            flat = int(st["scc"][i])
            if len(members) > self.joint_above:
                if p == 0:  # the SCC's first member: one step for all of them
                    self._joint_step(loop, Wa, critic_weights, drift, steps, bound, members, slots, flat,
                                     full_re[:, flat], R, parts_re, finite, target)
                continue
            if len(members) == 1:  # its block is its own row: computed for all such agents at once
                candidates, Ri, block_re = (v[alone["slot"][i]] for v in (alone["candidates"], alone["rows"],
                                                                          alone["block_re"]))
            else:
                step = critic_weights[:, i] - Wa[:, i]  # (B, M)
                candidates = Wa[:, None, i] + tried[None, :, None] * step[:, None]  # (B, S + 1, M)
                Ri = self.rows(loop, candidates.reshape(B * (S + 1), 1, M),
                               drift[:, None, i].repeat_interleave(S + 1, 0), agents=[i])  # (B (S+1), 1, ...)
                Rc = R[:, members].repeat_interleave(S + 1, 0)  # the SCC's rows, agent i's replaced
                Rc[:, p] = Ri[:, 0]
                block_re = self._largest_real_part(
                    self._gather(Rc, torch.arange(len(members), device=Wa.device)[None], slots[None]))[:, 0]
            others = parts_re.clone()
            others[:, flat] = -torch.inf
            others_finite = finite.clone()
            others_finite[:, i] = True
            re = torch.maximum(others.amax(1)[:, None], block_re.reshape(B, S + 1))  # NaN propagates
            row_ok = self._row_finite(Ri).reshape(B, S + 1) & others_finite.all(1)[:, None]
            re = torch.where(row_ok, re, torch.full_like(re, float("nan")))
            ok = re[:, :S] <= bound[:, None]  # NaN compares False
            pick = torch.where(ok.any(1), ok.to(Wa.dtype).argmax(1), torch.full_like(ok[:, 0], S, dtype=torch.long))
            rows = torch.arange(B, device=Wa.device)
            target[:, i] = candidates[rows, pick]
            chosen = rows * (S + 1) + pick
            R[:, i] = Ri[chosen, 0]
            parts_re[:, flat] = block_re[chosen]
            finite[:, i] = self._row_finite(Ri)[chosen, 0]
        return torch.where(full[:, None, None], critic_weights, target)

    def _single_agent_candidates(self, loop, Wa, critic_weights, drift, tried) -> dict:
        """For every agent that is an SCC by itself, its line search's candidates (B, S + 1, M),
        rows (B (S + 1), 1, n, D + 1, n) and block real parts (B (S + 1),), as the per-agent search
        computes them, in one batch (its own block depends on nothing the sweep changes);
        ``slot[i]`` indexes them."""
        st = self.structure(loop)
        agents = [int(m[0]) for mem, _ in st["blocks"] if mem.shape[1] == 1 for m in mem]
        out = {"slot": {a: k for k, a in enumerate(agents)}, "candidates": [], "rows": [], "block_re": []}
        if not agents:
            return out
        B, _, M = Wa.shape
        S1 = tried.shape[0]
        index = torch.as_tensor(agents, device=Wa.device)
        step = critic_weights[:, index] - Wa[:, index]  # (B, A, M)
        candidates = Wa[:, index, None] + tried[None, None, :, None] * step[:, :, None]  # (B, A, S + 1, M)
        cand = candidates.permute(1, 0, 2, 3).reshape(len(agents), B * S1, M)  # (A, B (S+1), M)
        drift_a = drift[:, index].permute(1, 0, 2, 3).repeat_interleave(S1, 1)  # (A, B (S+1), n, n)
        rows = torch.stack([self.rows(loop, cand[k][:, None], drift_a[k][:, None], agents=[a])
                            for k, a in enumerate(agents)])  # (A, B (S+1), 1, n, D + 1, n)
        own = st["own"][index]  # its own slot
        blocks = rows[:, :, 0].gather(-2, own[:, None, None, None, None].expand(
            len(agents), B * S1, rows.shape[3], 1, rows.shape[5]))[..., 0, :]  # (A, B (S+1), n, n)
        block_re = self._largest_real_part(blocks)  # (A, B (S+1))
        out.update(candidates=candidates.permute(1, 0, 2, 3), rows=rows, block_re=block_re)
        return out

    def _joint_step(self, loop, Wa, critic_weights, drift, steps, bound, members, slots, flat, full_block_re,
                    R, parts_re, finite, target) -> None:
        """One common step ``s`` for the members of a large SCC (module docstring): ``1, 1/2, ...``
        in turn until every scenario has one that passes; ``s = 0`` (the actors stand still) where
        none does. Updates ``R``, ``parts_re``, ``finite`` and ``target`` in place."""
        B = Wa.shape[0]
        own = torch.arange(len(members), device=Wa.device)[None]
        step = critic_weights[:, members] - Wa[:, members]  # (B, s, M)
        others = parts_re.clone()
        others[:, flat] = -torch.inf
        others_finite = finite.clone()
        others_finite[:, members] = True
        others_max, others_ok = others.amax(1), others_finite.all(1)  # (B,)
        done = torch.zeros(B, dtype=torch.bool, device=Wa.device)
        for s in steps:
            candidates = Wa[:, members] + s * step  # (B, s, M)
            Rm = self.rows(loop, candidates, drift[:, members], agents=members)  # (B, s, n, D + 1, n)
            if torch.equal(candidates, critic_weights[:, members]):  # the full step's block, computed already
                block_re = full_block_re
            else:
                block_re = self._block_real_part(self._gather(Rm, own, slots[None]), loop.n_states)[:, 0]  # (B,)
            rows_ok = self._row_finite(Rm).all(1)
            re = torch.where(rows_ok & others_ok, torch.maximum(others_max, block_re),
                             torch.full_like(block_re, float("nan")))
            ok = (re <= bound) & ~done  # NaN compares False
            if bool(ok.any()):
                sel = ok.nonzero()[:, 0]
                target[sel[:, None], members[None]] = candidates[sel]
                R[sel[:, None], members[None]] = Rm[sel]
                parts_re[sel, flat] = block_re[sel]
                finite[sel[:, None], members[None]] = self._row_finite(Rm)[sel]
            done |= ok
            if bool(done.all()):
                break
