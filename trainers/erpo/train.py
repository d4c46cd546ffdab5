"""ERPO with TorchRL's trainer configs (Hydra), in the style of TorchRL's sota trainers.

    python trainers/erpo/train.py env=erpo_frozenlake env.level=2 trainer.total_frames=200000
    python trainers/erpo/train.py --help

Builds the run exactly as ``erpo train`` does (one code path: ``erpo_torchrl.run.build_run``),
logs its result (the same fields as ``erpo train --json``) and writes it to ``result.json`` in
the run's directory. See docs/configs.md.
"""

import hydra

# registers ERPO's configs (trainer: erpo, loss: erpo, model: tabular_policy, env: erpo_*)
# beside TorchRL's (trainer: ppo, dqn, a2c, ...)
from erpo_torchrl.hydra_configs import train_from_config


@hydra.main(config_path="config", config_name="config", version_base="1.3")
def main(cfg) -> None:
    train_from_config(cfg)


if __name__ == "__main__":
    main()
