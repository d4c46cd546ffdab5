"""Objectives: ERPO's loss, its replicator update and its episode assembly."""

from erpo_torchrl.objectives.episodes import EpisodeAssembler
from erpo_torchrl.objectives.erpo import ERPOLoss
from erpo_torchrl.objectives.replicator import (
    episode_returns,
    replicator_update,
    replicator_update_reference,
)

__all__ = [
    "ERPOLoss",
    "EpisodeAssembler",
    "episode_returns",
    "replicator_update",
    "replicator_update_reference",
]
