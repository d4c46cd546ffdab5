"""The FrozenLake family: a 10x10 lake, a base level and three levels with more holes.

Each level closes the path that the base policy (optimal on level 0) walks, so that policy falls
into a hole there. Deterministic by default, as in the paper; the slippery variants (gymnasium's
1/3 slip to either side) have ids of their own.
"""

from __future__ import annotations

from pathlib import Path

from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

from erpo_torchrl.envs.layouts import LayoutError, level_layout, read_start_goal_layout
from erpo_torchrl.envs.registry import LevelSpec, register_family, register_model_builder
from erpo_torchrl.families import Picture, declare_family

__all__ = ["FROZENLAKE_GAMMA", "FROZENLAKE_MAX_STEPS", "make_frozenlake", "read_frozenlake_layout"]

FROZENLAKE_GAMMA = 0.99
# a 10x10 lake: the shortest path is 18 steps; 200 leaves room for the slippery variants
FROZENLAKE_MAX_STEPS = 200


def read_frozenlake_layout(path: str | Path) -> list[str]:
    """Reads and checks a FrozenLake layout (characters ``S F H G``).

    Raises:
        LayoutError: unknown character, non-rectangular grid, not exactly one start, no goal, or
            no goal reachable from the start without crossing a hole, naming line and column.
    """
    return read_start_goal_layout(
        path, family="FrozenLake", allowed="SFHG", blocked="H", blocked_name="a hole 'H'"
    )


def make_frozenlake(
    *, level: int | None = None, layout: str | Path | None = None, slippery: bool = False, **kwargs
) -> FrozenLakeEnv:
    """Builds a FrozenLake env from a shipped level or a layout file of the same format.

    Examples:
        >>> from erpo_torchrl.envs.frozenlake import make_frozenlake
        >>> env = make_frozenlake(level=1)
        >>> int(env.observation_space.n), int(env.action_space.n)
        (100, 4)
    """
    layout = level_layout("frozenlake", level, layout)
    return FrozenLakeEnv(desc=read_frozenlake_layout(layout), is_slippery=slippery, **kwargs)


def _large_lake_model(spec: LevelSpec):
    """A large layout's model built from its map (:func:`~erpo_torchrl.envs.lake_model.lake_model`;
    ``None``: read from gymnasium's ``P``)."""
    from erpo_torchrl.envs.lake_model import lake_model  # torch: only once a model is built

    kwargs = spec.kwargs
    if kwargs.get("layout") is None or set(kwargs) - {"level", "layout", "slippery"}:
        return None
    return lake_model(read_frozenlake_layout(kwargs["layout"]),
                      slippery=bool(kwargs.get("slippery", False)), gamma=spec.gamma,
                      max_steps=spec.max_steps)


register_model_builder(make_frozenlake, _large_lake_model)
register_family(
    "FrozenLake", make_frozenlake, gamma=FROZENLAKE_GAMMA, max_steps=FROZENLAKE_MAX_STEPS,
    slippery=False,
)
register_family(
    "FrozenLakeSlippery", make_frozenlake, gamma=FROZENLAKE_GAMMA,
    max_steps=FROZENLAKE_MAX_STEPS, slippery=True,
)
# their ERPO defaults, budgets and baselines' hyperparameters are in the shipped tables
_LAKE = Picture(scene="cells", colours={"S": "#dbe9f6", "F": "#dbe9f6", "H": "#1f4e79",
                                        "G": "#f2c14e"})
declare_family(name="FrozenLake", picture=_LAKE)
declare_family(name="FrozenLakeSlippery", picture=_LAKE)
__all__ += ["LayoutError"]
