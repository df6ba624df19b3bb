# sac (model-free, confounded env) at laptop scale: 20k env steps, one update per step.
default: &cpu-sac
  policy: MlpPolicy
  n_timesteps: 20000
  learning_rate: 0.0003
  buffer_size: 100000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 2000
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: {net_arch: [256, 256], optimizer_kwargs: {fused: true}}
  eval_freq: 2000
  eval_episodes: 5

ConfoundedHopper-v0:
  <<: *cpu-sac

ConfoundedWalker2d-v0:
  <<: *cpu-sac

ConfoundedHalfCheetah-v0:
  <<: *cpu-sac

ConfoundedAnt-v0:
  <<: *cpu-sac

ConfoundedSwimmer-v0:
  <<: *cpu-sac

ConfoundedInvertedPendulum-v0:
  <<: *cpu-sac
  n_timesteps: 10000
  learning_starts: 500

ConfoundedInvertedDoublePendulum-v0:
  <<: *cpu-sac
  n_timesteps: 10000
  learning_starts: 500

ConfoundedLinear-v0:
  <<: *cpu-sac
  n_timesteps: 5000
  learning_starts: 500
