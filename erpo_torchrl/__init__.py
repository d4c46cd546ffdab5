"""erpo-torchrl: Evolutionary Robust Policy Optimization (ERPO) as a TorchRL algorithm.

Importing the package registers the environment families in gymnasium (``erpo/<Family>-L<k>-v0``);
it imports neither torch nor TorchRL until ``ERPOLoss`` or ``TabularPolicy`` is first used (so that
``erpo --help`` answers at once).
"""

import importlib

from erpo_torchrl import envs  # noqa: F401  (registers the environment families)

__version__ = "0.1.0"
__all__ = ["ERPOLoss", "TabularPolicy", "__version__"]

_LAZY = {"ERPOLoss": "erpo_torchrl.objectives", "TabularPolicy": "erpo_torchrl.modules"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
