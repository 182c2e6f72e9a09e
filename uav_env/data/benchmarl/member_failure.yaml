# BenchMARL task uav_env/member_failure: its defaults (see uav_env.envs.benchmarl.UavTaskConfig).
defaults:
  - uav_env_member_failure_config
  - _self_

n_agents: 3
# Episode length in steps of 0.1 s (null: the scenario's own episode_time).
max_steps: null
# What the policy reads: "formation" (the formation errors of uav_env.torchrl.formation_features)
# or "raw" (the observation in SI units).
observation: formation
# Scenario overrides for training (uav_env.resolved_config field names). The training reward:
# the |e| form of the cost and a small effort term (docs/TRAINING.md); evaluation against the
# experts uses the scenario's own config.
config:
  cost: {phi: abs}
  action_penalty: 0.02
# Factor on the rewards the learner sees (BenchMARL's PPO does not normalise advantages).
reward_multiplier: 0.1
num_threads: null
