"""Objectives."""

from erpo_torchrl.objectives.erpo import ERPOLoss, episode_returns, replicator_update

__all__ = ["ERPOLoss", "episode_returns", "replicator_update"]
