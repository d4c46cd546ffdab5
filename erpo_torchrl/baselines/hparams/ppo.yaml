# PPO: TorchRL's ClipPPOLoss and PPOTrainer (--algo ppo, ppo-b, ppo-dr, ppo-bc) and
# stable-baselines3's PPO (--algo sb3-ppo). The names are stable-baselines3's; the defaults are
# the values the paper's appendix A.1 lists, the families' entries its per-family overrides.
defaults:
  num_envs: 8            # n_envs: env copies stepped together
  n_steps: 2048          # steps per env copy per batch (a batch is num_envs * n_steps frames)
  learning_rate: 3.0e-4  # Adam
  batch_size: 64         # minibatch
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  normalize_advantage: true
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  hidden: [64, 64]       # actor and critic, separate networks, tanh (stable-baselines3's MlpPolicy)
  # TorchRL only: recompute GAE with the current critic before every epoch (TorchRL's on-policy
  # trainers), or compute it once per batch (false: stable-baselines3's way)
  gae_per_epoch: true
  # TorchRL only: torch.compile the loss: true, false, or auto (from 250,000 frames, where a
  # C++ compiler is found). The same updates, faster per minibatch; compiling takes seconds
  # (tens the first time on a machine), so it pays on long runs only (docs/performance.md)
  compile: auto
  # not in the paper: the budget and how often the policy is evaluated exactly
  total_frames: 500000
  eval_interval_frames: 4096
  # -B: frames on level 0 at most (null: total_frames); it stops earlier once the greedy
  # policy is within 1% of V* there
  pretrain_frames: null
families:
  DistributionShift: {n_steps: 512, learning_rate: 2.5e-4}
  WallsLava: {n_steps: 512, learning_rate: 2.5e-4}
  FrozenLake: &frozenlake {n_steps: 512, learning_rate: 2.5e-4}
  FrozenLakeSlippery: *frozenlake
  CliffWalking: {n_steps: 512, learning_rate: 2.5e-4}
  Taxi: {n_steps: 4096, learning_rate: 2.5e-4}
variants:
  # PPO-BC: the actor is first fitted to the base policy, smoothed so that it keeps exploring
  ppo-bc:
    bc_steps: 500        # Adam steps of cross-entropy on every state of the tabular model
    bc_learning_rate: 1.0e-3
    bc_smoothing: 0.1    # target = (1 - s) * pi_star + s / n_actions
