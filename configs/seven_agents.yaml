# A seven-agent network of the paper's agent (docs/method.md#agent), written without any per-agent
# weights: every agent starts from initial_weights: lqr (aci/admissible.py), so an agent needs
# only x0 and Q_neighbours. Check it before running: python -m aci.check configs/seven_agents.yaml
#
# Graph (a_ij = 1 iff agent i hears agent j), agents 1, 5 and 6 pinned to the leader:
#   N_1 = {}, N_2 = {1}, N_3 = {1, 2}, N_4 = {3, 5}, N_5 = {4}, N_6 = {2}, N_7 = {5, 6}.
# Agents 4 and 5 hear each other (a cycle, like the paper's pair 1 <-> 3); agents 3, 4 and 7
# have three-agent neighbourhoods (M_i = 3K + 4 C(K, 2) = 21 weights in the full quadratic basis).
# Agent 5 is pinned because the check asks for it: without a_50 the LQR start of the pair 4 <-> 5
# is not admissible (linearised eigenvalue +0.69; aci.check exits 1), with it the largest real
# part is -1.13. The per-agent LQR problems ignore the coupling; aci.check tests it.
#
# Deviation from the paper: the initial weights are each agent's LQR value at the origin with its
# neighbours treated as at consensus (the paper starts every weight at 1, which is not an
# admissible policy for a coupled pair; docs/method.md#numerics). The gains are those
# five_agents.yaml had when this graph was tuned for nothing (eta_c = 2, the slower critic of the
# former default), kept so that its result (docs/extending.md) stands as measured.
name: seven_agents
seed: 0
graph:
  adjacency:
    - [0, 0, 0, 0, 0, 0, 0]
    - [1, 0, 0, 0, 0, 0, 0]
    - [1, 1, 0, 0, 0, 0, 0]
    - [0, 0, 1, 0, 1, 0, 0]
    - [0, 0, 0, 1, 0, 0, 0]
    - [0, 1, 0, 0, 0, 0, 0]
    - [0, 0, 0, 0, 1, 1, 0]
  pinning: [1, 0, 0, 0, 1, 1, 0]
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
log:
  every: 1                      # every record: 3001 points per tag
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
    initial_weights: lqr
  actor:
    eta_a: 0.1
    bound: 100.0
    initial_weights: lqr
agents:
  1: {x0: [1.0, 1.0]}
  2: {x0: [3.0, -1.0], Q_neighbours: {1: 0.5}}
  3: {x0: [-1.0, 2.0], Q_neighbours: {1: 0.5, 2: 0.5}}
  4: {x0: [2.0, -2.0], Q_neighbours: {3: 0.5, 5: 0.5}}
  5: {x0: [-2.0, -1.0], Q_neighbours: {4: 0.5}}
  6: {x0: [1.5, 0.5], Q_neighbours: {2: 0.1}}
  7: {x0: [-1.0, -1.5], Q_neighbours: {5: 0.1, 6: 0.1}}
