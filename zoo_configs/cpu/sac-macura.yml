# sac-macura at laptop scale: SAC on MACURA's uncertainty-aware rollouts (per-task zeta, xi; max horizon 10) of the
# naive (confounded) MBPO ensemble. The CPU settings of ./sac-mbpo.yml (20k env steps, 5 SAC updates per step, 5k-row
# rollouts, 5-member 3x200 world model refitted on at most 76.8k rows (300 x 256-row minibatches; the bridge: 150 x
# 512) every 250 steps) with the host's own rollout rules (rollout_kwargs -> the rollout strategy); the full-scale
# settings are in ../sac-macura.yml.
# Time, measured: about 39 minutes per 20k-step run on one core under mixed load (a second run on the other core, for
# some runs a third job; 115.5 ms per env step, the mean of three 30k-step Hopper runs in
# results/model_error/table3_hosts/report.md); 17.5 env steps/s over the first 2 000 steps on one core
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
  epoch_length: 1000
  model_retain_epochs: 1
  real_ratio: 0.0
  world_model_kwargs: {ensemble_size: 5, n_elites: 3, hidden_sizes: [200, 200, 200], weight_decays: [2.5e-5, 5.0e-5, 7.5e-5, 1.0e-4]}
  model_fit_kwargs: {max_rows: 76800}
  eval_freq: 2000
  eval_episodes: 5

ConfoundedHopper-v0:
  <<: *cpu-defaults
  rollout_kwargs: {zeta: 90, xi: 30, max_horizon: 10, border_history: 2000}

ConfoundedWalker2d-v0:
  <<: *cpu-defaults
  rollout_kwargs: {zeta: 95, xi: 0.3, max_horizon: 10, border_history: 2000}

ConfoundedHalfCheetah-v0:
  <<: *cpu-defaults
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}

ConfoundedAnt-v0:
  <<: *cpu-defaults
  rollout_kwargs: {zeta: 95, xi: 5, max_horizon: 10, border_history: 2000}

ConfoundedSwimmer-v0:
  <<: *cpu-defaults
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none

ConfoundedInvertedPendulum-v0:
  <<: *cpu-defaults
  n_timesteps: 10000
  learning_starts: 500
  epoch_length: 250
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none

ConfoundedInvertedDoublePendulum-v0:
  <<: *cpu-defaults
  n_timesteps: 10000
  learning_starts: 500
  epoch_length: 250
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none

ConfoundedLinear-v0:
  <<: *cpu-defaults
  n_timesteps: 5000
  learning_starts: 500
  epoch_length: 200
  rollout_batch_size: 2000
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none
