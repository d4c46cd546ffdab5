"""PPO, ``erpo train ENV_ID --algo ppo`` (TorchRL's ClipPPOLoss and PPOTrainer), from Hydra:
``python trainers/ppo/train.py env=erpo_frozenlake env.level=2``. See docs/configs.md.
"""

from erpo_torchrl.hydra_configs import hydra_main

if __name__ == "__main__":
    hydra_main(__file__)()  # Hydra composes config/config.yaml beside this file
