# sac-mbpo-do at laptop scale: sac-mbpo's settings (see sac-mbpo.yml); the agent acts in the confounded env, its
# naive ensemble is fitted on the same states and its own actions with their outcomes under do(a), drawn by the
# env's oracle (InterventionalOutcome): the reference of a perfectly deconfounded model under this behaviour.
# Time: sac-mbpo's plus one oracle simulator step per env step. The full-scale settings are in ../sac-mbpo-do.yml.
default: &cpu-defaults
  policy: MlpPolicy
  n_timesteps: 20000
  learning_rate: 0.0003
  buffer_size: 100000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 2000
  train_freq: 1
  gradient_steps: 5
  policy_kwargs: {net_arch: [256, 256], optimizer_kwargs: {fused: true}}
  model_train_freq: 250
  rollout_batch_size: 5000
  rollout_schedule: [0, 8, 1, 1]
  epoch_length: 1000
  model_retain_epochs: 1
  real_ratio: 0.0
  world_model_kwargs: {ensemble_size: 5, n_elites: 3, hidden_sizes: [200, 200, 200], weight_decays: [2.5e-5, 5.0e-5, 7.5e-5, 1.0e-4]}
  model_fit_kwargs: {max_rows: 76800}
  eval_freq: 2000
  eval_episodes: 5

ConfoundedHopper-v0:
  <<: *cpu-defaults
  rollout_schedule: [0, 13, 1, 5]

ConfoundedWalker2d-v0:
  <<: *cpu-defaults

ConfoundedHalfCheetah-v0:
  <<: *cpu-defaults

ConfoundedAnt-v0:
  <<: *cpu-defaults
  rollout_schedule: [0, 8, 1, 5]

ConfoundedSwimmer-v0:
  <<: *cpu-defaults

ConfoundedInvertedPendulum-v0:
  <<: *cpu-defaults
  n_timesteps: 10000
  learning_starts: 500
  epoch_length: 250

ConfoundedInvertedDoublePendulum-v0:
  <<: *cpu-defaults
  n_timesteps: 10000
  learning_starts: 500
  epoch_length: 250

ConfoundedLinear-v0:
  <<: *cpu-defaults
  n_timesteps: 5000
  learning_starts: 500
  epoch_length: 200
  rollout_batch_size: 2000
