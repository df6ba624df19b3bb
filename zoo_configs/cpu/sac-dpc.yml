# sac-dpc at laptop scale: SAC on the bridge world model's rollouts. 18-28 minutes per run on a 2-core machine,
# nothing else running (measured full runs of `python -m sb3_dpc.run --env Hopper --algo sac-dpc --preset cpu`:
# 22.9 at bbfa878, results/policy/main_job_20k_bbfa878.json; 25.7 at abc62ba and 18.2 at b24439c on an AMD EPYC Zen 3
# in two sessions, main_job_20k_abc62ba.json, main_job_20k_b24439c.json; 27.5 at c2489b6 on a later session's
# machine, main_job_20k_rerun.json; 63.5 with a grid cell on the other core, main_job_20k_current.json; which machine
# ran what: results/perf/machines.md) (20k env steps, 5 SAC
# updates per step, 5k-row rollouts, 5-member 3x200 world model refitted on at most 76.8k rows (300 x 256-row
# minibatches; the bridge: 150 x 512) every 250 steps).
# The full-scale MBPO settings are in ../sac-dpc.yml.
# refit_warm_steps 50: every refit after the bridge's warm start begins with 50 steps of the (s, a, w) regression; in the
# SB3 loop it cut the bridge's in-run 1-step error from 2.45x / 1.85x to 0.71x / 0.78x a naive model fitted beside it
# (Hopper, seeds 0 / 1, 7k-15k steps; results/policy/in_run_reference/).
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
  world_model_kwargs: {ensemble_size: 5, n_elites: 3, hidden_sizes: [200, 200, 200], weight_decays: [2.5e-5, 5.0e-5, 7.5e-5, 1.0e-4], refit_warm_steps: 50}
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
