# sac-macura: SAC on MACURA's uncertainty-aware rollouts (Frauenknecht et al. 2024) of the naive (confounded)
# MBPO ensemble. MBPO's full-scale settings (per-task G and target entropy from ../shared/REFERENCE.md) with
# MACURA's host: per-task (zeta, xi), max horizon 10, border averaged over 2000 rounds (rollout_kwargs ->
# MACURARollout). The host itself is fixed by the algo name.
# Policy updates use model data only (real_ratio 0, seed Algorithm 1). Keys map 1:1 to SACDPC / SAC constructor
# arguments; n_timesteps, policy, env_kwargs, eval_freq and eval_episodes are read by the runner.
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
  target_entropy: -1
  rollout_kwargs: {zeta: 90, xi: 30, max_horizon: 10, border_history: 2000}

ConfoundedWalker2d-v0:
  <<: *mbpo-defaults
  n_timesteps: 300000
  gradient_steps: 20
  target_entropy: -3
  rollout_kwargs: {zeta: 95, xi: 0.3, max_horizon: 10, border_history: 2000}

ConfoundedHalfCheetah-v0:
  <<: *mbpo-defaults
  n_timesteps: 400000
  gradient_steps: 40
  target_entropy: -3
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}

ConfoundedAnt-v0:
  <<: *mbpo-defaults
  n_timesteps: 300000
  gradient_steps: 20
  target_entropy: -4
  rollout_kwargs: {zeta: 95, xi: 5, max_horizon: 10, border_history: 2000}

ConfoundedSwimmer-v0:
  <<: *mbpo-defaults
  n_timesteps: 125000
  gradient_steps: 20
  target_entropy: -1
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none

ConfoundedInvertedPendulum-v0:
  <<: *mbpo-defaults
  n_timesteps: 15000
  gradient_steps: 10
  target_entropy: -0.05
  epoch_length: 250
  learning_starts: 500
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none

ConfoundedInvertedDoublePendulum-v0:
  <<: *mbpo-defaults
  n_timesteps: 15000
  gradient_steps: 20
  target_entropy: -0.5
  epoch_length: 250
  learning_starts: 500
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none

ConfoundedLinear-v0:
  <<: *mbpo-defaults
  n_timesteps: 20000
  learning_starts: 1000
  gradient_steps: 5
  rollout_batch_size: 10000
  epoch_length: 200
  rollout_kwargs: {zeta: 95, xi: 2, max_horizon: 10, border_history: 2000}  # our choice (HalfCheetah's): MACURA has none
