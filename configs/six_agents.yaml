# A six-agent network of the paper's agent (docs/method.md#agent) that the per-agent LQR start cannot
# handle and the cooperative start can (docs/extending.md#cooperative). Check it before
# running: python -m aci.check configs/six_agents.yaml
#
# Graph (a_ij = 1 iff agent i hears agent j), only agent 1 pinned to the leader:
#   N_1 = {}, N_2 = {1}, N_3 = {2}, N_4 = {3, 5}, N_5 = {4}, N_6 = {5}.
# Agents 4 and 5 hear each other (a cycle) below the chain 1 -> 2 -> 3, and agent 6 follows 5.
# min Re lambda(L + G) = 0.382 (the pair's block [[2, -1], [-1, 1]]), so c_min = 1 / (2 * 0.382) = 1.309
# and c = 1.05 c_min = 1.374.
#
# Deviation from the paper: the initial weights are the cooperative regulator of Zhang, Lewis and
# Das (IEEE TAC 56(8), 2011): agent i's own-error block holds c / (d_i + a_i0) P, with P the
# Riccati solution of the agent's linearisation at the origin (Q = I, R = 1), every other weight 0,
# so that u_i = -c K e_i near the origin (aci/admissible.py). The paper starts every weight at 1.
# With initial_weights: lqr instead, the linearised loop is not admissible (aci.check exits 1).
# The gains are those of configs/seven_agents.yaml.
name: six_agents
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
  kind: dnn
  n_hidden: 5
  k_f: 600
  alpha_f: 300
  gamma_f: 5
  beta_1f: 0.2
  gamma_wf: 0.1
  gamma_vf: 0.1
  init_range: 1.0
probe:
  amplitude: 0.3
  off_after: 10.0
  shift: 1.0
solver:
  method: split_rk4
  step_size: 5.0e-4
  startup_duration: 0.02
  startup_substeps: 16
  duration: 30.0
  record_every: 0.01
  chunk: 1.0
  compile: auto
agent_defaults:
  Q: 1.0
  R: 1.0
  basis: {kind: quadratic, cross_terms: true}
  critic:
    eta_c: 2.0
    nu: 0.005
    forgetting: 0.0
    initial_gain: 20.0
    reset_floor: 5.0
    initial_weights: cooperative
  actor:
    eta_a: 0.1
    bound: 100.0
    initial_weights: cooperative
agents:
  1: {x0: [1.0, 1.0]}
  2: {x0: [3.0, -1.0], Q_neighbours: {1: 0.5}}
  3: {x0: [-1.0, 2.0], Q_neighbours: {2: 0.5}}
  4: {x0: [2.0, -2.0], Q_neighbours: {3: 0.5, 5: 0.5}}
  5: {x0: [-2.0, -1.0], Q_neighbours: {4: 0.5}}
  6: {x0: [1.5, 0.5], Q_neighbours: {5: 0.1}}
