# The single-agent benchmark (configs/single_agent.yaml) learnt without a probe: the Bellman
# error is evaluated at hypothetical states with a model (docs/method.md#extrapolation;
# aci/extrapolation.py). Known answer: W* = [0.5, 1, 0] in the basis [e1^2, e2^2, e1 e2].
# Deviations from the paper's method: no probe, and the critic is set by least squares at the
# points (policy evaluation) every 0.1 s instead of flowing along the trajectory.
name: single_agent_extrapolation
seed: 0
graph:
  adjacency: [[0]]
  pinning: [1]
dynamics:
  kind: paper
identifier:
  kind: exact       # the true drift as the model; `--set identifier.kind=concurrent` learns it
probe:
  amplitude: 0.0    # no probe: the points excite the critic
solver:
  method: split_rk4
  step_size: 1.0e-3
  startup_duration: 0.0   # none: the critic does not flow, so there is no initial transient to resolve
  duration: 10.0
  record_every: 0.01
  chunk: 1.0
log:
  every: 1          # every record: 1001 points per tag
extrapolation:
  enabled: true
  points: around_state
  n_points: 25      # the authors use 25-135 points (docs/method.md#extrapolation)
  box: 1.0
  redraw_every: 0.1
  update: evaluation
agents:
  1:
    x0: [3.0, -1.0]
    basis: {kind: quadratic, cross_terms: false}
    critic:
      eta_c: 2.0          # not used by the evaluation update (the critic is set at the points)
      nu: 0.005
      initial_gain: 100.0
      initial_weights: 1.0
    actor:
      eta_a: 2.0          # the actor follows the evaluated critic with time constant 0.5 s
      initial_weights: 1.0
