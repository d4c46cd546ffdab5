"""Policy modules: the tabular policy, and deep policies turned into tables."""

from erpo_torchrl.modules.tabular_policy import TabularPolicy, discrete_encoding
from erpo_torchrl.modules.tabulate import policy_table
from erpo_torchrl.modules.torchrl_file import save_torchrl_policy, torchrl_policy_table

__all__ = [
    "TabularPolicy",
    "discrete_encoding",
    "policy_table",
    "save_torchrl_policy",
    "torchrl_policy_table",
]
