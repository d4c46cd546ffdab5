"""Exact tabular tools: the model of a finite MDP, value iteration, exact policy evaluation."""

from erpo_torchrl.tabular.model import *  # noqa: F403  (the package is this one module)
from erpo_torchrl.tabular.model import __all__  # noqa: F401
