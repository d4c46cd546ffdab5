"""Policy modules."""

from erpo_torchrl.modules.tabular_policy import TabularPolicy, discrete_encoding

__all__ = ["TabularPolicy", "discrete_encoding"]
