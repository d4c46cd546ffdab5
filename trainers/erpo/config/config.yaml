# ERPO on a level of an environment family, with TorchRL's trainer configs.
#
#   python trainers/erpo/train.py env=erpo_frozenlake env.level=2 trainer.total_frames=200000
#
# Hyperparameters left null take the family's defaults (erpo_torchrl.options.default_config);
# docs/configs.md lists every group, field and command line.

defaults:
  - env: erpo_frozenlake
  - model: tabular_policy
  - loss: erpo
  - collector: sync
  - logger: csv
  - trainer: erpo
  - _self_

# TorchRL's collector configs; ERPO reads the class, num_workers and frames_per_batch, and
# builds the collector around its own policy
collector:
  create_env_fn: ${env}
  _partial_: true

# named as `erpo train` names its runs, e.g. erpo_FrozenLake_L2_seed0
logger:
  exp_name: ${erpo_run_name:${env},${trainer.seed}}
  log_dir: runs

trainer:
  create_env_fn: ${env}
  actor_network: ${model}
  loss_module: ${loss}
  collector: ${collector}
  logger: ${logger}
  seed: 0
  total_frames: null  # the family's default
  save_trainer_file: null  # a checkpoint directory, e.g. checkpoint

# torch threads, as erpo train's --num-threads (a tabular run's tensors are small: one thread
# is faster than two)
num_threads: 1

hydra:
  job:
    # every run (and every job of a --multirun sweep) writes into its own directory
    chdir: true
    # the log is train.log, after the script (the task function lives in erpo_torchrl)
    name: train
