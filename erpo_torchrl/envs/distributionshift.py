"""The DistributionShift family: minigrid's DistShift on a 9x9 grid, with more lava at each level.

As in minigrid's ``DistShift`` envs, the agent starts in the top-left corner facing east and must
reach the goal in the top-right corner; a strip of lava hangs from the top wall between them and a
second strip lies along the bottom. Stepping onto lava ends the episode with reward 0. The base
level is minigrid's ``DistShift2`` (both strips one row high); each level grows the strips so that
the gap between them moves down, across the path of the base policy (optimal on level 0), which
then walks into the lava: level 1 is minigrid's ``DistShift1`` change (the top strip two rows
high), level 3 leaves a single row between the strips.

The states (``Discrete(9 * 9 * 4)``), actions, reward, discount and layout format are those
of every minigrid family here, :mod:`erpo_torchrl.envs.minigrid_grid`; the cap is minigrid's
default for the size, 324 steps.

Examples:
    >>> from erpo_torchrl.envs.distributionshift import make_distributionshift
    >>> env = make_distributionshift(level=1)
    >>> int(env.observation_space.n), int(env.action_space.n)
    (324, 3)
"""

from __future__ import annotations

from erpo_torchrl.envs.layouts import LayoutError
from erpo_torchrl.envs.minigrid_grid import register_minigrid_family
from erpo_torchrl.families import Picture, declare_family

__all__ = ["DISTRIBUTIONSHIFT_GAMMA", "DISTRIBUTIONSHIFT_MAX_STEPS", "LayoutError", "make_distributionshift",
           "read_distributionshift_layout"]

DISTRIBUTIONSHIFT_GAMMA = 0.99
# minigrid's default cap for a 9x9 grid; the longest optimal path (level 3) is 17 steps
DISTRIBUTIONSHIFT_MAX_STEPS = 4 * 9 * 9

# make_distributionshift(level=k) or (layout=path) builds an env; read_distributionshift_layout(path)
# reads and checks a layout (format in erpo_torchrl.envs.minigrid_grid)
make_distributionshift, read_distributionshift_layout = register_minigrid_family(
    "DistributionShift", gamma=DISTRIBUTIONSHIFT_GAMMA, max_steps=DISTRIBUTIONSHIFT_MAX_STEPS
)
# its ERPO defaults, budgets and baselines' hyperparameters are in the shipped tables
declare_family(name="DistributionShift", picture=Picture(scene="minigrid"))
