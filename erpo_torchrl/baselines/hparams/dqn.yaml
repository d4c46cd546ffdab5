# DQN: TorchRL's DQNLoss and DQNTrainer (--algo dqn, dqn-b) and stable-baselines3's DQN
# (--algo sb3-dqn). Names and defaults from the paper's appendix A.1 (stable-baselines3's).
defaults:
  num_envs: 8
  learning_rate: 1.0e-4   # Adam
  buffer_size: 1000000    # capped at the frame budget
  learning_starts: 50000  # frames of uniformly random actions before the first update
  batch_size: 32
  tau: 1.0                # hard target updates
  gamma: 0.99
  train_freq: 4           # steps of every env copy between two updates (num_envs * 4 frames)
  gradient_steps: 1
  target_update_interval: 10000  # frames
  exploration_fraction: 0.1      # of the frame budget, epsilon annealed linearly
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  max_grad_norm: 10.0
  hidden: [64, 64]        # ReLU (stable-baselines3's QNetwork)
  total_frames: 500000
  eval_interval_frames: 4096
  pretrain_frames: null  # -B: budget on level 0 (null: total_frames)
  # TorchRL only: frames per collector batch (a multiple of num_envs * train_freq; the updates
  # per batch keep stable-baselines3's ratio of gradient steps to frames)
  frames_per_batch: 256
families:
  DistributionShift: {exploration_fraction: 0.8, exploration_final_eps: 0.01, learning_starts: 1000}
  WallsLava: {exploration_fraction: 0.7, exploration_final_eps: 0.01, learning_starts: 1000}
  FrozenLake: &frozenlake {exploration_fraction: 0.8, exploration_final_eps: 0.01, learning_starts: 1000}
  FrozenLakeSlippery: *frozenlake
  CliffWalking: {exploration_fraction: 0.8, exploration_final_eps: 0.01, learning_starts: 1000}
  Taxi: {exploration_fraction: 0.8, exploration_final_eps: 0.01, learning_starts: 1000}
