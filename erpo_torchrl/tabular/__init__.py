"""Exact tabular tools: the model of a finite MDP, value iteration, exact policy evaluation, and
policy tables in and out."""

from erpo_torchrl import memory_budget
from erpo_torchrl.memory_budget import *  # noqa: F403  (the model's memory budget, re-exported)
from erpo_torchrl.tabular import model, policy_evaluation, tables
from erpo_torchrl.tabular.policy_evaluation import *  # noqa: F403
from erpo_torchrl.tabular.model import *  # noqa: F403  (re-exported, as listed in __all__)
from erpo_torchrl.tabular.tables import *  # noqa: F403

__all__ = [*memory_budget.__all__, *model.__all__, *policy_evaluation.__all__, *tables.__all__]
