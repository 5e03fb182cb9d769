# The authors' single-agent setting (Kamalapurkar, Walters, Dixon, Automatica 2016; docs/method.md#extrapolation):
# section 5's agent, Q = I, R = 1, no probe, the exact model, their gains and their 2016 gain law
# (critic.gain_law: authors_2016, no points' term in the gain), extrapolation's flow update at a
# 5 x 5 grid on [-2, 2]^2. Known answer: W* = [0.5, 1, 0] in the basis [e1^2, e2^2, e1 e2].
# Deviation from their code: RK4 at 1 ms where they use Euler at 1 ms.
# `--set extrapolation.points=fixed` draws 25 random points in the same box instead.
name: single_agent_authors
seed: 0
graph:
  adjacency: [[0]]
  pinning: [1]
dynamics:
  kind: paper
identifier:
  kind: exact
probe:
  amplitude: 0.0
solver:
  method: rk4_fused
  step_size: 1.0e-3
  duration: 10.0
  record_every: 0.01
  chunk: 1.0
extrapolation:
  enabled: true
  points: grid
  n_points: 25
  box: 2.0
  update: flow
agents:
  1:
    x0: [-1.0, -1.0]
    basis: {kind: quadratic, cross_terms: false}
    critic:
      eta_c: 0.1            # the authors' eta_c1
      eta_c2: 0.5
      nu: 0.005
      gain_law: authors_2016
      beta: 3.0
      gamma_bar: 1.0e+5
      initial_gain: 100.0
      initial_weights: 1.0
    actor:
      eta_a: 10.0           # the authors' eta_a1
      eta_a2: 0.1
      initial_weights: 1.0
