"""erpo-torchrl: Evolutionary Robust Policy Optimization (ERPO) as a TorchRL algorithm.

Importing the package registers the environment families in gymnasium (``erpo/<Family>-L<k>-v0``).
"""

from erpo_torchrl import envs  # noqa: F401  (registers the environment families)
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss

__version__ = "0.1.0"
__all__ = ["ERPOLoss", "TabularPolicy", "__version__"]
