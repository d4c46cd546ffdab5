"""The WallsLava family: minigrid's Empty-8x8, then lava (level 1), walls (level 2) and both (3).

The agent starts in the top-left corner facing east and must reach the goal in the bottom-right
corner, as in minigrid's ``Empty-8x8`` (the base level). Level 1 puts lava across the base
policy's path (the top row, then the right-hand column; optimal on level 0) and across the
left-hand column: the base policy walks into it, which ends the episode with reward 0. Level 2
instead builds a wall down the middle with one door: the base policy walks into the wall and
stays there until the cap. Level 3 has level 1's lava and level 2's walls, and the way from the
door to the goal passes beside the lava.

States, actions, reward and the layout format are those of
:mod:`erpo_torchrl.envs.minigrid_grid`: the fully observed ``(x, y, direction)`` as one integer in
``Discrete(8 * 8 * 4)``, the actions left, right and forward, reward 1 on reaching the goal and 0
otherwise, with the discount ``gamma = 0.99`` making shorter paths better. The cap is minigrid's
default for the size, ``4 * width * height = 256`` steps.
"""

from __future__ import annotations

from pathlib import Path

from erpo_torchrl.envs.layouts import LayoutError, level_layout
from erpo_torchrl.envs.minigrid_grid import (
    MiniGridLayout,
    TabularMiniGrid,
    read_minigrid_layout,
)
from erpo_torchrl.envs.registry import register_family

__all__ = ["WALLSLAVA_GAMMA", "WALLSLAVA_MAX_STEPS", "make_wallslava", "read_wallslava_layout"]

WALLSLAVA_GAMMA = 0.99
# minigrid's default cap for an 8x8 grid; the longest optimal path (level 3) is 14 steps
WALLSLAVA_MAX_STEPS = 4 * 8 * 8


def read_wallslava_layout(path: str | Path) -> MiniGridLayout:
    """Reads and checks a WallsLava layout (format in :mod:`erpo_torchrl.envs.minigrid_grid`).

    Raises:
        LayoutError: as :func:`~erpo_torchrl.envs.minigrid_grid.read_minigrid_layout`.
    """
    return read_minigrid_layout(path, family="WallsLava")


def make_wallslava(
    *, level: int | None = None, layout: str | Path | None = None, **kwargs
) -> TabularMiniGrid:
    """Builds a WallsLava env from a shipped level or a layout file of the same format.

    Examples:
        >>> from erpo_torchrl.envs.wallslava import make_wallslava
        >>> env = make_wallslava(level=3)
        >>> int(env.observation_space.n), int(env.action_space.n)
        (256, 3)
    """
    layout = level_layout("wallslava", level, layout)
    return TabularMiniGrid(read_wallslava_layout(layout), max_steps=WALLSLAVA_MAX_STEPS, **kwargs)


register_family(
    "WallsLava", make_wallslava, gamma=WALLSLAVA_GAMMA, max_steps=WALLSLAVA_MAX_STEPS
)
__all__ += ["LayoutError"]
