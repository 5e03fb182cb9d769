# The paper's five-agent decentralized experiment (Sec. VI; docs/method.md#five-agent-network), the project's main job.
# Values the paper gives are marked (paper); every other value is chosen here, with its reason.
name: five_agents
seed: 0
graph:
  # a_ij = 1 iff agent i hears agent j (docs/method.md#five-agent-network): N_1={3}, N_2={}, N_3={1}, N_4={1}, N_5={2}.
  adjacency:
    - [0, 0, 1, 0, 0]
    - [0, 0, 0, 0, 0]
    - [1, 0, 0, 0, 0]
    - [1, 0, 0, 0, 0]
    - [0, 1, 0, 0, 0]
  pinning: [1, 1, 0, 0, 0]      # (paper) agents 3, 4, 5 have no link to the leader
dynamics:
  kind: paper                   # (paper) docs/method.md#agent
identifier:
  kind: dnn
  n_hidden: 5                   # (paper)
  k_f: 600                      # (paper)
  alpha_f: 300                  # (paper)
  gamma_f: 5                    # (paper)
  beta_1f: 0.2                  # (paper)
  gamma_wf: 0.1                 # (paper) 0.1 I, of size M_f + 1 = 6 (docs/method.md#identifier)
  gamma_vf: 0.1                 # not given; public single-agent ACI code uses 0.1 I
  init_range: 1.0               # (paper) identifier weights uniform in [-1, 1]
probe:
  # "Exponentially decreasing" (paper) without a formula. The docs/method.md#five-agent-network signal, shifted by
  # i seconds for agent i so that neighbours are not excited in phase. Amplitude 0.3 and off at
  # 10 s: the setting docs/method.md#numerics saw approach consensus; at amplitude 1 for every agent
  # the pair 1 <-> 3 and agent 4 grow after the probe stops and diverge at 20.9 s.
  # Agent 2 (the single-agent benchmark inside the network) gets the benchmark's amplitude 1:
  # at 0.3 its critic gain turns indefinite at 4.3 s (gamma(0) = 5000 I), or its critic ends
  # 0.045 from W* by 10 s with the others still far from consensus (20 I, floor 5).
  amplitude: [0.3, 1.0, 0.3, 0.3, 0.3]
  decay: 0.0
  off_after: 10.0
  shift: 1.0
solver:
  # The split scheme integrates the stiff critic exactly (aci/split.py). At dt = 5e-4 with the
  # startup layer below the run reaches RK4's conclusions at its accurate step 2.5e-5, 21x
  # faster: agents 1-4 end within 6e-3 of RK4's weights, agent 5 0.26 away after its gain
  # resets flip during agent 2's transient; at 1e-3 agent 2 diverges (docs/results/stiffness.md).
  method: split_rk4
  step_size: 5.0e-4
  # The first 20 ms at step_size / 16: the initial transients (the critic collapsing its Bellman
  # error, the RISE loop settling) are where the split errs most, and without forgetting the
  # critic keeps that error for the whole run (at 1e-3, after 20 ms: 6e-2 in the weights, 1.8e-4
  # with the layer; tests/test_solver.py).
  startup_duration: 0.02
  startup_substeps: 16
  duration: 30.0                # consensus to 1e-5 takes ~30 s (docs/results/five-agents.md); 14 s was too short
  record_every: 0.01
  chunk: 1.0
  compile: true
log:
  # Every 3rd record (every 30 ms): 1001 points per tag, as many as TensorBoard shows by default
  # (--samples_per_plugin scalars=1000), and an event file of ~3 MB instead of ~9 MB.
  # trajectory.npz keeps every record.
  every: 3
scenarios:
  # One scenario: the configured x0. A batch, e.g. --set scenarios.count=16 --set
  # scenarios.initial_state=uniform --set scenarios.spread=3 (docs/guide.md#batches).
  count: 1
agent_defaults:
  Q: 1.0                        # (paper) Q_ii = I_2
  R: 1.0                        # (paper) R_i = 1
  basis: {kind: quadratic, cross_terms: true}
  critic:
    eta_c: 20.0                 # (paper)
    nu: 0.005                   # (paper, agents 2-4)
    forgetting: 0.0             # lambda: not given; 0, the gain reset keeps gamma alive instead
    initial_gain: 20.0          # gamma(0): not given; 20 I (experiments/gain_search.py)
    reset_floor: 5.0            # gain reset at lambda_min < 5: without it agents 1, 3, 4 end in
                                # an oscillation of amplitude ~1 (experiments/gain_search.py)
    initial_weights: 1.0        # (paper) value-function weights initialised to one
  actor:
    eta_a: 0.1                  # (paper, agents 1, 3-5)
    bound: 100.0                # projection bound on ||Wa||: never reached in the converged run
    initial_weights: 1.0        # (paper) policy weights initialised to one
agents:
  # Deviation for agents 1, 3, 4 (docs/results/paper-gains.md):
  # - initial weights: the paper's "all ones" is not an admissible policy for the pair 1 <-> 3
  #   under the conventions of docs/method.md (linearised loop eigenvalue +3.1; docs/method.md#numerics, and
  #   tests/test_network.py). Their own-error block starts at the single-agent W* = [0.5, 1, 0],
  #   every other weight at 0 (linearised loop max real part -0.47). Block order: agents in
  #   increasing index, so agent 3's and 4's own block is the second one.
  # eta_c is the published 20 for every agent but 5 (10): the gain search at this file's step
  # (configs/sweeps/gain_search.yaml, docs/sweeps.md) found that the former deviations (eta_c = 2
  # for agents 1, 3, 4; eta_c = 2, eta_a = 5 for agent 2), chosen at split_rk4 dt = 1e-3 without
  # the startup layer, do not beat the published gains over 20 random starts.
  1:
    x0: [1.0, 1.0]
    Q_neighbours: {3: 0.5}      # (paper) Q_13 = 0.5 I
    basis: {kind: quadratic, cross_terms: false}   # (paper) no e_1-e_3 cross terms
    critic: {nu: 0.0005, initial_weights: [0.5, 1, 0, 0, 0, 0]}   # (paper) nu_1
    actor: {initial_weights: [0.5, 1, 0, 0, 0, 0]}
  2:
    x0: [3.0, -1.0]
    # (paper) eta_c = 20, eta_a = 10. Alone (configs/single_agent.yaml) this pair converges only
    # as an RK4 step-size artefact (docs/method.md#numerics), so the single-agent benchmark uses
    # 2 and 5; in this network, at this file's step, the published pair converges
    # (docs/results/paper-gains.md) and the gain search kept it (docs/sweeps.md).
    # gamma(0) = 5000 I with a reset floor of 50: the single-agent benchmark's (docs/method.md#five-agent-network).
    critic: {initial_gain: 5000.0, reset_floor: 50.0}
    actor: {eta_a: 10.0}                # (paper)
  3:
    x0: [-1.0, 2.0]
    Q_neighbours: {1: 0.5}      # (paper) Q_31 = 0.5 I
    critic: {initial_weights: [0, 0, 0, 0.5, 1, 0, 0, 0, 0, 0]}
    actor: {initial_weights: [0, 0, 0, 0.5, 1, 0, 0, 0, 0, 0]}
  4:
    x0: [2.0, -2.0]
    Q_neighbours: {1: 0.1}      # (paper) Q_41 = 0.1 I
    critic: {initial_weights: [0, 0, 0, 0.5, 1, 0, 0, 0, 0, 0]}
    actor: {initial_weights: [0, 0, 0, 0.5, 1, 0, 0, 0, 0, 0]}
  5:
    x0: [-2.0, -1.0]
    Q_neighbours: {2: 0.1}      # (paper) Q_52 = 0.1 I (the table's "Q_54" read as Q_55, docs/method.md#five-agent-network)
    critic: {eta_c: 10.0, nu: 0.0005}   # (paper)
