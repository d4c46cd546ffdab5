"""The CliffWalking family: a 6x12 cliff walk, a base level and three levels with more cliff.

The dynamics are gymnasium's CliffWalking on a grid read from a layout file: four moves (0 up,
1 right, 2 down, 3 left), -1 a step, a move off the grid leaves the agent where it is, a move into
the cliff pays -100 and puts the agent back on the start *without* ending the episode, and reaching
a goal ends it. Each level widens the cliff under the base policy's path (the one hugging the
cliff on level 0), so that policy walks into the cliff over and over until the episode cap.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from erpo_torchrl.envs.layouts import LayoutError, find_cells, level_layout, read_start_goal_layout
from erpo_torchrl.envs.registry import register_family
from erpo_torchrl.families import Picture, declare_family

__all__ = [
    "CLIFFWALKING_GAMMA",
    "CLIFFWALKING_MAX_STEPS",
    "CliffWalkingGrid",
    "make_cliffwalking",
    "read_cliffwalking_layout",
]

CLIFFWALKING_GAMMA = 0.99
# gymnasium's CliffWalking has no cap of its own; a falling policy never ends an episode, so the
# cap is what bounds it. 5000 steps is far beyond the longest safe path (21 steps on level 3) and
# long enough that gamma**5000 makes the truncated tail negligible in every reported return.
CLIFFWALKING_MAX_STEPS = 5000

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
_MOVES = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}
STEP_REWARD = -1.0
CLIFF_REWARD = -100.0


def read_cliffwalking_layout(path: str | Path) -> list[str]:
    """Reads and checks a CliffWalking layout (characters ``S G . C``).

    Raises:
        LayoutError: unknown character, non-rectangular grid, not exactly one start, no goal, or
            no goal reachable from the start without crossing the cliff, naming line and column.
    """
    return read_start_goal_layout(
        path, family="CliffWalking", allowed="SG.C", blocked="C", blocked_name="the cliff 'C'"
    )


class CliffWalkingGrid(gym.Env):
    """gymnasium's CliffWalking dynamics on any rectangular layout.

    Observations are ``row * n_cols + col`` in ``Discrete(n_rows * n_cols)`` (cliff and goal cells
    included, as in gymnasium, though the agent is never seen on them); actions are
    ``Discrete(4)``. Like the toy-text envs it exposes its exact model as ``P[s][a] =
    [(prob, next_state, reward, terminated)]`` and ``initial_state_distrib``, and the current
    state as ``s`` (settable, which the tests use to step from any state).

    Args:
        layout: the grid rows (checked by :func:`read_cliffwalking_layout` when read from a file).
        render_mode: ``None`` or ``"ansi"`` (a text picture of the grid with the agent as ``x``).

    Examples:
        >>> from erpo_torchrl.envs.cliffwalking import CliffWalkingGrid
        >>> env = CliffWalkingGrid(["...", "SCG"])
        >>> env.reset(seed=0)
        (3, {'prob': 1.0})
        >>> env.step(1)[:3]  # into the cliff: back to the start, the episode goes on
        (3, -100.0, False)
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, layout: list[str] | tuple[str, ...], render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}."
            )
        self.layout = tuple(layout)
        self.shape = (len(self.layout), len(self.layout[0]))
        self.desc = np.asarray([list(row) for row in self.layout], dtype="c")
        n_states = self.shape[0] * self.shape[1]
        (start,) = find_cells(list(self.layout), "S")
        self.start_state_index = self._index(*start)
        self.initial_state_distrib = np.zeros(n_states)
        self.initial_state_distrib[self.start_state_index] = 1.0
        self.P = {
            s: {a: [self._outcome(divmod(s, self.shape[1]), a)] for a in _MOVES}
            for s in range(n_states)
        }
        self.observation_space = spaces.Discrete(n_states)
        self.action_space = spaces.Discrete(len(_MOVES))
        self.render_mode = render_mode
        self.s = self.start_state_index
        self.lastaction: int | None = None

    def _index(self, row: int, col: int) -> int:
        return row * self.shape[1] + col

    def _outcome(self, position: tuple[int, int], action: int) -> tuple[float, int, float, bool]:
        # every cell gets a row of P, cliff and goal cells too (as in gymnasium), so the model is
        # a complete [S, A, S] table even over states the agent never occupies
        dr, dc = _MOVES[action]
        row = min(max(position[0] + dr, 0), self.shape[0] - 1)
        col = min(max(position[1] + dc, 0), self.shape[1] - 1)
        cell = self.layout[row][col]
        if cell == "C":
            return 1.0, self.start_state_index, CLIFF_REWARD, False
        return 1.0, self._index(row, col), STEP_REWARD, cell == "G"

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # the start is a single cell; sampling keeps reset driven by initial_state_distrib, the
        # same table the tabular model reads
        self.s = int(self.np_random.choice(len(self.initial_state_distrib),
                                           p=self.initial_state_distrib))
        self.lastaction = None
        return self.s, {"prob": 1.0}

    def step(self, action):
        prob, s_next, reward, terminated = self.P[self.s][int(action)][0]
        self.s = s_next
        self.lastaction = int(action)
        # truncation is the TimeLimit's job (gym.make adds it from the registered cap)
        return s_next, reward, terminated, False, {"prob": prob}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='ansi'.")
            return None
        row, col = divmod(self.s, self.shape[1])
        lines = [list(r) for r in self.layout]
        lines[row][col] = "x"
        return "\n".join("".join(line) for line in lines) + "\n"


def make_cliffwalking(
    *, level: int | None = None, layout: str | Path | None = None, **kwargs
) -> CliffWalkingGrid:
    """Builds a CliffWalking env from a shipped level or a layout file of the same format.

    Examples:
        >>> from erpo_torchrl.envs.cliffwalking import make_cliffwalking
        >>> env = make_cliffwalking(level=1)
        >>> int(env.observation_space.n), int(env.action_space.n)
        (72, 4)
    """
    layout = level_layout("cliffwalking", level, layout)
    return CliffWalkingGrid(read_cliffwalking_layout(layout), **kwargs)


register_family(
    "CliffWalking", make_cliffwalking, gamma=CLIFFWALKING_GAMMA, max_steps=CLIFFWALKING_MAX_STEPS
)
# its ERPO defaults, budgets and baselines' hyperparameters are in the shipped tables
declare_family(name="CliffWalking", picture=Picture(
    scene="cells", colours={"S": "#e8e8e8", ".": "#e8e8e8", "C": "#8b5a2b", "G": "#f2c14e"}))
__all__ += ["LayoutError"]
