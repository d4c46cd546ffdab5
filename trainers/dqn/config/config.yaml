# DQN (TorchRL's DQNLoss and DQNTrainer), the baseline of `erpo train ENV_ID --algo dqn`, on a
# level of an environment family.
#
#   python trainers/dqn/train.py env=erpo_frozenlake env.level=2 trainer.total_frames=200000
#   python trainers/dqn/train.py env=erpo_taxi env.num_envs=4 trainer.learning_starts=500
#
# Hyperparameters left null take the value of erpo_torchrl/baselines/hparams/dqn.yaml for the
# env's family; docs/configs.md lists every group, field and command line.

defaults:
  - env: erpo_frozenlake
  - logger: csv
  - trainer: baseline_dqn
  - _self_

# the baseline makes its env itself from the level and the backend; env.num_envs null: the
# hyperparameter file's num_envs
env:
  _partial_: true

# named as `erpo train --algo dqn` names its runs, e.g. dqn_FrozenLake_L2_seed0
logger:
  exp_name: ${erpo_run_name:${env},${trainer.seed},dqn}
  log_dir: runs

trainer:
  create_env_fn: ${env}
  logger: ${logger}
  seed: 0
  total_frames: null  # the hyperparameter file's

# torch threads, as erpo train's --num-threads
num_threads: 1

hydra:
  job:
    # every run (and every job of a --multirun sweep) writes into its own directory
    chdir: true
    # the log is train.log, after the script (the task function lives in erpo_torchrl)
    name: train
