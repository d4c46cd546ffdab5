"""The Taxi family: a 5x5 city with walls between cells both ways, a base level and three levels.

The rules are those of gymnasium's ``Taxi-v3``: the taxi picks a passenger up at one of four
stations (R, G, Y, B) and drops them off at their destination. Every step pays -1, a drop-off at
the destination pays +20 and ends the episode, an illegal pickup or drop-off pays -10, and a
drop-off with the passenger on board at another station leaves them there (-1). A move into a wall
leaves the taxi where it is (-1). The state is one integer,
``((row * n_cols + col) * (n_stations + 1) + passenger) * n_stations + destination``, where
``passenger == n_stations`` means "in the taxi"; on the 5x5 map with four stations this is exactly
gymnasium's encoding (500 states). Actions: 0 south, 1 north, 2 east, 3 west, 4 pickup,
5 drop-off. Episodes start uniformly over the states with the passenger waiting at a station
other than the destination, the taxi anywhere.

Gymnasium's map only has walls between columns; here walls may also sit between rows. The base
level has no interior walls at all, and each level adds walls across the routes that the base
policy (optimal on level 0) drives, so that it runs into them and stays there until the cap.

Layout format (``envs/taxi/L*.txt``): lines starting with ``#`` are comments, blank lines are
ignored. A grid of ``R`` rows and ``C`` columns is drawn with ``2R + 1`` lines of ``2C + 1``
characters. Cells sit where both the line and the column of the drawing are even, counting
from 1 at its first line and its left border: a cell is ``' '`` (empty) or a station letter
``R``, ``G``, ``Y``, ``B`` (each exactly once). Between two cells of a row sits ``|`` (a wall) or
``:`` (open); between two cells of a column sits ``-`` (a wall) or ``' '`` (open). The outer
border is all walls. The corners between wall positions carry no meaning and may be ``+``,
``-``, ``|`` or ``' '``. Gymnasium's map, with row walls drawn, reads::

    +-+-+-+-+-+
    |R: | : :G|
    + + + + + +
    | : | : : |
    + + + + + +
    | : : : : |
    + + + + + +
    | | : | : |
    + + + + + +
    |Y| : |B: |
    +-+-+-+-+-+
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from erpo_torchrl.envs.layouts import (
    LayoutError,
    level_layout,
    max_layout_cells,
    read_layout,
    read_layout_text,
)
from erpo_torchrl.envs.registry import register_family
from erpo_torchrl.families import Picture, declare_family

__all__ = [
    "STATIONS",
    "TAXI_GAMMA",
    "TAXI_MAX_STEPS",
    "TaxiGrid",
    "TaxiLayout",
    "make_taxi",
    "read_taxi_layout",
]

TAXI_GAMMA = 0.99
# the longest optimal episode on the shipped levels is a few dozen steps; 200 is gymnasium's cap
TAXI_MAX_STEPS = 200
# station letters in the order of their index in the state (gymnasium's order)
STATIONS = "RGYB"
SOUTH, NORTH, EAST, WEST, PICKUP, DROPOFF = range(6)
ACTION_NAMES = ("South", "North", "East", "West", "Pickup", "Dropoff")
# (row, column) offset of each move action
MOVES = {SOUTH: (1, 0), NORTH: (-1, 0), EAST: (0, 1), WEST: (0, -1)}
STEP_REWARD, DELIVERY_REWARD, ILLEGAL_REWARD = -1, 20, -10

_CELL_CHARS = " " + STATIONS
_COLUMN_WALL, _COLUMN_OPEN = "|", ":"
_ROW_WALL, _ROW_OPEN = "-", " "
_CORNER_CHARS = "+-| "


@dataclass(frozen=True)
class TaxiLayout:
    """A checked Taxi map.

    Attributes:
        n_rows: rows of cells.
        n_cols: columns of cells.
        stations: ``(row, col)`` of each station, in the order of :data:`STATIONS`.
        blocked: ``(row, col, action)`` of every move that a wall (or the border) forbids.
        drawing: the lines of the layout drawing (for rendering).
    """

    n_rows: int
    n_cols: int
    stations: tuple[tuple[int, int], ...]
    blocked: frozenset[tuple[int, int, int]]
    drawing: tuple[str, ...]

    def can_move(self, row: int, col: int, action: int) -> bool:
        """Whether a move action leaves cell ``(row, col)``."""
        return (row, col, action) not in self.blocked

    def neighbours(self, row: int, col: int) -> list[tuple[int, int]]:
        """Cells one open move away from ``(row, col)``."""
        return [
            (row + dr, col + dc)
            for action, (dr, dc) in MOVES.items()
            if self.can_move(row, col, action)
        ]


def _content_lines(text: str) -> list[int]:
    """1-based line numbers of the lines that :func:`read_layout` keeps as rows."""
    return [
        n
        for n, line in enumerate(text.splitlines(), start=1)
        if line.rstrip() and not line.rstrip().lstrip().startswith("#")
    ]


def read_taxi_layout(path: str | Path) -> TaxiLayout:
    """Reads and checks a Taxi layout (format in the module docstring).

    Raises:
        LayoutError: naming file, line and column, for an unknown character, a non-rectangular
            drawing, a drawing of even size, a character out of place (a wall where a cell
            belongs, a ``-`` between columns, a gap in the border, ...), a missing or duplicate
            station, or a station that cannot be reached from station R.
    """
    text = read_layout_text(path)
    # a state per cell, passenger place (a station or the taxi) and destination; the drawing
    # has about four characters per cell
    cells = max_layout_cells(states_per_cell=5, n_actions=6, n_successors=1)
    rows = read_layout(path, allowed=_CELL_CHARS + "+-|:", max_cells=cells, text=text)
    line_of = _content_lines(text)
    height, width = len(rows), len(rows[0])
    if height < 3 or height % 2 == 0:
        raise LayoutError(
            f"{path}:{line_of[-1]}:1: a Taxi layout needs an odd number (>= 3) of lines "
            f"(2 x rows + 1), got {height}."
        )
    if width < 3 or width % 2 == 0:
        raise LayoutError(
            f"{path}:{line_of[0]}:{width}: a Taxi layout needs an odd width (>= 3) "
            f"(2 x columns + 1), got {width}."
        )

    def fail(i: int, j: int, message: str) -> LayoutError:
        return LayoutError(f"{path}:{line_of[i]}:{j + 1}: {message}")

    found, blocked = _read_taxi_drawing(rows, fail, line_of)
    missing = [s for s in STATIONS if s not in found]
    if missing:
        raise LayoutError(
            f"{path}: a Taxi layout needs each station {', '.join(STATIONS)} exactly once; "
            f"missing {', '.join(repr(s) for s in missing)}."
        )
    layout = TaxiLayout(
        n_rows=height // 2,
        n_cols=width // 2,
        stations=tuple(found[s] for s in STATIONS),
        blocked=frozenset(blocked),
        drawing=tuple(rows),
    )
    _check_stations_reachable(layout, fail)
    return layout


def _read_taxi_drawing(
    rows: list[str], fail: Callable[[int, int, str], LayoutError], line_of: list[int]
) -> tuple[dict[str, tuple[int, int]], set[tuple[int, int, int]]]:
    """The stations (letter: cell) and the blocked moves (row, column, action) of a Taxi
    drawing of odd size, every character checked to be in its place (``fail(i, j, message)``
    is the error at character ``j`` of row ``i``)."""
    height, width = len(rows), len(rows[0])
    found: dict[str, tuple[int, int]] = {}
    blocked: set[tuple[int, int, int]] = set()
    for i, row in enumerate(rows):
        for j, char in enumerate(row):
            border = i in (0, height - 1) or j in (0, width - 1)
            if i % 2 and j % 2:  # a cell
                if char not in _CELL_CHARS:
                    raise fail(i, j, f"{char!r} out of place: a cell is ' ' or a station letter.")
                if char in STATIONS:
                    if char in found:
                        r, c = found[char]
                        raise fail(
                            i, j,
                            f"duplicate station {char!r} (also at line {line_of[2 * r + 1]} "
                            f"column {2 * c + 2}).",
                        )
                    found[char] = (i // 2, j // 2)
            elif i % 2:  # between two cells of a row (or the left/right border)
                allowed = _COLUMN_WALL if border else _COLUMN_WALL + _COLUMN_OPEN
                if char not in allowed:
                    where = "the border must be '|'" if border else "between columns: '|' or ':'"
                    raise fail(i, j, f"{char!r} out of place: {where}.")
                if char == _COLUMN_WALL:
                    r, c = i // 2, j // 2  # the cell east of this position is (r, c)
                    if c > 0:
                        blocked.add((r, c - 1, EAST))
                    if c < width // 2:
                        blocked.add((r, c, WEST))
            elif j % 2:  # between two cells of a column (or the top/bottom border)
                allowed = _ROW_WALL if border else _ROW_WALL + _ROW_OPEN
                if char not in allowed:
                    where = "the border must be '-'" if border else "between rows: '-' or ' '"
                    raise fail(i, j, f"{char!r} out of place: {where}.")
                if char == _ROW_WALL:
                    r, c = i // 2, j // 2  # the cell south of this position is (r, c)
                    if r > 0:
                        blocked.add((r - 1, c, SOUTH))
                    if r < height // 2:
                        blocked.add((r, c, NORTH))
            elif char not in _CORNER_CHARS:
                raise fail(i, j, f"{char!r} out of place: a corner is '+', '-', '|' or ' '.")
    return found, blocked


def _check_stations_reachable(layout: TaxiLayout,
                              fail: Callable[[int, int, str], LayoutError]) -> None:
    """Raises ``fail``'s error at the first station that cannot be reached from station R."""
    # walls block both ways, so every station reachable from R means all reach each other
    seen = {layout.stations[0]}
    queue = deque(seen)
    while queue:
        for cell in layout.neighbours(*queue.popleft()):
            if cell not in seen:
                seen.add(cell)
                queue.append(cell)
    for letter, (r, c) in zip(STATIONS, layout.stations):
        if (r, c) not in seen:
            raise fail(
                2 * r + 1, 2 * c + 1, f"station {letter!r} cannot be reached from station 'R'."
            )


class TaxiGrid(gym.Env):
    """Gymnasium's Taxi rules on a :class:`TaxiLayout` with walls both ways.

    Attributes:
        P: the exact model, ``P[s][a] = [(1.0, next_state, reward, terminated)]``.
        initial_state_distrib: ``[n_states]`` start distribution.
        s: the current state.

    Examples:
        >>> from erpo_torchrl.envs.taxi import make_taxi
        >>> env = make_taxi(level=0)
        >>> int(env.observation_space.n), int(env.action_space.n)
        (500, 6)
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, layout: TaxiLayout, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}.")
        self.layout = layout
        self.render_mode = render_mode
        self.n_stations = len(layout.stations)
        n_states = layout.n_rows * layout.n_cols * (self.n_stations + 1) * self.n_stations
        self.observation_space = spaces.Discrete(n_states)
        self.action_space = spaces.Discrete(6)
        self.P: dict[int, dict[int, list[tuple[float, int, int, bool]]]] = {}
        self.initial_state_distrib = np.zeros(n_states)
        for s in range(n_states):
            row, col, passenger, destination = self.decode(s)
            if passenger < self.n_stations and passenger != destination:
                self.initial_state_distrib[s] = 1.0
            self.P[s] = {a: [(1.0, *self._outcome(row, col, passenger, destination, a))]
                         for a in range(6)}
        self.initial_state_distrib /= self.initial_state_distrib.sum()
        self.s = 0
        self.lastaction: int | None = None

    def encode(self, row: int, col: int, passenger: int, destination: int) -> int:
        """The state integer of a taxi position, passenger location and destination."""
        return ((row * self.layout.n_cols + col) * (self.n_stations + 1) + passenger) * (
            self.n_stations
        ) + destination

    def decode(self, state: int) -> tuple[int, int, int, int]:
        """``(row, col, passenger, destination)`` of a state integer."""
        rest, destination = divmod(int(state), self.n_stations)
        rest, passenger = divmod(rest, self.n_stations + 1)
        row, col = divmod(rest, self.layout.n_cols)
        return row, col, passenger, destination

    def _outcome(
        self, row: int, col: int, passenger: int, destination: int, action: int
    ) -> tuple[int, int, bool]:
        """``(next_state, reward, terminated)`` of an action: the rules, written once."""
        here = (row, col)
        on_board = passenger == self.n_stations
        reward, terminated = STEP_REWARD, False
        if action in MOVES:
            if self.layout.can_move(row, col, action):
                dr, dc = MOVES[action]
                row, col = row + dr, col + dc
        elif action == PICKUP:
            if not on_board and here == self.layout.stations[passenger]:
                passenger = self.n_stations
            else:
                reward = ILLEGAL_REWARD
        elif on_board and here == self.layout.stations[destination]:
            passenger, reward, terminated = destination, DELIVERY_REWARD, True
        elif on_board and here in self.layout.stations:
            # set down at another station: legal (gymnasium's rule), the passenger waits there
            passenger = self.layout.stations.index(here)
        else:
            reward = ILLEGAL_REWARD
        return self.encode(row, col, passenger, destination), reward, terminated

    def step(self, action):
        ((prob, s_next, reward, terminated),) = self.P[self.s][int(action)]
        self.s, self.lastaction = s_next, int(action)
        return int(s_next), reward, terminated, False, {"prob": prob}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.s = int(self.np_random.choice(len(self.initial_state_distrib),
                                           p=self.initial_state_distrib))
        self.lastaction = None
        return self.s, {"prob": float(self.initial_state_distrib[self.s])}

    def render(self) -> str | None:
        """The layout drawing with the taxi (``T``, ``@`` when carrying), passenger ``p`` and
        destination marked (``render_mode="ansi"``)."""
        if self.render_mode is None:
            gym.logger.warn("render() needs a render_mode: build the env with render_mode='ansi'.")
            return None
        row, col, passenger, destination = self.decode(self.s)
        lines = [list(line) for line in self.layout.drawing]
        if passenger < self.n_stations:
            r, c = self.layout.stations[passenger]
            lines[2 * r + 1][2 * c + 1] = "p"
        r, c = self.layout.stations[destination]
        lines[2 * r + 1][2 * c + 1] = lines[2 * r + 1][2 * c + 1].lower()
        lines[2 * row + 1][2 * col + 1] = "@" if passenger == self.n_stations else "T"
        text = "\n".join("".join(line) for line in lines)
        if self.lastaction is not None:
            text += f"\n  ({ACTION_NAMES[self.lastaction]})"
        return text + "\n"


def make_taxi(*, level: int | None = None, layout: str | Path | None = None, **kwargs) -> TaxiGrid:
    """Builds a Taxi env from a shipped level or a layout file of the same format.

    Examples:
        >>> from erpo_torchrl.envs.taxi import make_taxi
        >>> int(make_taxi(level=2).observation_space.n)
        500
    """
    layout = level_layout("taxi", level, layout)
    return TaxiGrid(read_taxi_layout(layout), **kwargs)


register_family("Taxi", make_taxi, gamma=TAXI_GAMMA, max_steps=TAXI_MAX_STEPS)
# its ERPO defaults, budgets and baselines' hyperparameters are in the shipped tables
declare_family(name="Taxi", picture=Picture(scene="taxi"))
__all__ += ["LayoutError"]
