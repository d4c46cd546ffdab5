"""The DistributionShift family: minigrid's DistShift on a 9x9 grid, with more lava at each level.

As in minigrid's ``DistShift`` envs, the agent starts in the top-left corner facing east and must
reach the goal in the top-right corner; a strip of lava hangs from the top wall between them and a
second strip lies along the bottom. Stepping onto lava ends the episode with reward 0. The base
level is minigrid's ``DistShift2`` (both strips one row high); each level grows the strips so that
the gap between them moves down, across the path of the base policy (optimal on level 0), which
then walks into the lava: level 1 is minigrid's ``DistShift1`` change (the top strip two rows
high), level 3 leaves a single row between the strips.

States, actions, reward and the layout format are those of
:mod:`erpo_torchrl.envs.minigrid_grid`: the fully observed ``(x, y, direction)`` as one integer in
``Discrete(9 * 9 * 4)``, the actions left, right and forward, reward 1 on reaching the goal and 0
otherwise, with the discount ``gamma = 0.99`` making shorter paths better. The cap is minigrid's
default for the size, ``4 * width * height = 324`` steps.

Examples:
    >>> from erpo_torchrl.envs.distributionshift import make_distributionshift
    >>> env = make_distributionshift(level=1)
    >>> int(env.observation_space.n), int(env.action_space.n)
    (324, 3)
"""

from __future__ import annotations

from functools import partial

from erpo_torchrl.envs.layouts import LayoutError
from erpo_torchrl.envs.minigrid_grid import read_minigrid_layout, register_minigrid_family

__all__ = [
    "DISTRIBUTIONSHIFT_GAMMA",
    "DISTRIBUTIONSHIFT_MAX_STEPS",
    "make_distributionshift",
    "read_distributionshift_layout",
]

DISTRIBUTIONSHIFT_GAMMA = 0.99
# minigrid's default cap for a 9x9 grid; the longest optimal path (level 3) is 17 steps
DISTRIBUTIONSHIFT_MAX_STEPS = 4 * 9 * 9

# builds a DistributionShift env from a shipped level or a layout file of the same format:
# make_distributionshift(level=k) or make_distributionshift(layout=path)
make_distributionshift = register_minigrid_family(
    "DistributionShift", gamma=DISTRIBUTIONSHIFT_GAMMA, max_steps=DISTRIBUTIONSHIFT_MAX_STEPS
)
# reads and checks a DistributionShift layout (format in erpo_torchrl.envs.minigrid_grid)
read_distributionshift_layout = partial(read_minigrid_layout, family="DistributionShift")
__all__ += ["LayoutError"]
