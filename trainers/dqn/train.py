"""DQN, ``erpo train ENV_ID --algo dqn`` (TorchRL's DQNLoss and DQNTrainer), from Hydra:
``python trainers/dqn/train.py env=erpo_cliffwalking``. See docs/configs.md.
"""

from erpo_torchrl.hydra_configs import hydra_main

if __name__ == "__main__":
    hydra_main(__file__)()  # Hydra composes config/config.yaml beside this file
