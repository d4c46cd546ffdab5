"""ERPO from TorchRL's trainer configs (Hydra), built exactly as ``erpo train`` builds it.

    python trainers/erpo/train.py env=erpo_frozenlake env.level=2 trainer.total_frames=200000

The result (the fields of ``erpo train --json``) is logged and written to ``result.json`` in the
run's directory; ``--help`` lists the config groups. See docs/configs.md.
"""

from erpo_torchrl.hydra_configs import hydra_main

if __name__ == "__main__":
    hydra_main(__file__)()  # Hydra composes config/config.yaml beside this file
