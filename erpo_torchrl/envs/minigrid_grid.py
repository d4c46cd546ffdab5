"""Minigrid levels as tabular MDPs: the layout format and the env shared by the minigrid families.

The dynamics are those of minigrid's :class:`~minigrid.minigrid_env.MiniGridEnv`, which this
module runs unchanged on a grid of its ``Wall``, ``Lava`` and ``Goal`` objects read from a layout
file. What changes is what the agent sees and may do, so that a level is a small finite MDP:

* **State**: the agent's cell and direction, fully observed, as one integer
  ``(y * width + x) * 4 + direction`` in ``Discrete(width * height * 4)``, where ``(x, y)`` is
  minigrid's position (``x`` the column, ``y`` the row, from the top-left corner) and
  ``direction`` minigrid's (0 east, 1 south, 2 west, 3 north). Every cell has its four states,
  walls included (the agent never stands in one), so every layout of the same size has the same
  states with the same meaning: a policy of one level is a policy of every other.
* **Actions**: ``Discrete(3)``, minigrid's first three: 0 turn left, 1 turn right, 2 forward.
  A step forward into a wall leaves the agent where it is.
* **Reward**: 1 on stepping onto a goal (the episode ends), 0 on every other step; stepping onto
  lava ends the episode with 0. Minigrid's own success reward ``1 - 0.9 * step_count /
  max_steps`` depends on the step count, which is not part of the state, so it is not Markov in
  ``(x, y, direction)``; here the family's discount (``gamma < 1``) is what makes shorter paths
  better: reaching the goal after ``t`` steps is worth ``gamma ** (t - 1)``.
* **Cap**: episodes are cut by the ``TimeLimit`` that ``gym.make`` adds from the family's
  registered cap; the minigrid env's own step counter plays no part (its ``truncated`` flag is
  not passed on), so that the env can be stepped from any state, as the tabular model is.

The exact model (``P``, as gymnasium's toy-text envs have it) is built by putting the minigrid
agent in every state and stepping it with every action: it is minigrid's dynamics, not a copy of
them.

Layout format (``envs/<family>/L*.txt``): lines starting with ``#`` are comments, blank lines are
ignored; every other line is one row of the grid, top row first, one character per cell:

* ``W`` a wall, ``.`` floor, ``L`` lava, ``G`` a goal (at least one);
* the start, exactly one, drawn as the direction the agent faces there: ``>`` east, ``v`` south,
  ``<`` west, ``^`` north (the cell itself is floor).

The grid is rectangular, its outer border is all walls (minigrid needs a wall in front of an agent
at the edge), and a goal must be reachable from the start without crossing lava or walls.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Goal, Lava, Wall
from minigrid.minigrid_env import MiniGridEnv

from erpo_torchrl.envs.layouts import (
    LayoutError,
    _where,
    find_cells,
    level_layout,
    max_layout_cells,
    read_layout,
    read_layout_text,
    reachable,
)
from erpo_torchrl.envs.registry import register_family

__all__ = [
    "ACTION_NAMES",
    "DIRECTIONS",
    "FORWARD",
    "LEFT",
    "RIGHT",
    "LayoutMiniGridEnv",
    "MiniGridLayout",
    "TabularMiniGrid",
    "make_minigrid_level",
    "read_minigrid_layout",
    "register_minigrid_family",
]

# minigrid's action indices (minigrid.core.actions.Actions) of the three actions kept
LEFT, RIGHT, FORWARD = 0, 1, 2
ACTION_NAMES = ("left", "right", "forward")
# the start character of each minigrid direction, in minigrid's order (0 east .. 3 north)
DIRECTIONS = ">v<^"
WALL, FLOOR, LAVA, GOAL = "W", ".", "L", "G"
_CELLS = WALL + FLOOR + LAVA + GOAL + DIRECTIONS
_OBJECTS = {WALL: Wall, LAVA: Lava, GOAL: Goal}
_MISSION = "get to the green goal square"


@dataclass(frozen=True)
class MiniGridLayout:
    """A checked minigrid layout.

    Attributes:
        rows: the grid, top row first, as in the file (the start drawn as its direction).
        start: ``(x, y)`` of the start cell (column, row).
        start_dir: minigrid's direction the agent faces at the start (0 east .. 3 north).
    """

    rows: tuple[str, ...]
    start: tuple[int, int]
    start_dir: int

    @property
    def width(self) -> int:
        return len(self.rows[0])

    @property
    def height(self) -> int:
        return len(self.rows)

    def cell(self, x: int, y: int) -> str:
        """The character of cell ``(x, y)``, the start read as floor."""
        char = self.rows[y][x]
        return FLOOR if char in DIRECTIONS else char


def read_minigrid_layout(path: str | Path, *, family: str) -> MiniGridLayout:
    """Reads and checks a minigrid layout (format in the module docstring).

    Args:
        path: the layout file.
        family: the family's name, for the messages.

    Raises:
        LayoutError: naming file, line and column, for an unknown character, a non-rectangular
            grid, a border cell that is not a wall, not exactly one start, no goal, or no goal
            reachable from the start without crossing lava.
    """
    text = read_layout_text(path)
    # a state per cell and direction; turn left, turn right, forward
    cells = max_layout_cells(states_per_cell=4, n_actions=3, n_successors=1)
    rows = read_layout(path, allowed=_CELLS, max_cells=cells, text=text)
    height, width = len(rows), len(rows[0])
    for r, row in enumerate(rows):
        for c, char in enumerate(row):
            if char != WALL and (r in (0, height - 1) or c in (0, width - 1)):
                raise LayoutError(
                    f"{path}: the outer border of a {family} layout must be all walls {WALL!r}; "
                    f"{_where(text, r, c)} holds {char!r}."
                )
    starts = [cell for direction in DIRECTIONS for cell in find_cells(rows, direction)]
    if len(starts) != 1:
        where = ", ".join(_where(text, r, c) for r, c in sorted(starts)) or "none found"
        raise LayoutError(
            f"{path}: a {family} layout needs exactly one start, drawn as the direction the agent "
            f"faces: {' '.join(repr(d) for d in DIRECTIONS)} ({where})."
        )
    goals = find_cells(rows, GOAL)
    if not goals:
        raise LayoutError(f"{path}: a {family} layout needs at least one goal {GOAL!r}.")
    (start,) = starts
    if not set(goals) & reachable(rows, start, passable=FLOOR + GOAL + DIRECTIONS):
        raise LayoutError(
            f"{path}: no goal {GOAL!r} can be reached from the start at "
            f"{_where(text, *start)} without crossing lava {LAVA!r} or a wall {WALL!r}."
        )
    row, col = start
    return MiniGridLayout(
        rows=tuple(rows), start=(col, row), start_dir=DIRECTIONS.index(rows[row][col])
    )


class LayoutMiniGridEnv(MiniGridEnv):
    """Minigrid's env on a :class:`MiniGridLayout`, with a Markov success reward.

    Everything but the grid and the reward is minigrid's: its dict observations, its seven
    actions, its step counter. :class:`TabularMiniGrid` is the view of it that the families
    register.

    Args:
        layout: the grid, the start and the start direction.
        max_steps: minigrid's own step cap (``4 * width * height`` by default, as minigrid's).
        **kwargs: further arguments of :class:`~minigrid.minigrid_env.MiniGridEnv`
            (``render_mode``, ``highlight``, ``tile_size``, ...).
    """

    def __init__(self, layout: MiniGridLayout, *, max_steps: int | None = None, **kwargs):
        self.layout = layout
        super().__init__(
            mission_space=MissionSpace(mission_func=self._gen_mission),
            width=layout.width,
            height=layout.height,
            max_steps=4 * layout.width * layout.height if max_steps is None else max_steps,
            # the agent is given the whole state, so nothing is gained by occlusion
            see_through_walls=True,
            **kwargs,
        )

    @staticmethod
    def _gen_mission() -> str:
        return _MISSION

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        for y in range(height):
            for x in range(width):
                obj = _OBJECTS.get(self.layout.cell(x, y))
                if obj is not None:
                    self.grid.set(x, y, obj())
        self.agent_pos = self.layout.start
        self.agent_dir = self.layout.start_dir
        self.mission = _MISSION

    def _reward(self) -> float:
        # the same for every success, so that the reward is a function of the transition alone
        return 1.0


class TabularMiniGrid(gym.Env):
    """A minigrid level as a fully observed tabular MDP (see the module docstring).

    It holds a :class:`LayoutMiniGridEnv` as ``minigrid`` and passes every action to it. Like the
    toy-text envs it exposes its exact model as ``P[s][a] = [(prob, next_state, reward,
    terminated)]`` and ``initial_state_distrib``, and the current state as ``s`` (settable: it
    puts the minigrid agent there, which the model and the tests use to step from any state).
    States inside walls, where the agent never stands, have absorbing rows in ``P`` (reward 0)
    so that the model is a complete ``[S, A, S]`` table; ``s`` cannot be set to them.

    Args:
        layout: the grid, the start and the start direction.
        render_mode: ``None``, ``"ansi"`` (the layout with the agent drawn as its direction) or
            ``"rgb_array"`` (minigrid's picture of the whole grid).
        max_steps: the minigrid env's own cap (which this env does not pass on; see the module
            docstring); ``4 * width * height`` by default.

    Examples:
        >>> from erpo_torchrl.envs.minigrid_grid import FORWARD, MiniGridLayout, TabularMiniGrid
        >>> env = TabularMiniGrid(MiniGridLayout(("WWWWW", "W>.GW", "WWWWW"), (1, 1), 0))
        >>> env.reset(seed=0)
        (24, {'prob': 1.0})
        >>> env.step(FORWARD)[:3], env.step(FORWARD)[:3]
        ((28, 0.0, False), (32, 1.0, True))
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 10}

    def __init__(
        self, layout: MiniGridLayout, render_mode: str | None = None, max_steps: int | None = None
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}."
            )
        self.layout = layout
        self.render_mode = render_mode
        self.minigrid = LayoutMiniGridEnv(
            layout,
            max_steps=max_steps,
            render_mode="rgb_array" if render_mode == "rgb_array" else None,
            # a fully observed agent: no highlighted field of view in the pictures
            highlight=False,
        )
        n_states = layout.width * layout.height * 4
        self.observation_space = spaces.Discrete(n_states)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self.minigrid.reset()
        start = self.s
        self.initial_state_distrib = np.zeros(n_states)
        self.initial_state_distrib[start] = 1.0
        self.P: dict[int, dict[int, list[tuple[float, int, float, bool]]]] = {}
        for s in range(n_states):
            if self.is_wall(s):
                self.P[s] = {a: [(1.0, s, 0.0, False)] for a in range(len(ACTION_NAMES))}
                continue
            self.P[s] = {}
            for a in range(len(ACTION_NAMES)):
                self.s = s
                self.P[s][a] = [(1.0, *self._step_minigrid(a))]
        self.minigrid.reset()
        self.lastaction: int | None = None

    def encode(self, x: int, y: int, direction: int) -> int:
        """The state integer of the agent at cell ``(x, y)`` facing ``direction``."""
        return (int(y) * self.layout.width + int(x)) * 4 + int(direction)

    def decode(self, state: int) -> tuple[int, int, int]:
        """``(x, y, direction)`` of a state integer."""
        cell, direction = divmod(int(state), 4)
        y, x = divmod(cell, self.layout.width)
        return x, y, direction

    def is_wall(self, state: int) -> bool:
        """Whether ``state`` puts the agent inside a wall (a state it never reaches)."""
        x, y, _ = self.decode(state)
        return self.layout.cell(x, y) == WALL

    @property
    def s(self) -> int:
        """The current state: the minigrid agent's position and direction."""
        x, y = self.minigrid.agent_pos
        return self.encode(x, y, self.minigrid.agent_dir)

    @s.setter
    def s(self, state: int) -> None:
        if not self.observation_space.contains(state) or self.is_wall(state):
            raise ValueError(
                f"state {state!r} is not one the agent can be in: states are 0.."
                f"{self.observation_space.n - 1} and not inside a wall {WALL!r}."
            )
        x, y, direction = self.decode(state)
        self.minigrid.agent_pos = (x, y)
        self.minigrid.agent_dir = direction

    def _step_minigrid(self, action: int) -> tuple[int, float, bool]:
        """``(next_state, reward, terminated)`` of one step of the minigrid env: the dynamics,
        for :meth:`step` and for the model alike."""
        _, reward, terminated, _, _ = self.minigrid.step(action)
        return self.s, float(reward), bool(terminated)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.minigrid.reset(seed=seed)
        self.lastaction = None
        return self.s, {"prob": 1.0}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(
                f"action must be one of 0 (left), 1 (right), 2 (forward), got {action!r}."
            )
        s_next, reward, terminated = self._step_minigrid(int(action))
        self.lastaction = int(action)
        # truncation is the TimeLimit's job (gym.make adds it from the registered cap)
        return s_next, reward, terminated, False, {"prob": 1.0}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='ansi' or 'rgb_array'."
            )
            return None
        if self.render_mode == "rgb_array":
            return self.minigrid.render()
        x, y, direction = self.decode(self.s)
        lines = [[self.layout.cell(i, j) for i in range(self.layout.width)]
                 for j in range(self.layout.height)]
        lines[y][x] = DIRECTIONS[direction]
        text = "\n".join("".join(line) for line in lines)
        if self.lastaction is not None:
            text += f"\n  ({ACTION_NAMES[self.lastaction]})"
        return text + "\n"

    def close(self) -> None:
        self.minigrid.close()
        super().close()


def make_minigrid_level(
    family: str,
    *,
    max_steps: int,
    level: int | None = None,
    layout: str | Path | None = None,
    **kwargs,
) -> TabularMiniGrid:
    """Builds a level of the minigrid family ``family`` from a shipped level or a layout file.

    Args:
        family: the family's name; its shipped levels are ``envs/<family in lower case>/L*.txt``.
        max_steps: the family's cap (:class:`TabularMiniGrid`'s ``max_steps``).
        level: a shipped level, 0..3; or
        layout: a layout file of the same format (exactly one of ``level`` and ``layout``).
        **kwargs: further arguments of :class:`TabularMiniGrid` (``render_mode``).

    Raises:
        ValueError: both or neither of ``level`` and ``layout``, or a level outside 0..3.
        LayoutError: as :func:`read_minigrid_layout`.

    Examples:
        >>> from erpo_torchrl.envs.minigrid_grid import make_minigrid_level
        >>> env = make_minigrid_level("WallsLava", max_steps=256, level=3)
        >>> int(env.observation_space.n), int(env.action_space.n)
        (256, 3)
    """
    path = level_layout(family.lower(), level, layout)
    return TabularMiniGrid(read_minigrid_layout(path, family=family), max_steps=max_steps, **kwargs)


def register_minigrid_family(
    family: str, *, gamma: float, max_steps: int
) -> tuple[Callable[..., TabularMiniGrid], Callable[..., MiniGridLayout]]:
    """Registers the levels of a minigrid family
    (:func:`~erpo_torchrl.envs.registry.register_family`) and returns its builder and its
    layout reader: :func:`make_minigrid_level` for the family (``make(level=k)`` or
    ``make(layout=path)``) and :func:`read_minigrid_layout` for the family (``read(path)``).
    """
    make = partial(make_minigrid_level, family, max_steps=max_steps)
    register_family(family, make, gamma=gamma, max_steps=max_steps)
    return make, partial(read_minigrid_layout, family=family)
