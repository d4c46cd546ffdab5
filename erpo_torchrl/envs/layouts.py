"""Grid layouts as plain text files: reading, validation with line/column errors, location."""

from __future__ import annotations

from collections import deque
from importlib import resources
from pathlib import Path

from erpo_torchrl.memory_budget import MODEL_MEMORY_VARIABLE, gib, model_bytes, model_memory_budget

__all__ = [
    "LEVELS",
    "LayoutError",
    "level_layout",
    "layout_path",
    "read_layout",
    "read_start_goal_layout",
    "reachable",
]

# every family has a base level and three changed ones
LEVELS = 4


class LayoutError(ValueError):
    """A malformed layout file; the message names the file, line and column."""


def layout_path(family_dir: str, name: str) -> Path:
    """Path of a shipped layout, e.g. ``layout_path("frozenlake", "L1.txt")``.

    The layouts live in the repository's ``envs/`` folder and are installed as the package data
    ``erpo_torchrl.layouts``.
    """
    path = Path(str(resources.files("erpo_torchrl.layouts"))) / family_dir / name
    if not path.is_file():
        raise FileNotFoundError(f"no shipped layout {family_dir}/{name} (looked at {path}).")
    return path


def level_layout(family_dir: str, level: int | None, layout: str | Path | None) -> Path:
    """The layout file of a shipped ``level`` (0..3) or a user's ``layout`` file, exactly one given.

    Raises:
        ValueError: both or neither given, or a level outside 0..3.
    """
    if (level is None) == (layout is None):
        raise ValueError(f"give exactly one of level (0..{LEVELS - 1}) or layout (a layout file).")
    if layout is not None:
        return Path(layout)
    if level not in range(LEVELS):
        raise ValueError(f"level must be one of 0..{LEVELS - 1}, got {level!r}.")
    return layout_path(family_dir, f"L{level}.txt")


# a layout file longer than this is not read at all (a 4,000 x 4,000 map and its newlines)
_MAX_FILE_BYTES = 1 << 24
# what a layout's gymnasium env takes per state to hold its toy-text P (a dict of lists of
# tuples: about 1.1 kB per state of a 300x300 lake, measured; rounded up)
TOY_TEXT_BYTES_PER_STATE = 1_500


def max_layout_cells(*, states_per_cell: int, n_actions: int, n_successors: int) -> int:
    """The most cells a layout may have: its exact model (``states_per_cell`` states a cell,
    ``n_actions`` actions, at most ``n_successors`` next states a pair) and its env's toy-text
    ``P`` within :func:`~erpo_torchrl.tabular.model_memory_budget`."""
    per_state = model_bytes(1, n_actions, n_successors) + TOY_TEXT_BYTES_PER_STATE
    return max(1, int(model_memory_budget() // (states_per_cell * per_state)))


def read_layout_text(path: str | Path) -> str:
    """The text of a layout file, read only if it is small enough to be one.

    Raises:
        LayoutError: a missing file, one over 1 MiB, or one that is not UTF-8 text, named.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > _MAX_FILE_BYTES:
            raise LayoutError(f"{path}: {size} bytes is not a layout (at most {_MAX_FILE_BYTES} "
                              "bytes).")
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise LayoutError(f"{path}: not a text layout (byte {err.start} is not UTF-8).") from None
    except OSError as err:
        raise LayoutError(f"{path}: cannot read the layout: {err.strerror}.") from None


def read_layout(source: str | Path, *, allowed: str, max_cells: int,
                text: str | None = None) -> list[str]:
    """Reads a rectangular grid of characters.

    Lines starting with ``#`` are comments; blank lines are ignored. Every other line is one row
    of the grid.

    Args:
        source: the file to read (also named in errors).
        allowed: the characters a cell may hold.
        max_cells: the most cells the grid may have (checked while reading, before anything is
            built from it; :func:`max_layout_cells` gives a family's).
        text: the content, if already read (``source`` then only names it).

    Raises:
        LayoutError: for an unknown character, a row of another width, or a grid over
            ``max_cells``, naming line and column.
    """
    if text is None:
        text = read_layout_text(source)
    rows: list[str] = []
    width = None
    first_line = None
    for line_no, line in enumerate(text.splitlines(), start=1):
        row = line.rstrip()
        if not row or row.lstrip().startswith("#"):
            continue
        for col, char in enumerate(row, start=1):
            if char not in allowed:
                raise LayoutError(
                    f"{source}:{line_no}:{col}: unknown character {char!r}; "
                    f"allowed characters are {' '.join(repr(c) for c in allowed)}."
                )
        if width is None:
            width, first_line = len(row), line_no
        elif len(row) != width:
            raise LayoutError(
                f"{source}:{line_no}:{min(len(row), width) + 1}: the layout is not rectangular; "
                f"this row has {len(row)} cells, the row on line {first_line} has {width}."
            )
        rows.append(row)
        if len(rows) * width > max_cells:
            raise LayoutError(
                f"{source}:{line_no}: the layout has more than {max_cells} cells ({len(rows)} "
                f"rows of {width} so far): its exact model would take more than the memory "
                f"budget of {gib(model_memory_budget())}; set {MODEL_MEMORY_VARIABLE} to raise it."
            )
    if not rows:
        raise LayoutError(f"{source}: the layout has no rows.")
    return rows


def find_cells(rows: list[str], char: str) -> list[tuple[int, int]]:
    """``(row, col)`` of every cell holding ``char``."""
    return [(r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch == char]


def reachable(rows: list[str], start: tuple[int, int], passable: str) -> set[tuple[int, int]]:
    """Cells reachable from ``start`` by moves between 4-neighbours whose character is passable."""
    seen = {start}
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if (
                0 <= nr < len(rows)
                and 0 <= nc < len(rows[0])
                and (nr, nc) not in seen
                and rows[nr][nc] in passable
            ):
                seen.add((nr, nc))
                queue.append((nr, nc))
    return seen


def read_start_goal_layout(
    path: str | Path, *, family: str, allowed: str, blocked: str, blocked_name: str
) -> list[str]:
    """Reads a grid with one start ``S`` and goals ``G``, and checks that a goal can be reached.

    Args:
        path: the layout file.
        family: the family's name, for the messages.
        allowed: the characters a cell may hold.
        blocked: the characters that cannot be walked through on the way to a goal.
        blocked_name: what they are called in the messages, e.g. ``"a hole 'H'"``.

    Raises:
        LayoutError: unknown character, non-rectangular grid, not exactly one start, no goal, or no
            goal reachable from the start; cells are named by their line and column in the file.
    """
    text = read_layout_text(path)
    # the lake and the cliff: a state a cell, 4 moves, up to 3 outcomes where moves slip
    cells = max_layout_cells(states_per_cell=1, n_actions=4, n_successors=3)
    rows = read_layout(path, allowed=allowed, max_cells=cells, text=text)
    starts, goals = find_cells(rows, "S"), find_cells(rows, "G")
    if len(starts) != 1:
        where = ", ".join(_where(text, r, c) for r, c in starts) or "none found"
        raise LayoutError(f"{path}: a {family} layout needs exactly one start 'S' ({where}).")
    if not goals:
        raise LayoutError(f"{path}: a {family} layout needs at least one goal 'G'.")
    passable = "".join(ch for ch in allowed if ch not in blocked)
    if not set(goals) & reachable(rows, starts[0], passable=passable):
        raise LayoutError(
            f"{path}: no goal 'G' can be reached from the start at "
            f"{_where(text, *starts[0])} without crossing {blocked_name}."
        )
    return rows


def _where(text: str, row: int, col: int) -> str:
    """``line L column C`` of grid cell ``(row, col)`` in the file (comments and blank lines
    skipped), so that these errors point into the file as :func:`read_layout`'s do."""
    grid_lines = [
        n
        for n, line in enumerate(text.splitlines(), start=1)
        if line.rstrip() and not line.lstrip().startswith("#")
    ]
    return f"line {grid_lines[row]} column {col + 1}"
