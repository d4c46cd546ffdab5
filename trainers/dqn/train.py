"""DQN, the baseline of ``erpo train ENV_ID --algo dqn``, with TorchRL's trainer configs
(Hydra), in the style of TorchRL's sota trainers; TorchRL's DQNLoss and DQNTrainer.

    python trainers/dqn/train.py env=erpo_frozenlake env.level=2 trainer.total_frames=200000
    python trainers/dqn/train.py --help

Runs ``erpo_torchrl.baselines.train_baseline`` (one code path with ``erpo train --algo dqn``),
logs its result (the same fields as ``erpo train --algo dqn --json``) and writes it to
``result.json`` in the run's directory. See docs/configs.md.
"""

import hydra

# registers the baselines' configs (trainer: baseline_dqn, ...) and ERPO's (env: erpo_*) beside
# TorchRL's (trainer: ppo, dqn, a2c, ...)
from erpo_torchrl.hydra_configs import train_from_config


@hydra.main(config_path="config", config_name="config", version_base="1.3")
def main(cfg) -> None:
    train_from_config(cfg)


if __name__ == "__main__":
    main()
