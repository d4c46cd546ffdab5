"""Environment families of the benchmark, registered in gymnasium on import.

Registering imports gymnasium (and minigrid) only; the batched TorchRL env, ``TabularEnv``, is
imported when first used.
"""

from erpo_torchrl.envs import cliffwalking  # noqa: F401  (registers the CliffWalking family)
from erpo_torchrl.envs import distributionshift  # noqa: F401  (registers DistributionShift)
from erpo_torchrl.envs import frozenlake  # noqa: F401  (registers the FrozenLake family)
from erpo_torchrl.envs import taxi  # noqa: F401  (registers the Taxi family)
from erpo_torchrl.envs import wallslava  # noqa: F401  (registers the WallsLava family)
from erpo_torchrl.envs.layouts import LayoutError, read_layout
from erpo_torchrl.envs.registry import (
    LevelSpec,
    NoModelError,
    base_policy,
    get_level,
    level_ids,
    register_gym_env,
    register_gym_variant,
    register_layout,
    register_level,
    run_name,
    tabular_model,
    variant_source,
)

__all__ = [
    "LayoutError",
    "LevelSpec",
    "NoModelError",
    "TabularEnv",
    "base_policy",
    "get_level",
    "level_ids",
    "make_tabular_env",
    "read_layout",
    "register_gym_env",
    "register_gym_variant",
    "register_layout",
    "register_level",
    "run_name",
    "tabular_model",
    "variant_source",
]


def __getattr__(name: str):
    if name in ("TabularEnv", "make_tabular_env"):
        from erpo_torchrl.envs import tabular_env

        return getattr(tabular_env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
