# A short sweep for `make sweep-test` (tests/test_sweep.py): 8 trials of 0.2 s of the
# five-agent network, each a batch of 2 scenarios, searching agent 2's gains and the probe
# amplitude of agents 1, 3, 4 for the lowest total cost. Not a finding: 0.2 s is far from
# convergence; it checks the machinery (ranking, best config, resume).
name: smoke
base: ../five_agents.yaml
set:
  - solver.duration=0.2
  - solver.step_size=1e-3       # no startup layer and a coarse step: ~2 s a trial
  - solver.startup_duration=0
  - solver.chunk=0.1
  - solver.compile=false
  - log.tensorboard=false
  - scenarios.count=2
  - scenarios.initial_state=uniform
  - scenarios.spread=3
space:
  agents.2.critic.eta_c: {loguniform: [1, 40]}      # a per-agent key
  agents.2.actor.eta_a: {uniform: [1, 10]}
  eta_c_134:                                        # one value for three agents' keys
    keys: [agents.1.critic.eta_c, agents.3.critic.eta_c, agents.4.critic.eta_c]
    choice: [2.0, 20.0]
objective: {metric: total_cost, mode: min}
trials: 8
algorithm: tpe
seed: 0
max_concurrent: 2
