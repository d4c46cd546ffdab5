"""Taxi layouts: 5x5 maps with walls between cells both ways (format in erpo_torchrl/envs/taxi.py)."""
