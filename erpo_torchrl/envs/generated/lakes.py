"""Random lakes: FrozenLake maps with random holes, and a change that makes a detour.

:func:`lake_instance` draws the lake of :class:`LakeParams` (cached) and checks it: the shortest
path from the start to the goal grows by exactly the detour, and the base policy returns less
than ``V*`` on the changed lake whichever way its ties are broken; :func:`make_random_lake` is
the entry point of the ``erpo/RandomLake-*`` ids (:mod:`erpo_torchrl.envs.generated`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

from erpo_torchrl.envs.generated.ids import (
    LAKE_GAMMA,
    MAX_ATTEMPTS,
    LakeParams,
    _lake_name,
    _rng,
    lake_max_steps,
)
from erpo_torchrl.envs.generated.tables import _returns, _Table


@dataclass(frozen=True)
class LakeInstance:
    """A drawn random lake.

    Attributes:
        base, changed: the maps (rows of ``S F H G``) before and after the change.
        old_length, new_length: steps of the shortest path from the start to the goal on each.
        optimal_return: exact ``V*`` of the changed lake; base_return: the base policy's exact
            return there (value iteration on ``base``, ties to the lowest action).
        base_return_bound: the most any policy optimal on ``base`` returns on the changed lake
            (value iteration over the actions tied for best on ``base``): the check holds
            whichever way a tie is broken (a slippery lake has exact ties, broken by rounding,
            which may differ between this computation and a dense model's).
        attempts: draws made until one passed the checks.
    """

    base: tuple
    changed: tuple
    old_length: int
    new_length: int
    optimal_return: float
    base_return: float
    base_return_bound: float
    attempts: int


def make_random_lake(*, size, kind, detour, holes, slip, seed, base=False, **kwargs):
    """The gymnasium ``FrozenLakeEnv`` of a random lake (the entry point of its ids); ``slip``
    is ``1 - success_rate`` of gymnasium's slippery lake."""
    lake = lake_instance(LakeParams(size, kind, detour, holes, slip, seed))
    return _lake_env(list(lake.base if base else lake.changed), slip, **kwargs)


def _lake_env(desc: list[str], slip: float, **kwargs) -> FrozenLakeEnv:
    """The ``FrozenLakeEnv`` of the map ``desc``: slippery (``success_rate = 1 - slip``) when
    ``slip > 0``, deterministic otherwise."""
    if slip > 0:
        return FrozenLakeEnv(desc=desc, is_slippery=True, success_rate=1.0 - slip, **kwargs)
    return FrozenLakeEnv(desc=desc, is_slippery=False, **kwargs)


@lru_cache(maxsize=None)
def lake_instance(params: LakeParams) -> LakeInstance:
    """Draws the random lake of ``params`` (cached): the first draw that passes the checks.

    Raises:
        ValueError: a detour this size and kind cannot hold (the message says the most), or no
            draw passing the checks in ``MAX_ATTEMPTS`` tries.
    """
    p = params.check()
    target = p.detour + p.detour % 2
    _lake_limits(p, target)
    why = ""
    for attempt in range(MAX_ATTEMPTS["RandomLake"]):
        rng = _rng("RandomLake", _lake_name(p), attempt)
        drawn = _draw_lake(rng, p, target)
        if drawn is None:
            why = "the change could not make the detour on the random holes drawn"
            continue
        base, changed, old, new = drawn
        base_table, changed_table = _lake_table(base, p), _lake_table(changed, p)
        optimal, base_return = _returns(base_table, changed_table)
        bound = _tied_bound(base_table, changed_table)
        if not bound < optimal - 1e-9 * max(1.0, abs(optimal)):
            why = (f"the base policy's return (up to {bound}) is not below V* {optimal} on the "
                   "changed lake")
            continue
        return LakeInstance(tuple(base), tuple(changed), old, new, optimal, base_return, bound,
                            attempt + 1)
    raise ValueError(f"no random lake {_lake_name(p)} in {MAX_ATTEMPTS['RandomLake']} draws: "
                     f"{why}.")


def _lake_limits(p: LakeParams, target: int) -> None:
    n = p.size
    if n == 4:
        raise ValueError(
            "a 4x4 lake holds no detour: with the start and the goal in opposite corners, every "
            "path between them is 6 steps long whatever the holes (all 16,384 maps of holes); "
            "take a size of 5 or more.")
    if p.kind == "wall":
        most = 2 * (n - 1)
    elif p.kind == "serpentine":
        most = 2 * (n - 1) * ((n - 1) // 4)
    else:
        return
    if target > most:
        raise ValueError(
            f"a {p.kind} change on a {n}x{n} lake makes a detour of at most {most} steps"
            + f", not {p.detour}: take a larger lake, or the kind 'holes'.")


def _lake_table(desc: list[str], p: LakeParams) -> _Table:
    return _Table.of_env(_lake_env(desc, p.slip), gamma=LAKE_GAMMA,
                         max_steps=lake_max_steps(p.size))


def _tied_bound(base: _Table, changed: _Table) -> float:
    """The most a policy optimal on ``base`` can return on ``changed``: value iteration on
    ``changed`` over the actions within rounding of the best on ``base``."""
    q = base.optimal()[1]
    best = q.max(1, keepdims=True)
    allowed = q >= best - 1e-12 * np.maximum(1.0, np.abs(best))
    return float(changed.start @ changed.optimal(allowed)[0])


def _draw_lake(rng, p: LakeParams, target: int):
    """One draw: ``(base rows, changed rows, old length, new length)``, or ``None`` when the
    change does not reach the target exactly. The start is at (0, 0) and the goal at
    (n-1, n-1) while drawing; a random symmetry of the square then moves them to any pair of
    opposite corners."""
    n = p.size
    start, goal = (0, 0), (n - 1, n - 1)
    keep = set(_staircase(rng, start, goal))  # a shortest path of the base lake
    barriers: list[tuple[int, int]] = []  # (row, gap column)
    if p.kind == "wall":
        w = target // 2
        r1 = int(rng.integers(1, n - 3))
        r2 = int(rng.integers(r1 + 2, n - 1))
        g1 = int(rng.integers(w, n))
        barriers = [(r1, g1), (r2, g1 - w)]
    elif p.kind == "serpentine":
        k_most = (n - 1) // 4
        turns = max(1, min(k_most, target // 4, max(2, round(target / 6))))
        while turns * (n - 1) < target // 2:  # each turn is at most n - 1 wide
            turns += 1
        widths = [target // 2 // turns + (i < target // 2 % turns) for i in range(turns)]
        r0 = int(rng.integers(1, n - 4 * turns + 1))
        right = int(rng.integers(max(widths), n))
        for i, w in enumerate(widths):
            barriers += [(r0 + 4 * i, right), (r0 + 4 * i + 2, right - w)]
    if barriers:
        keep |= set(_through_gaps(rng, start, goal, barriers))
    free = rng.random((n, n)) >= p.holes
    for cell in keep:
        free[cell] = True
    base = free.copy()
    old = _bfs(base, start)[0][goal]
    if old != 2 * (n - 1):
        raise AssertionError("the kept staircase is a shortest path")
    changed = base.copy()
    for row, gap in barriers:
        changed[row, :] = False
        changed[row, gap] = base[row, gap]
    if p.kind == "holes" and not _cut_with_holes(rng, changed, start, goal, old + target):
        return None
    new = _bfs(changed, start)[0].get(goal)
    if new != old + target:
        return None
    turn = int(rng.integers(8))
    return (_rows(base, start, goal, turn), _rows(changed, start, goal, turn), old, new)


def _staircase(rng, a, b) -> list[tuple[int, int]]:
    """The cells of a random shortest path from cell ``a`` to cell ``b`` (both included)."""
    (r, c), (r2, c2) = a, b
    moves = [(1 if r2 > r else -1, 0)] * abs(r2 - r) + [(0, 1 if c2 > c else -1)] * abs(c2 - c)
    order = rng.permutation(len(moves))
    cells = [(r, c)]
    for i in order:
        r, c = r + moves[i][0], c + moves[i][1]
        cells.append((r, c))
    return cells


def _through_gaps(rng, start, goal, barriers) -> list[tuple[int, int]]:
    """A shortest path from ``start`` to ``goal`` through the barriers' gaps in order: random
    staircases between the cells just above and below each gap."""
    cells = []
    here = start
    for row, gap in barriers:
        cells += _staircase(rng, here, (row - 1, gap)) + [(row, gap)]
        here = (row + 1, gap)
    return cells + _staircase(rng, here, goal)


def _bfs(free, source):
    """Shortest-path lengths and numbers of shortest paths from ``source`` over the free cells
    (dicts by cell)."""
    n = free.shape[0]
    grid = free.tolist()
    dist = {source: 0}
    count = {source: 1.0}
    queue = deque([source])
    while queue:
        cell = queue.popleft()
        r, c = cell
        d = dist[cell] + 1
        for nxt in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nxt[0] < n and 0 <= nxt[1] < n and grid[nxt[0]][nxt[1]]:
                seen = dist.get(nxt)
                if seen is None:
                    dist[nxt] = d
                    count[nxt] = count[cell]
                    queue.append(nxt)
                elif seen == d:
                    count[nxt] += count[cell]
    return dist, count


def _cut_with_holes(rng, free, start, goal, length) -> bool:
    """Adds holes to ``free`` (in place), one at a time on the current shortest paths (a cell
    drawn with probability growing with the share of shortest paths through it), each kept only
    if the goal stays reachable in at most ``length`` steps, until the shortest path is
    ``length`` long. Returns whether it got there."""
    tried: set = set()
    while True:
        from_start, paths_start = _bfs(free, start)
        current = from_start.get(goal)
        if current == length:
            return True
        from_goal, paths_goal = _bfs(free, goal)
        total = paths_start[goal]
        cells = [cell for cell, d in from_start.items()
                 if cell not in (start, goal) and cell not in tried
                 and d + from_goal.get(cell, -10 * length) == current]
        if not cells:
            return False
        share = np.array([paths_start[cell] * paths_goal[cell] / total for cell in cells])
        weight = share**2
        cell = cells[int(rng.choice(len(cells), p=weight / weight.sum()))]
        tried.add(cell)
        free[cell] = False
        reached = _bfs(free, start)[0].get(goal)
        if reached is None or reached > length:
            free[cell] = True


def _rows(free, start, goal, turn: int) -> list[str]:
    grid = np.where(free, "F", "H").astype("<U1")
    grid[start], grid[goal] = "S", "G"
    grid = np.rot90(grid, turn % 4)
    if turn >= 4:
        grid = grid.T
    return ["".join(row) for row in grid]
