# sac-mbpo-do: SAC on world-model rollouts, the naive MBPO ensemble fitted on the real states and the agent's
# actions with their outcomes under do(a) (the env's oracle; the reference of a perfectly deconfounded model).
default: &mbpo-defaults
  policy: MlpPolicy
  n_timesteps: 125000
  learning_rate: 0.0003
  buffer_size: 1000000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 5000
  train_freq: 1
  gradient_steps: 20
  policy_kwargs: {net_arch: [256, 256], optimizer_kwargs: {fused: true}}
  model_train_freq: 250
  rollout_batch_size: 100000
  rollout_schedule: [20, 150, 1, 1]
  epoch_length: 1000
  model_retain_epochs: 1
  real_ratio: 0.0
  world_model_kwargs: {ensemble_size: 7, n_elites: 5}
  eval_freq: 5000
  eval_episodes: 5

ConfoundedHopper-v0:
  <<: *mbpo-defaults
  n_timesteps: 125000
  gradient_steps: 20
  rollout_schedule: [20, 150, 1, 15]
  target_entropy: -1

ConfoundedWalker2d-v0:
  <<: *mbpo-defaults
  n_timesteps: 300000
  gradient_steps: 20
  rollout_schedule: [20, 150, 1, 1]
  target_entropy: -3

ConfoundedHalfCheetah-v0:
  <<: *mbpo-defaults
  n_timesteps: 400000
  gradient_steps: 40
  rollout_schedule: [20, 150, 1, 1]
  target_entropy: -3

ConfoundedAnt-v0:
  <<: *mbpo-defaults
  n_timesteps: 300000
  gradient_steps: 20
  rollout_schedule: [20, 100, 1, 25]
  target_entropy: -4

ConfoundedSwimmer-v0:
  <<: *mbpo-defaults
  n_timesteps: 125000
  gradient_steps: 20
  rollout_schedule: [20, 150, 1, 1]
  target_entropy: -1

ConfoundedInvertedPendulum-v0:
  <<: *mbpo-defaults
  n_timesteps: 15000
  gradient_steps: 10
  rollout_schedule: [1, 15, 1, 1]
  target_entropy: -0.05
  epoch_length: 250
  learning_starts: 500

ConfoundedInvertedDoublePendulum-v0:
  <<: *mbpo-defaults
  n_timesteps: 15000
  gradient_steps: 20
  rollout_schedule: [1, 15, 1, 1]
  target_entropy: -0.5
  epoch_length: 250
  learning_starts: 500

ConfoundedLinear-v0:
  <<: *mbpo-defaults
  n_timesteps: 20000
  learning_starts: 1000
  gradient_steps: 5
  rollout_batch_size: 10000
  rollout_schedule: [1, 10, 1, 5]
  epoch_length: 200
