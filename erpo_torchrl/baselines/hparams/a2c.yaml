# A2C: TorchRL's A2CLoss and A2CTrainer (--algo a2c, a2c-b) and stable-baselines3's A2C
# (--algo sb3-a2c). Names and defaults from the paper's appendix A.1 (stable-baselines3's).
defaults:
  num_envs: 8
  n_steps: 5             # a batch is num_envs * n_steps frames, one gradient step on it
  learning_rate: 7.0e-4  # RMSprop (use_rms_prop), alpha 0.99
  rms_prop_eps: 1.0e-5
  gamma: 0.99
  gae_lambda: 1.0
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  normalize_advantage: false
  hidden: [64, 64]
  total_frames: 500000
  eval_interval_frames: 4000
  pretrain_frames: null  # -B: budget on level 0 (null: total_frames)
families:
  DistributionShift: {n_steps: 500, learning_rate: 5.0e-4}
  WallsLava: {n_steps: 500, learning_rate: 5.0e-4}
  FrozenLake: &frozenlake {n_steps: 250, learning_rate: 5.0e-4}
  FrozenLakeSlippery: *frozenlake
  CliffWalking: {n_steps: 100, learning_rate: 5.0e-4}
  Taxi: {learning_rate: 5.0e-4}
