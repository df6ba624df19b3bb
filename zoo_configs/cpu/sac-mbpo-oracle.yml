# sac-mbpo-oracle at laptop scale: the naive ensemble trained in the kappa = 0 env (20k env steps, 5 SAC updates per
# step, 5k-row rollouts, 5-member 3x200 world model refitted on at most 76.8k rows (300 x 256-row minibatches; the
# bridge: 150 x 512) every 250 steps). The full-scale MBPO settings are in ../sac-mbpo-oracle.yml.
# Time, measured: 109.6 ms per env step over the five 60k-step Hopper runs of results/policy/hopper_60k/report.md (one
# core each, mixed load: two runs at a time, some with a third job beside them; at that rate 37 minutes for 20k
# steps); sac-mbpo, the same loop, ran 16.7-16.9 env steps/s over the first 2 000 steps on one core
# (results/perf/profile.md).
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
