"""Pictures of the levels: each layout drawn as a PNG, with the base policy's path and an optimal one.

``erpo envs --draw DIR`` writes one picture per level (``DIR/<family>-L<k>.png``). Grid families
(FrozenLake, CliffWalking and the minigrid ones) show the most likely path of the base policy
(optimal on level 0) in red and of an optimal policy of the level in green, traced on the level's
exact model from its start; a red cross marks where the base policy's path ends without reaching
a goal (a hole, or a loop: a fall back to the start, a wall it keeps running into). Taxi, whose
start is random, shows its walls and stations only, and the slippery FrozenLake its lake only.

How a family is drawn is its declaration's :class:`~erpo_torchrl.families.Picture`: one of the
scenes here (``"cells"`` with its colours, ``"taxi"``, ``"minigrid"``) or a function of its own.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from erpo_torchrl.envs.registry import base_policy, get_level, tabular_model  # noqa: E402
from erpo_torchrl.families import Picture, declared_families, family_declaration  # noqa: E402
from erpo_torchrl.tabular import TabularModel, value_iteration  # noqa: E402

__all__ = ["draw_level", "draw_levels", "most_likely_path", "save_picture"]


class _CellColours(Mapping):
    """The colours of the layout characters of each family drawn as cells (its declared
    picture's), in declaration order."""

    def _table(self) -> dict[str, Mapping[str, str]]:
        return {f.name: f.picture.colours for f in declared_families(import_families=False)
                if f.picture is not None and f.picture.scene == "cells"}

    def __getitem__(self, family: str) -> Mapping[str, str]:
        return self._table()[family]

    def __iter__(self) -> Iterator[str]:
        return iter(self._table())

    def __len__(self) -> int:
        return len(self._table())


_CELL_COLOURS = _CellColours()
_BASE_COLOUR, _OPTIMAL_COLOUR = "#d62728", "#2ca02c"


def most_likely_path(model: TabularModel, policy: torch.Tensor, max_steps: int) -> tuple[list[int], bool]:
    """The states visited from the most likely start when every step takes the policy's most
    probable action and lands on its most likely next state.

    The trace stops at a terminal transition, at the first state seen twice (a loop), or after
    ``max_steps`` steps.

    Returns:
        The visited states (the start first; the last is the terminal state reached, if any) and
        whether the path ended on a goal: a terminal transition paying the most that any
        terminal transition pays.
    """
    # a goal is an end paying the best reward any terminal transition pays (holes and lava end
    # episodes too, with less)
    goal_reward = model.next_rewards[model.next_terminated].max()
    state = int(model.start.argmax())
    path, seen = [state], {state}
    for _ in range(max_steps):
        action = int(policy[state].argmax())
        k = model.most_likely_successor(state, action)
        next_state = int(model.next_states[state, action, k])
        if bool(model.next_terminated[state, action, k]):
            path.append(next_state)
            return path, bool(model.next_rewards[state, action, k] >= goal_reward)
        if next_state in seen:
            return path, False
        path.append(next_state)
        seen.add(next_state)
        state = next_state
    return path, False


def _desc_scene(env, family: str) -> Callable[[plt.Axes], Callable[[int], tuple[float, float]]]:
    """``env``'s ``desc`` drawn in the colours of ``family``'s cells."""
    return _cells_scene(env, _CELL_COLOURS[family])


def _cells_scene(env, colours: Mapping[str, str]
                 ) -> Callable[[plt.Axes], Callable[[int], tuple[float, float]]]:
    desc = [[c.decode() for c in row] for row in env.desc]

    def draw(ax: plt.Axes):
        n_rows, n_cols = len(desc), len(desc[0])
        image = np.array([[matplotlib.colors.to_rgb(colours[c]) for c in row] for row in desc])
        ax.imshow(image, extent=(-0.5, n_cols - 0.5, n_rows - 0.5, -0.5))
        for r, row in enumerate(desc):
            for c, char in enumerate(row):
                if char in "SG":
                    ax.text(c, r, char, ha="center", va="center", fontsize=11, weight="bold")
        _grid_lines(ax, n_rows, n_cols)
        return lambda state: divmod(state, n_cols)

    return draw


def _taxi_scene(env) -> Callable[[plt.Axes], None]:
    from erpo_torchrl.envs.taxi import EAST, SOUTH, STATIONS

    layout = env.layout
    station_colours = {"R": "#d62728", "G": "#2ca02c", "Y": "#e6c229", "B": "#1f77b4"}

    def draw(ax: plt.Axes):
        n_rows, n_cols = layout.n_rows, layout.n_cols
        ax.imshow(np.ones((n_rows, n_cols, 3)) * 0.95, extent=(-0.5, n_cols - 0.5, n_rows - 0.5, -0.5))
        for letter, (r, c) in zip(STATIONS, layout.stations):
            ax.add_patch(plt.Rectangle((c - 0.5, r - 0.5), 1, 1, color=station_colours[letter], alpha=0.5))
            ax.text(c, r, letter, ha="center", va="center", fontsize=12, weight="bold")
        _grid_lines(ax, n_rows, n_cols)
        for r in range(n_rows):
            for c in range(n_cols):
                # each interior wall once: seen from the cell west of it or north of it
                if c + 1 < n_cols and not layout.can_move(r, c, EAST):
                    ax.plot([c + 0.5, c + 0.5], [r - 0.5, r + 0.5], color="black", linewidth=4)
                if r + 1 < n_rows and not layout.can_move(r, c, SOUTH):
                    ax.plot([c - 0.5, c + 0.5], [r + 0.5, r + 0.5], color="black", linewidth=4)
        return None

    return draw


def _minigrid_scene(env):
    layout = env.layout
    colours = {"W": "#5a5a5a", ".": "#f4f4f4", "L": "#e8692c", "G": "#3cb043"}
    arrows = {0: (0.35, 0.0), 1: (0.0, 0.35), 2: (-0.35, 0.0), 3: (0.0, -0.35)}

    def draw(ax: plt.Axes):
        image = np.array(
            [
                [matplotlib.colors.to_rgb(colours[layout.cell(x, y)]) for x in range(layout.width)]
                for y in range(layout.height)
            ]
        )
        ax.imshow(image, extent=(-0.5, layout.width - 0.5, layout.height - 0.5, -0.5))
        _grid_lines(ax, layout.height, layout.width)
        (x, y), (dx, dy) = layout.start, arrows[layout.start_dir]
        ax.arrow(x - dx, y - dy, 2 * dx, 2 * dy, width=0.06, color="black",
                 length_includes_head=True)

        def position(state: int) -> tuple[int, int]:
            x, y, _ = env.decode(state)
            return y, x

        return position

    return draw


def _grid_lines(ax: plt.Axes, n_rows: int, n_cols: int) -> None:
    for r in range(n_rows + 1):
        ax.plot([-0.5, n_cols - 0.5], [r - 0.5, r - 0.5], color="#999999", linewidth=0.5)
    for c in range(n_cols + 1):
        ax.plot([c - 0.5, c - 0.5], [-0.5, n_rows - 0.5], color="#999999", linewidth=0.5)


# each scene a Picture may name, as a function of the unwrapped env and the picture
_SCENES: dict[str, Callable] = {
    "cells": lambda env, picture: _cells_scene(env, picture.colours),
    "taxi": lambda env, picture: _taxi_scene(env),
    "minigrid": lambda env, picture: _minigrid_scene(env),
}


def _scene(env_id: str):
    spec = get_level(env_id)
    env = spec.make().unwrapped
    picture = family_declaration(spec.family).picture or _generic_picture(env)
    if picture is None:
        raise ValueError(f"no picture is defined for the family {spec.family!r} of {env_id}.")
    if callable(picture.scene):
        return picture.scene(env)
    return _SCENES[picture.scene](env, picture)


def _generic_picture(env) -> Picture | None:
    """The picture of a family that declares none: a minigrid env's cells, else none."""
    from erpo_torchrl.envs.minigrid_grid import TabularMiniGrid

    return Picture(scene="minigrid") if isinstance(env, TabularMiniGrid) else None


def draw_level(env_id: str, path: str | Path) -> Path:
    """Draws one level as a PNG at ``path`` (folders created) and returns the path.

    Examples:
        >>> import tempfile, erpo_torchrl
        >>> from erpo_torchrl.envs.pictures import draw_level
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     draw_level("erpo/FrozenLake-L1-v0", f"{tmp}/L1.png").stat().st_size > 0
        True
    """
    spec = get_level(env_id)
    model = tabular_model(env_id)
    fig, ax = plt.subplots(figsize=(6, 6))
    position = _scene(env_id)(ax)
    title = f"{spec.family}  L{spec.level}" if spec.level >= 0 else f"{spec.family}  {env_id}"
    # a most likely path says little where moves slip (it shows the agent pushing a wall)
    deterministic = bool((model.next_probs.amax(-1) == 1).all())
    if position is not None and deterministic:
        traced = (
            ("optimal", value_iteration(model).policy, _OPTIMAL_COLOUR, "-", 0.12),
            ("base policy", base_policy(env_id), _BASE_COLOUR, "--", -0.12),
        )
        for label, policy, colour, style, offset in traced:
            states, reached = most_likely_path(model, policy, spec.max_steps)
            rows, cols = zip(*(position(s) for s in states))
            ax.plot(np.array(cols) + offset, np.array(rows) + offset, style, color=colour,
                    linewidth=2.5, label=label)
            if not reached:
                ax.plot(cols[-1] + offset, rows[-1] + offset, "x", color=colour, markersize=14,
                        markeredgewidth=3)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    return save_picture(fig, ax, title, path)


def save_picture(fig: plt.Figure, ax: plt.Axes, title: str, path: str | Path) -> Path:
    """Titles a level's picture, hides its ticks and writes it as a PNG at ``path`` (folders
    created); the figure is closed, whatever happens. Returns the path."""
    try:
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=80, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def draw_levels(env_ids: list[str], folder: str | Path) -> list[Path]:
    """Draws every level of ``env_ids`` into ``folder`` as ``<family>-L<k>.png``."""
    paths = []
    for env_id in env_ids:
        spec = get_level(env_id)
        name = f"{spec.family}-L{spec.level}.png" if spec.level >= 0 else f"{env_id.split('/')[-1]}.png"
        paths.append(draw_level(env_id, Path(folder) / name))
    return paths
