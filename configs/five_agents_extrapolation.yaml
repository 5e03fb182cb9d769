# The paper's five-agent network (configs/five_agents.yaml) learnt without a probe: every
# agent's critic is fitted to the Bellman error at 50 hypothetical network states around the
# current one, with a model of the drift (docs/method.md#extrapolation; aci/extrapolation.py).
# Deviations from the paper's method, each with its reason:
# - no probe (the points excite the critics);
# - the critic is set by least squares at the points every 0.1 s (policy evaluation) and the
#   actor follows slowly (eta_a = 0.2): docs/method.md#extrapolation saw the flowing laws diverge on this network,
#   and this timescale separation converge from 20 of 20 random starts;
# - the admissible initial weights of configs/five_agents.yaml (deviation 1 there);
# - identifier: the true drift here; `--set identifier.kind=concurrent` learns a linear-in-
#   parameters model from a history stack instead (docs/concurrent_identifier.md), its parameters
#   set to the stack's least-squares solution at every window end (parameter_update below).
name: five_agents_extrapolation
seed: 0
graph:
  adjacency:
    - [0, 0, 1, 0, 0]
    - [0, 0, 0, 0, 0]
    - [1, 0, 0, 0, 0]
    - [1, 0, 0, 0, 0]
    - [0, 1, 0, 0, 0]
  pinning: [1, 1, 0, 0, 0]
dynamics:
  kind: paper
identifier:
  kind: exact
  # Used by `--set identifier.kind=concurrent`: the authors' gradient flow leaves theta_hat up to
  # 0.59 off at 30 s where the damped transient leaves an agent's stack nearly singular
  # (lambda_min 1e-4); the least-squares solution is theta* to rounding in every start
  # (docs/results/extrapolation.md).
  parameter_update: least_squares
probe:
  amplitude: 0.0
solver:
  # The critic does not flow between evaluations, so nothing is stiff with the exact drift:
  # plain RK4 (one compiled call a step) at 1e-3; halving it changes no final critic weight by
  # more than 1e-3 (docs/results/extrapolation.md).
  method: rk4_fused
  step_size: 1.0e-3
  startup_duration: 0.0         # none: the critic does not flow, so there is no initial transient to resolve
  duration: 30.0
  record_every: 0.01
  chunk: 1.0
  compile: true
log:
  every: 1                      # every record: 3001 points per tag
extrapolation:
  enabled: true
  points: around_state
  n_points: 50
  box: 1.0
  redraw_every: 0.1
  update: evaluation
agent_defaults:
  Q: 1.0                        # (paper) Q_ii = I_2
  R: 1.0                        # (paper) R_i = 1
  basis: {kind: quadratic, cross_terms: true}
  critic:
    # eta_c is not used: the critic is set at the points, not flowed. Neither does gamma flow:
    # it stays gamma(0), which with nu enters only rho = 1 + nu omega' gamma omega, and so the
    # logged rank condition lambda_min((1/P) sum_k omega omega' / rho) (docs/method.md#extrapolation).
    nu: 0.005
    initial_gain: 5000.0        # gamma(0) = 5000 I (the critic's default)
    reset_floor: 0.0
    initial_weights: 1.0        # overwritten by the first evaluation at t = 0
  actor:
    eta_a: 0.2                  # the actor follows the evaluated critic slowly (docs/method.md#extrapolation)
    bound: 100.0
    initial_weights: 1.0
agents:
  # Agents 1, 3, 4 start from the admissible weights of configs/five_agents.yaml: own-error
  # block at the single-agent W* = [0.5, 1, 0], every other weight 0 (the paper's all-ones
  # policy is not stabilising for the pair 1 <-> 3, docs/method.md#numerics).
  1:
    x0: [1.0, 1.0]
    Q_neighbours: {3: 0.5}      # (paper) Q_13 = 0.5 I
    basis: {kind: quadratic, cross_terms: false}   # (paper) no e_1-e_3 cross terms
    actor: {initial_weights: [0.5, 1, 0, 0, 0, 0]}
  2:
    x0: [3.0, -1.0]
  3:
    x0: [-1.0, 2.0]
    Q_neighbours: {1: 0.5}      # (paper) Q_31 = 0.5 I
    actor: {initial_weights: [0, 0, 0, 0.5, 1, 0, 0, 0, 0, 0]}
  4:
    x0: [2.0, -2.0]
    Q_neighbours: {1: 0.1}      # (paper) Q_41 = 0.1 I
    actor: {initial_weights: [0, 0, 0, 0.5, 1, 0, 0, 0, 0, 0]}
  5:
    x0: [-2.0, -1.0]
    Q_neighbours: {2: 0.1}      # (paper) Q_52 = 0.1 I
