"""The WallsLava family: minigrid's Empty-8x8, then lava (level 1), walls (level 2) and both (3).

The agent starts in the top-left corner facing east and must reach the goal in the bottom-right
corner, as in minigrid's ``Empty-8x8`` (the base level). Level 1 puts lava across the base
policy's path (the top row, then the right-hand column; optimal on level 0) and across the
left-hand column: the base policy walks into it, which ends the episode with reward 0. Level 2
instead builds a wall down the middle with one door: the base policy walks into the wall and
stays there until the cap. Level 3 has level 1's lava and level 2's walls, and the way from the
door to the goal passes beside the lava.

The states (``Discrete(8 * 8 * 4)``), actions, reward, discount and layout format are those
of every minigrid family here, :mod:`erpo_torchrl.envs.minigrid_grid`; the cap is minigrid's
default for the size, 256 steps.

Examples:
    >>> from erpo_torchrl.envs.wallslava import make_wallslava
    >>> env = make_wallslava(level=3)
    >>> int(env.observation_space.n), int(env.action_space.n)
    (256, 3)
"""

from __future__ import annotations

from erpo_torchrl.envs.layouts import LayoutError
from erpo_torchrl.envs.minigrid_grid import register_minigrid_family
from erpo_torchrl.families import Picture, declare_family

__all__ = ["WALLSLAVA_GAMMA", "WALLSLAVA_MAX_STEPS", "LayoutError", "make_wallslava",
           "read_wallslava_layout"]

WALLSLAVA_GAMMA = 0.99
# minigrid's default cap for an 8x8 grid; the longest optimal path (level 3) is 14 steps
WALLSLAVA_MAX_STEPS = 4 * 8 * 8

# make_wallslava(level=k) or (layout=path) builds an env; read_wallslava_layout(path)
# reads and checks a layout (format in erpo_torchrl.envs.minigrid_grid)
make_wallslava, read_wallslava_layout = register_minigrid_family(
    "WallsLava", gamma=WALLSLAVA_GAMMA, max_steps=WALLSLAVA_MAX_STEPS
)
# its ERPO defaults, budgets and baselines' hyperparameters are in the shipped tables
declare_family(name="WallsLava", picture=Picture(scene="minigrid"))
