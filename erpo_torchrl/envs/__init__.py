"""Environment families of the benchmark, registered in gymnasium on import.

Importing this package imports every family module below, each of which registers its levels
(``erpo/<Family>-L<k>-v0``) and declares what else it brings
(:func:`~erpo_torchrl.families.declare_family`), then calls :func:`register_levels`, as
minigrid's and gymnasium's own packages register their envs on import. So ``import
erpo_torchrl.envs`` (or ``erpo_torchrl.register_envs()``) before ``gymnasium.make("erpo/...")``.
A new family is one module here and one import line below.

Registering imports gymnasium (and minigrid) only; the batched TorchRL env, ``TabularEnv``, is
imported when first used.
"""

from erpo_torchrl.envs import cliffwalking  # noqa: F401  (registers the CliffWalking family)
from erpo_torchrl.envs import distributionshift  # noqa: F401  (registers DistributionShift)
from erpo_torchrl.envs import frozenlake  # noqa: F401  (registers the FrozenLake family)
from erpo_torchrl.envs import generated  # noqa: F401  (resolves erpo/RandomLake-*, erpo/Garnet-*)
from erpo_torchrl.envs import taxi  # noqa: F401  (registers the Taxi family)
from erpo_torchrl.envs import wallslava  # noqa: F401  (registers the WallsLava family)
from erpo_torchrl.envs import registry
from erpo_torchrl.envs.layouts import LayoutError, read_layout
from erpo_torchrl.envs.registry import *  # noqa: F403  (re-exported, as listed in __all__)
from erpo_torchrl.envs.run_names import run_name

__all__ = ["LayoutError", "TabularEnv", "make_tabular_env", "read_layout", "run_name",
           *registry.__all__]

registry.register_levels()


def __getattr__(name: str):
    if name in ("TabularEnv", "make_tabular_env"):
        from erpo_torchrl.envs import tabular_env

        return getattr(tabular_env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
