"""The critic support (docs/method.md#critic-support) on configs/six_agents_extended.yaml.

Runs the config with a given ``basis.support`` (and any other overrides) and prints, as one JSON
line: per scenario ``max_i ||x_i(t)||`` over the second half of the run (``t in [30, 60]`` for
60 s), the final ``max_i ||x_i||`` and the largest real part of the closed loop linearised at
the origin under the final actor weights (what ``python -m aci.check`` computes for the initial
ones). With ``--nash`` it also solves the LQ graphical game of the network linearised at the
origin by simultaneous policy iteration from the cooperative start (docs/method.md#critic-support)
and reports its loop's largest real part, the blocks of each Nash ``P_i`` and, for quadratic
bases, how far the learnt ``P_i`` (from the final actor weights) lie from it::

    python experiments/critic_support.py --out runs/support_extended \\
        --set agent_defaults.basis.support=extended --set solver.step_size=0.01 \\
        --set solver.record_every=0.05 --set solver.compile=false --set scenarios.count=3 --nash
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aci.api import run  # noqa: E402
from aci.basis import QuadraticBasis  # noqa: E402
from aci.config import agent_dynamics, apply_overrides, from_dict, load_raw  # noqa: E402
from aci.dynamics import build_dynamics, linearisation  # noqa: E402
from aci.experiment import build  # noqa: E402

CONFIG = ROOT / "configs" / "six_agents_extended.yaml"


def final_linearised_max_real(cfg, actor_weights: np.ndarray) -> list[float]:
    """Per scenario: the largest real part of ``d x'/d x`` at ``x = 0`` under ``actor_weights``
    (B, N, M), no probe."""
    ex = build(cfg)
    loop = ex.loop
    sl = loop.layout.slices["x"]
    N, n = loop.n_agents, loop.n_states
    out = []
    for b in range(actor_weights.shape[0]):
        parts = loop.layout.unpack(ex.initial_state[b:b + 1].clone())
        parts["actor_weights"] = torch.as_tensor(actor_weights[b:b + 1], dtype=torch.float64)
        y0 = loop.layout.pack(parts)

        def xdot(x, y0=y0):
            y = y0.clone()
            y[:, sl] = x
            return loop(torch.tensor(0.0, dtype=y.dtype), y)[:, sl]

        J = torch.autograd.functional.jacobian(xdot, torch.zeros(1, N * n, dtype=torch.float64))
        out.append(float(np.linalg.eigvals(J[0, :, 0, :].numpy()).real.max()))
    return out


def nash(cfg, graph, *, tolerance=1e-13, max_iterations=500):
    """The linearised network's LQ graphical game by simultaneous policy iteration: returns the
    ``P_i`` (N n, N n) over ``e``, the loop's largest real part and the best-response residual.

    ``e' = M Abar M^-1 e + sum_i Bhat_i u_i`` with ``M = (L + G) kron I_n``; the start is the
    cooperative regulator ``u_i = -c K e_i``, ``c = 1.05 / (2 min Re lambda(L + G))``, ``K`` the
    LQR gain of agent 1's linearisation with its ``Q``, ``R``."""
    N = graph.n_agents
    pairs = [linearisation(build_dynamics(d)) for d in agent_dynamics(cfg)]
    A = np.stack([a.numpy() for a, _ in pairs])
    B = np.stack([b.numpy() for _, b in pairs])
    n = A.shape[-1]
    M = np.kron(graph.pinned_laplacian, np.eye(n))
    Ae = M @ scipy.linalg.block_diag(*A) @ np.linalg.inv(M)
    Bh = [M[:, i * n:(i + 1) * n] @ B[i] for i in range(N)]
    Q, R = [], []
    for i, a in enumerate(cfg.agents):
        Qi = np.zeros((N * n, N * n))
        Qi[i * n:(i + 1) * n, i * n:(i + 1) * n] = a.Q * np.eye(n)
        for j, q in a.Q_neighbours.items():
            Qi[(j - 1) * n:j * n, (j - 1) * n:j * n] += graph.adjacency[i, j - 1] * q * np.eye(n)
        Q.append(Qi)
        R.append(np.atleast_2d(a.R))
    P1 = scipy.linalg.solve_continuous_are(A[0], B[0], np.eye(n) * cfg.agents[0].Q, R[0])
    c = 1.05 / (2 * np.linalg.eigvals(graph.pinned_laplacian).real.min())
    K = []
    for i in range(N):
        Ki = np.zeros((B.shape[-1], N * n))
        Ki[:, i * n:(i + 1) * n] = c * np.linalg.solve(R[0], B[0].T @ P1)
        K.append(Ki)
    for _ in range(max_iterations):
        Acl = Ae - sum(Bh[j] @ K[j] for j in range(N))
        if np.linalg.eigvals(Acl).real.max() >= 0:
            raise RuntimeError("policy iteration lost stability")
        P = [scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Q[i] + K[i].T @ R[i] @ K[i]))
             for i in range(N)]
        new = [np.linalg.solve(R[i], Bh[i].T @ P[i]) for i in range(N)]
        residual = max(np.abs(new[i] - K[i]).max() for i in range(N))
        K = new
        if residual < tolerance:
            break
    Acl = Ae - sum(Bh[j] @ K[j] for j in range(N))
    return P, float(np.linalg.eigvals(Acl).real.max()), float(residual)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--nash", action="store_true", help="compare with the linearised LQ game")
    args = p.parse_args(argv)
    cfg = from_dict(apply_overrides(load_raw(CONFIG), args.overrides))
    start = time.perf_counter()
    res = run(cfg, args.out, figures=False)
    wall = time.perf_counter() - start
    tr = res.trajectory
    norms = np.linalg.norm(tr.x, axis=-1)  # (T, B, N)
    late = tr.times >= tr.times[-1] / 2
    report = {"status": res.status, "wall_s": round(wall, 1), "T": float(tr.times[-1]),
              "window": [float(tr.times[late][0]), float(tr.times[-1])],
              "max_norm_in_window": norms[late].max(axis=(0, 2)).tolist(),
              "final_max_norm": norms[-1].max(axis=-1).tolist(),
              "linearised_max_real_final": final_linearised_max_real(cfg, tr.actor_weights[-1]),
              "overrides": args.overrides}
    if args.nash:
        graph = build(cfg).graph
        P, real, residual = nash(cfg, graph)
        n = tr.x.shape[-1]
        report["nash"] = {"max_real": real, "best_response_residual": residual, "blocks": [
            [j + 1 for j in range(graph.n_agents) if np.abs(P[i][j * n:(j + 1) * n]).max() > 1e-9]
            for i in range(graph.n_agents)]}
        if all(a.basis.kind == "quadratic" and a.basis.cross_terms for a in cfg.agents):
            gaps = []
            for b in range(tr.x.shape[1]):
                row = []
                for i in range(graph.n_agents):
                    S = graph.support(i)
                    C = QuadraticBasis(len(S), n).coefficients.numpy()
                    learnt = np.einsum("m,mde->de", tr.actor_weights[-1, b, i, :C.shape[0]], C)
                    idx = np.concatenate([np.arange(k * n, (k + 1) * n) for k in S])
                    # P_i outside the support's blocks is what the basis cannot hold: compare all.
                    full = np.zeros_like(P[i])
                    full[np.ix_(idx, idx)] = learnt
                    row.append(float(np.abs(full - P[i]).max() / np.abs(P[i]).max()))
                gaps.append(row)
            report["nash"]["relative_gap_per_agent"] = gaps
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
