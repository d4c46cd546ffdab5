# Tabular Q-learning (--algo qlearning, qlearning-b): epsilon-greedy over a Q table, one-step
# TD targets. Not in the paper; these values are ours.
defaults:
  num_envs: 16            # env copies stepped together (more copies: fewer, larger steps)
  frames_per_batch: 1024  # frames per collector batch; the table is updated step by step inside it
  learning_rate: 0.1
  gamma: 0.99
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  exploration_frames: 100000   # epsilon annealed linearly over this many frames
  total_frames: 500000
  eval_interval_frames: 4096
variants:
  # started from Q* of the family's base level (value iteration): little exploration needed
  qlearning-b:
    exploration_initial_eps: 0.1
    exploration_final_eps: 0.05
    exploration_frames: 100000
