"""erpo-torchrl: Evolutionary Robust Policy Optimization (ERPO) as a TorchRL algorithm.

The environment families' gymnasium ids (``erpo/<Family>-L<k>-v0``) are registered by
:func:`register_envs` (idempotent), which every entry point of the project calls and
``import erpo_torchrl.envs`` does; call it (or import ``erpo_torchrl.envs``) before
``gymnasium.make("erpo/...")``. Importing the package itself registers nothing and imports
neither torch, TorchRL nor gymnasium until ``ERPOLoss`` or ``TabularPolicy`` is first used, so
that ``erpo --help`` answers at once.

Examples:
    >>> import gymnasium as gym
    >>> import erpo_torchrl
    >>> "erpo/FrozenLake-L1-v0" in erpo_torchrl.register_envs()
    True
    >>> gym.make("erpo/FrozenLake-L1-v0").observation_space
    Discrete(100)
"""

import importlib

__version__ = "0.1.0"
__all__ = ["ERPOLoss", "TabularPolicy", "__version__", "register_envs"]

_LAZY = {"ERPOLoss": "erpo_torchrl.objectives", "TabularPolicy": "erpo_torchrl.modules"}


def register_envs() -> list[str]:
    """Registers every level of the environment families in gymnasium (idempotent: a level
    already there is left as it is) and returns the registered level ids. Imports gymnasium
    and minigrid, not torch."""
    from erpo_torchrl.envs import register_levels

    return register_levels()


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name == "envs":  # not imported yet
        return importlib.import_module("erpo_torchrl.envs")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
