"""The Nash oracle (docs/nash.md) on configs: per agent, what its Nash value needs of a basis.

    PYTHONPATH=. python experiments/nash_oracle.py configs/five_agents.yaml configs/seven_agents.yaml

For each config: its agents linearised at the origin (aci.nash.nash_of_loop), the equilibrium
reached from the cooperative regulator (scheme, iterations, the loop's largest real part, the
best-response residual), and the same from the per-agent LQR start (``initial_weights: lqr``:
``u_i = -(d_i + a_i0) R_i^-1 B_i' P_i e_i``, ``P_i`` the LQR of ``(A_i, (d_i + a_i0) B_i)``). Then per
agent: its neighbourhood ``E_i``, its upstream agents (itself and every agent with a path to
it), the support of its Nash value and of its Nash policy, and the
projection of the value onto the config's basis (the residual and the largest missing monomials).
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.linalg

from aci.config import load_config
from aci.experiment import build
from aci.nash import NashError, linearised_network, solve_nash, upstream_agents


def own_lqr_start(net) -> np.ndarray:
    """The per-agent LQR start's gains on ``e`` (aci/admissible.py's policy near the origin)."""
    g, n, N = net.graph, net.n_states, net.n_agents
    K = np.zeros((N, net.n_inputs, N * n))
    for i in range(N):
        Bi = (g.in_degree[i] + g.pinning[i]) * net.B[i]
        Q = net.state_weights[i, g.self_slot[i]]
        P = scipy.linalg.solve_continuous_are(net.A[i], Bi, Q, net.R[i])
        K[i, :, i * n:(i + 1) * n] = np.linalg.solve(net.R[i], Bi.T @ P)
    return K


def one_based(agents) -> list[int]:
    return [a + 1 for a in agents]


def report(path: str) -> None:
    ex = build(load_config(path))
    net = linearised_network(ex)
    print(f"\n== {path}: {net.n_agents} agents, linearised at the origin")
    for label, start in (("cooperative regulator", None), ("per-agent LQR", own_lqr_start(net))):
        try:
            res = solve_nash(net, start=start)
        except NashError as err:
            print(f"from the {label} start: {err}")
            continue
        coupling = f" (c = {res.coupling:.4g})" if res.coupling is not None else ""
        print(f"from the {label} start{coupling}: {res.scheme}, {res.iterations} iterations, "
              f"largest real part {res.max_real_part:+.5f}, best-response residual "
              f"{res.residual:.2g}" + (f"; failed first: {res.failures}" if res.failures else ""))
    res = solve_nash(net)
    bases = list(ex.loop.critic.basis.bases)
    print(f"{'agent':>5}  {'E_i':<14} {'upstream':<22} {'value support':<22} {'policy support':<18} "
          f"{'residual':>8}  largest missing monomials (coefficient)")
    for i in range(net.n_agents):
        hood = net.graph.neighbourhood(i)
        try:
            proj = res.projection(i, bases[i])
            missing = ", ".join(f"{name} ({c:+.3f})" for name, c in proj.missing[:3])
            residual = f"{proj.residual:8.3f}"
        except NashError as err:  # a basis the projection does not read (mlp, user classes)
            residual, missing = "     n/a", str(err)
        up = one_based(upstream_agents(net.graph, i))
        print(f"{i + 1:>5}  {str(one_based(hood)):<14} {str(up):<22} {str(one_based(res.support(i))):<22} "
              f"{str(one_based(res.policy_support(i))):<22} {residual}  {missing}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("configs", nargs="+")
    for path in p.parse_args(argv).configs:
        report(path)


if __name__ == "__main__":
    main()
