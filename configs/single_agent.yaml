# The single-agent ACI benchmark (docs/method.md#agent, #known-answers, #numerics): one agent pinned to the leader, the
# paper's dynamics, Q = I, R = 1, basis [e1^2, e2^2, e1 e2]. Known answer: W* = [0.5, 1, 0].
name: single_agent
seed: 0
graph:
  adjacency: [[0]]
  pinning: [1]
dynamics:
  kind: paper
identifier:
  kind: dnn
  n_hidden: 5
  k_f: 800          # public single-agent re-implementations (docs/method.md#five-agent-network)
  alpha_f: 300
  gamma_f: 5
  beta_1f: 0.2
  gamma_wf: 0.1
  gamma_vf: 0.1
probe:
  amplitude: 1.0
  off_after: 16.0   # the public single-agent runs switch the probe off after 16 s
  shift: 0.0        # the signal at t itself
solver:
  method: rk4
  step_size: 5.0e-4
  startup_duration: 0.0   # none: the startup layer is for split_rk4's splitting error (docs/results/stiffness.md)
  duration: 40.0
  record_every: 0.01
  chunk: 1.0
log:
  every: 1          # every record: 4001 points per tag
agents:
  1:
    x0: [3.0, -1.0]
    Q: 1.0
    R: 1.0
    basis: {kind: quadratic, cross_terms: false}
    critic:
      # docs/method.md#numerics: eta_c = 20, eta_a = 10 converge at dt = 5e-4 only as a step-size
      # artefact; eta_c = 2, eta_a = 5 converge to W* at every step tried.
      eta_c: 2.0
      nu: 0.005
      forgetting: 0.0
      initial_gain: 5000.0
      reset_floor: 50.0   # the gain reset is needed for convergence (docs/method.md#numerics)
      initial_weights: 1.0
    actor:
      eta_a: 5.0
      initial_weights: 1.0
