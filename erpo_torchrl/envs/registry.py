"""The registry of environment families and levels: gymnasium ids, exact models, base policies."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from typing import TYPE_CHECKING

import gymnasium as gym

if TYPE_CHECKING:  # the registry imports no torch: `erpo --help` reads the families
    import torch

    from erpo_torchrl.tabular import TabularModel

__all__ = [
    "LevelSpec",
    "base_policy",
    "get_level",
    "level_ids",
    "register_family",
    "register_layout",
    "register_level",
    "run_name",
    "tabular_model",
]


@dataclass(frozen=True)
class LevelSpec:
    """One level of an environment family.

    Attributes:
        env_id: the gymnasium id, e.g. ``"erpo/FrozenLake-L1-v0"``.
        family: the family name, e.g. ``"FrozenLake"`` or ``"FrozenLakeSlippery"``.
        level: 0 for the base environment, 1..3 for the changed ones, -1 for a user's layout.
        gamma: the family's discount factor (returns, fitness, value iteration).
        max_steps: the episode cap.
        base_id: id of level 0 of the same family, where the base policy is optimal.
        entry_point: builds the gymnasium env (before the ``TimeLimit`` that ``gym.make`` adds).
        kwargs: keyword arguments of ``entry_point`` for this level.
    """

    env_id: str
    family: str
    level: int
    gamma: float
    max_steps: int
    base_id: str
    entry_point: Callable[..., gym.Env]
    kwargs: dict

    def make(self, **overrides) -> gym.Env:
        """``gym.make`` of this level (with its ``TimeLimit``)."""
        return gym.make(self.env_id, **overrides)


_LEVELS: dict[str, LevelSpec] = {}


def register_level(spec: LevelSpec) -> None:
    """Adds a level to the registry and to gymnasium's (idempotent)."""
    _LEVELS[spec.env_id] = spec
    if spec.env_id not in gym.registry:
        gym.register(
            id=spec.env_id,
            entry_point=spec.entry_point,
            kwargs=dict(spec.kwargs),
            max_episode_steps=spec.max_steps,
        )


def register_family(
    family: str,
    entry_point: Callable[..., gym.Env],
    *,
    gamma: float,
    max_steps: int,
    levels: int = 4,
    **kwargs,
) -> None:
    """Registers levels ``erpo/<family>-L0-v0`` .. ``L<levels-1>``, built by
    ``entry_point(level=k, **kwargs)``, with level 0 as the base of every level."""
    for level in range(levels):
        register_level(
            LevelSpec(
                env_id=f"erpo/{family}-L{level}-v0",
                family=family,
                level=level,
                gamma=gamma,
                max_steps=max_steps,
                base_id=f"erpo/{family}-L0-v0",
                entry_point=entry_point,
                kwargs={"level": level, **kwargs},
            )
        )


def register_layout(env_id: str, layout: str | Path) -> str:
    """Registers a user's layout file as a new level of ``env_id``'s family and returns its id.

    The level keeps the family's dynamics, discount, cap and base level (so its base policy is
    the family's); only the layout is the user's. The layout is checked when the env is built.

    Raises:
        FileNotFoundError: if the file does not exist.
    """
    spec = get_level(env_id)
    path = Path(layout).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"no layout file {str(layout)!r}.")
    # one id per file, so that the cached model of an edited file is not reused: the content's hash
    digest = hashlib.sha1(path.read_bytes()).hexdigest()[:8]
    new_id = f"erpo/{spec.family}-{path.stem}-{digest}-v0"
    register_level(
        dataclasses.replace(
            spec, env_id=new_id, level=-1, kwargs={**spec.kwargs, "level": None, "layout": str(path)}
        )
    )
    return new_id


def level_ids() -> list[str]:
    """Every registered level id, in registration order."""
    return list(_LEVELS)


def get_level(env_id: str) -> LevelSpec:
    """The spec of a registered level.

    Raises:
        KeyError: naming the unknown id and listing the known ones.
    """
    try:
        return _LEVELS[env_id]
    except KeyError:
        raise KeyError(
            f"unknown environment id {env_id!r}; known ids: {', '.join(_LEVELS)}."
        ) from None


@lru_cache(maxsize=None)
def tabular_model(env_id: str) -> TabularModel:
    """The exact tabular model of a registered level (cached)."""
    from erpo_torchrl.tabular import TabularModel

    spec = get_level(env_id)
    return TabularModel.from_toy_text(spec.make(), gamma=spec.gamma, max_steps=spec.max_steps)


def base_policy(env_id: str) -> torch.Tensor:
    """The base policy ``pi_star`` of a level: the optimal policy of its family's level 0,
    computed exactly by value iteration (one-hot rows). Returns a new tensor each call."""
    return _base_policy(get_level(env_id).base_id).clone()


@lru_cache(maxsize=None)
def _base_policy(base_id: str) -> torch.Tensor:
    from erpo_torchrl.tabular import value_iteration

    return value_iteration(tabular_model(base_id)).policy.float()


def run_name(algo: str, env_id: str, seed: object) -> str:
    """The experiment name of a run: ``<algo>_<family>_L<level>_seed<seed>`` for a level (the
    layout file's stem instead of ``L<level>`` for a user's layout), else
    ``<algo>_<gymnasium id>_seed<seed>``; ``erpo train`` and the Hydra entry points use it.

    Examples:
        >>> from erpo_torchrl.envs import run_name
        >>> run_name("erpo", "erpo/Taxi-L2-v0", 0), run_name("dqn", "FrozenLake-v1", 1)
        ('erpo_Taxi_L2_seed0', 'dqn_FrozenLake-v1_seed1')
    """
    if env_id in _LEVELS:
        spec = _LEVELS[env_id]
        level = f"L{spec.level}" if spec.level >= 0 else Path(spec.kwargs["layout"]).stem
        return f"{algo}_{spec.family}_{level}_seed{seed}"
    return f"{algo}_{env_id.replace('/', '_').replace(':', '_')}_seed{seed}"
