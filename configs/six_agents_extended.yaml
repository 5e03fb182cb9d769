# A six-agent chain with a cycle between two unpinned agents (agents 4 and 5 hear each other),
# learnt as configs/five_agents_extrapolation.yaml learns (policy evaluation at points every
# 0.1 s, slow actor), with every critic over its agent's extended neighbourhood
# (docs/method.md#critic-support): every agent with a directed path to it, and itself.
#
# Graph (a_ij = 1 iff agent i hears agent j), agent 1 pinned to the leader:
#   N_1 = {}, N_2 = {1}, N_3 = {2}, N_4 = {3, 5}, N_5 = {4}, N_6 = {5}.
# Extended supports: S_1 = {1}, S_2 = {1, 2}, S_3 = {1, 2, 3}, S_4 = S_5 = {1, ..., 5},
# S_6 = {1, ..., 6}: M_i = 3, 10, 21, 55, 55, 78 features in the full quadratic basis, so
# n_points = 150 > max M (policy evaluation needs more points than features).
#
# Deviations from the paper: no probe; the extended support; the stability-gated actor
# (docs/method.md#stability-gate); the cooperative start (Zhang, Lewis and Das, IEEE TAC
# 2011): u_i = -c K e_i with K the single agent's LQR gain at the origin (P = diag(0.5, 1),
# its known V*) and c = 1.05 / (2 min Re lambda(L + G)) = 1.3745
# (min Re lambda = 0.382), written as the own-error block P c / (d_i + a_i0). Check it
# (largest real part -0.86): python -m aci.check configs/six_agents_extended.yaml
# `--set agent_defaults.basis.support=neighbourhood` (and n_points 50) is the paper's basis.
name: six_agents_extended
seed: 0
graph:
  adjacency:
    - [0, 0, 0, 0, 0, 0]
    - [1, 0, 0, 0, 0, 0]
    - [0, 1, 0, 0, 0, 0]
    - [0, 0, 1, 0, 1, 0]
    - [0, 0, 0, 1, 0, 0]
    - [0, 0, 0, 0, 1, 0]
  pinning: [1, 0, 0, 0, 0, 0]
dynamics:
  kind: paper
identifier:
  kind: exact
  parameter_update: least_squares   # used by --set identifier.kind=concurrent
probe:
  amplitude: 0.0
solver:
  method: rk4_fused
  step_size: 1.0e-3
  duration: 60.0
  record_every: 0.01
  chunk: 1.0
  compile: true
scenarios:
  count: 4
  initial_state: uniform
  spread: 3.0
extrapolation:
  enabled: true
  points: around_state
  n_points: 150
  box: 1.0
  redraw_every: 0.1
  update: evaluation
  stability_gate: true          # each actor moves only as far as the linearised loop stays stable
agent_defaults:
  Q: 1.0
  R: 1.0
  basis: {kind: quadratic, cross_terms: true, support: extended}
  critic:
    nu: 0.005
    reset_floor: 0.0
    initial_weights: 1.0        # overwritten by the first evaluation at t = 0
  actor:
    eta_a: 0.2
    bound: .inf                 # no projection ball: the stability gate keeps the policies stabilising, and a
                                # ball smaller than the evaluated critics' weights holds the actor off them
    initial_weights: {own: [0.687234, 1.374468, 0]}   # c P / (d_i + a_i0), d_i + a_i0 = 1
agents:
  1:
    x0: [1.0, 1.0]
  2:
    x0: [3.0, -1.0]
    Q_neighbours: {1: 0.5}
  3:
    x0: [-1.0, 2.0]
    Q_neighbours: {2: 0.5}
  4:
    x0: [2.0, -2.0]
    Q_neighbours: {3: 0.5, 5: 0.5}
    actor: {initial_weights: {own: [0.343617, 0.687234, 0]}}   # d_4 + a_40 = 2
  5:
    x0: [-2.0, -1.0]
    Q_neighbours: {4: 0.5}
  6:
    x0: [1.0, -2.0]
    Q_neighbours: {5: 0.1}
