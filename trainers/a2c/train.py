"""A2C, ``erpo train ENV_ID --algo a2c`` (TorchRL's A2CLoss and A2CTrainer), from Hydra:
``python trainers/a2c/train.py env=erpo_taxi env.level=1``. See docs/configs.md.
"""

from erpo_torchrl.hydra_configs import hydra_main

if __name__ == "__main__":
    hydra_main(__file__)()  # Hydra composes config/config.yaml beside this file
