"""The exact model of a large FrozenLake layout, built from the map in a few tensor operations.

Gymnasium's ``FrozenLakeEnv`` writes its model ``P`` as a dict of Python lists, about 1.3 kB and
16 us a state: a 1000x1000 lake (10^6 states) takes 16 s and 1.3 GiB before any tensor exists.
:func:`lake_model` computes the same successor lists directly: each move's next cell, clamped at
the edges; holes and the goal end the episode and hold it (one outcome, probability 1); a
slippery move goes to the intended side with ``success_rate`` and to either perpendicular one
with the rest shared; the goal pays its reward on arrival.

It is used for layouts above the size whose models were always built from ``P``
(:data:`~erpo_torchrl.tabular.model._DENSE_ORDER_MAX_STATES` states: below it every seeded run
stays what it was), and only once a small map with every kind of cell, slippery and not, gave
exactly the model of the installed gymnasium's own ``P`` (a gymnasium whose lake differs is
then read through ``P``, as before).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

from erpo_torchrl.memory_budget import check_model_size
from erpo_torchrl.tabular import TabularModel
from erpo_torchrl.tabular.model import _DENSE_ORDER_MAX_STATES

__all__ = ["lake_model"]

# the moves of FrozenLake's actions 0..3 (left, down, right, up) as (row, column) steps
_MOVES = ((0, -1), (1, 0), (0, 1), (-1, 0))
# a map with a start, a goal, holes at an edge, in a corner and inside, the goal by a hole
_CHECK_MAP = ["SFFHFFF", "FHFFFHF", "FFFFHFG", "HFFFFFH", "FFHFFFF", "FFFFFHF"]


def lake_model(desc: list[str], *, slippery: bool, gamma: float, max_steps: int | None,
               success_rate: float = 1.0 / 3.0) -> TabularModel | None:
    """The model of gymnasium's ``FrozenLakeEnv(desc=desc, is_slippery=slippery)`` (its
    default rewards: 1 at the goal), or ``None`` where it is to be read from ``P``: a map of at
    most :data:`~erpo_torchrl.tabular.model._DENSE_ORDER_MAX_STATES` states, or an installed
    gymnasium whose lake this does not reproduce.

    Raises:
        ModelTooLarge: the model would exceed the memory budget.

    Examples:
        >>> desc = ["S" + "F" * 59] + ["F" * 60] * 58 + ["F" * 59 + "G"]
        >>> model = lake_model(desc, slippery=False, gamma=0.99, max_steps=500)
        >>> model.n_states, model.n_successors, model.next_states[0].tolist()
        (3600, 1, [[0], [60], [1], [0]])
    """
    if len(desc) * len(desc[0]) <= _DENSE_ORDER_MAX_STATES or not _agrees_with_gymnasium():
        return None
    return _build(desc, slippery=slippery, gamma=gamma, max_steps=max_steps,
                  success_rate=success_rate)


@lru_cache(maxsize=1)
def _agrees_with_gymnasium() -> bool:
    """Whether :func:`_build` gives the model of the installed gymnasium's own ``P`` on
    :data:`_CHECK_MAP`, slippery and not (once a process)."""
    for slippery in (False, True):
        env = FrozenLakeEnv(desc=_CHECK_MAP, is_slippery=slippery)
        expected = TabularModel.from_toy_text(env, gamma=0.99, max_steps=100)
        built = _build(_CHECK_MAP, slippery=slippery, gamma=0.99, max_steps=100)
        if not all(torch.equal(getattr(expected, name), getattr(built, name)) for name in (
                "next_states", "next_probs", "next_rewards", "next_terminated", "start")):
            return False
    return True


def _build(desc: list[str], *, slippery: bool, gamma: float, max_steps: int | None,
           success_rate: float = 1.0 / 3.0) -> TabularModel:
    cells = torch.from_numpy(np.frombuffer("".join(desc).encode(), dtype=np.uint8).copy())
    n_rows, n_cols = len(desc), len(desc[0])
    S, A = n_rows * n_cols, len(_MOVES)
    check_model_size(S, A, 3 if slippery else 1, what=f"a {n_rows}x{n_cols} lake")
    state = torch.arange(S)
    row, col = state // n_cols, state % n_cols
    # the cell each move leads to, clamped at the edges: [S, 4]
    moved = torch.stack([(row + dr).clamp(0, n_rows - 1) * n_cols + (col + dc).clamp(0, n_cols - 1)
                         for dr, dc in _MOVES], -1)
    if slippery:  # the outcomes of action a: sideways (a - 1), as meant (a), sideways (a + 1)
        fail = (1.0 - success_rate) / 2.0
        sides = torch.tensor([[(a - 1) % A, a, (a + 1) % A] for a in range(A)])
        outcomes = moved[:, sides]  # [S, 4, 3]
        probs = torch.tensor([fail, success_rate, fail], dtype=torch.float64).expand(S, A, 3)
    else:
        outcomes = moved.unsqueeze(-1)
        probs = torch.ones(S, A, 1, dtype=torch.float64)
    ends_here = (cells == ord("G")) | (cells == ord("H"))
    # a hole or the goal holds the episode where it ended: one outcome, itself
    first = torch.zeros_like(probs)
    first[..., 0] = 1.0
    outcomes = torch.where(ends_here[:, None, None], state[:, None, None], outcomes)
    probs = torch.where(ends_here[:, None, None], first, probs)
    # a next state listed twice is one successor, its probabilities added in the order listed
    # (as P is read); each pair's successors then in the order of their next states
    M = outcomes.shape[-1]
    same = outcomes.unsqueeze(-1) == outcomes.unsqueeze(-2)  # [S, A, M, M]
    earlier = torch.ones(M, M, dtype=torch.bool).tril(-1)
    merged = torch.zeros_like(probs)
    for m in range(M):  # the sum over the listed outcomes, in their order
        merged = merged + torch.where(same[..., m], probs[..., m:m + 1], 0.0)
    keep = ~(same & earlier).any(-1) & (probs > 0)
    # merged outcomes first, by next state; the dropped ones after them as padding
    key = torch.where(keep, outcomes, S + outcomes)
    order = key.argsort(dim=-1, stable=True)
    next_states = torch.where(keep, outcomes, 0).gather(-1, order)
    next_probs = torch.where(keep, merged, 0.0).gather(-1, order)
    width = max(int(keep.sum(-1).max()), 1)
    next_states, next_probs = next_states[..., :width], next_probs[..., :width]
    real = next_probs > 0
    arrive = cells[next_states]
    ends = real & ((arrive == ord("G")) | (arrive == ord("H"))) | (real & ends_here[:, None, None])
    rewards = torch.where(real & (arrive == ord("G")) & ~ends_here[:, None, None], 1.0, 0.0)
    next_states = torch.where(real, next_states, 0)
    # normalised twice, as gymnasium's env and then from_toy_text do: the same floats
    start = (cells == ord("S")).double()
    start = start / start.sum()
    return TabularModel.from_successors(next_states, next_probs, rewards.double(), ends,
                                        start / start.sum(), float(gamma), max_steps)
