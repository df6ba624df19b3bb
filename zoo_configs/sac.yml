# sac: model-free SAC on the confounded env (rl-zoo MuJoCo settings; MBPO's SAC baseline).
default: &sac-defaults
  policy: MlpPolicy
  n_timesteps: 1000000
  learning_rate: 0.0003
  buffer_size: 1000000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 10000
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: {net_arch: [256, 256], optimizer_kwargs: {fused: true}}
  eval_freq: 5000
  eval_episodes: 5

ConfoundedHopper-v0:
  <<: *sac-defaults

ConfoundedWalker2d-v0:
  <<: *sac-defaults

ConfoundedHalfCheetah-v0:
  <<: *sac-defaults

ConfoundedAnt-v0:
  <<: *sac-defaults

ConfoundedSwimmer-v0:
  <<: *sac-defaults

ConfoundedInvertedPendulum-v0:
  <<: *sac-defaults
  n_timesteps: 100000
  learning_starts: 1000

ConfoundedInvertedDoublePendulum-v0:
  <<: *sac-defaults
  n_timesteps: 100000
  learning_starts: 1000

ConfoundedLinear-v0:
  <<: *sac-defaults
  n_timesteps: 20000
  learning_starts: 1000
