# The gain search that settled deviations 2 and 3 of the former configs/five_agents.yaml at the
# default's integration (split_rk4 at 5e-4 with its startup layer; docs/sweeps.md has the result):
#   deviation 2: eta_c = 2 for agents 1, 3, 4 (published: 20);
#   deviation 3: agent 2's eta_c = 2, eta_a = 5 (published: 20, 10).
# Neither beat the published gains by the rule of docs/sweeps.md, so the default now has the
# published gains (the second point below).
# Every trial is a batch of 21 scenarios: the configured start (scenario 0) and 20 starts with
# every x_i(0) uniform in [-3, 3]^2 (scenarios.seed 1, identifier seeds 1..20), the same 20 in
# every trial. Score: the fraction reaching consensus minus the fraction diverged.
# The first four trials are the corners: the former default, the published gains, and each
# deviation alone; TPE then searches the three gains on log scales. docs/sweeps.md gives the command.
name: gain_search
base: ../five_agents.yaml
set:
  - scenarios.count=21
  - scenarios.initial_state=uniform
  - scenarios.spread=3
  - scenarios.seed=1
  - log.tensorboard=false      # 48 event files of 21 scenarios; summary.json has what is scored
space:
  eta_c_134:
    keys: [agents.1.critic.eta_c, agents.3.critic.eta_c, agents.4.critic.eta_c]
    loguniform: [1.0, 40.0]
  agents.2.critic.eta_c: {loguniform: [1.0, 40.0]}
  agents.2.actor.eta_a: {loguniform: [1.0, 20.0]}
objective: {metric: consensus_minus_divergence, mode: max}
trials: 48
algorithm: tpe
seed: 0
points_to_evaluate:
  - {eta_c_134: 2.0, agents.2.critic.eta_c: 2.0, agents.2.actor.eta_a: 5.0}     # former default
  - {eta_c_134: 20.0, agents.2.critic.eta_c: 20.0, agents.2.actor.eta_a: 10.0}  # published (the default now)
  - {eta_c_134: 2.0, agents.2.critic.eta_c: 20.0, agents.2.actor.eta_a: 10.0}   # deviation 2 only
  - {eta_c_134: 20.0, agents.2.critic.eta_c: 2.0, agents.2.actor.eta_a: 5.0}    # deviation 3 only
