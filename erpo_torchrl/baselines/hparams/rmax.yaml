# Model-based tabular explorers (--algo rmax, rmax-b, mbie-eb, mbie-eb-b; erpo_torchrl/baselines/rmax.py):
# value iteration on the empirical model of the transitions seen, optimistic where little is
# known. Not in the paper; these values are ours.
defaults:
  num_envs: 1              # env copies, stepped in turn, sharing one model (R-max has one)
  total_frames: 250000
  m: 1                     # R-max: visits before a pair is known (1: deterministic dynamics)
  beta: 0.1                # MBIE-EB: the bonus beta / sqrt(n(s, a)), beta in units of the level's reward range
  v_max: discounted        # an unknown pair's value: discounted (r_max / (1 - gamma); r_max if r_max <= 0), once (r_max) or a number
  tol: 1.0e-8              # the planner passes on value changes larger than this
  eval_interval_frames: 4096  # a point of the learning curve this often (the policy is also evaluated exactly at every change)
