"""Exact tabular tools: the model of a finite MDP, value iteration, exact policy evaluation, and
policy tables in and out."""

from erpo_torchrl.tabular import model, tables
from erpo_torchrl.tabular.model import *  # noqa: F403  (re-exported, as listed in __all__)
from erpo_torchrl.tabular.tables import *  # noqa: F403

__all__ = [*model.__all__, *tables.__all__]
