"""Exact tabular tools: the model of a finite MDP, value iteration, exact policy evaluation."""

from erpo_torchrl.tabular.model import (
    TabularModel,
    ValueIterationResult,
    evaluate_policy,
    greedy_policy,
    value_iteration,
)

__all__ = [
    "TabularModel",
    "ValueIterationResult",
    "evaluate_policy",
    "greedy_policy",
    "value_iteration",
]
