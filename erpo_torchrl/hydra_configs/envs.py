"""Hydra nodes of the environments: a level of a family (``env: erpo_<family>``), or any
gymnasium id with discrete spaces (``env: erpo_gym``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from hydra.utils import to_absolute_path
from omegaconf import MISSING
from torchrl.trainers.algorithms.configs.envs import EnvConfig

from erpo_torchrl.builders import BACKENDS, EnvMaker
from erpo_torchrl.envs import (
    NoModelError,
    get_level,
    level_ids,
    register_gym_env,
    register_gym_variant,
    register_layout,
)
from erpo_torchrl.options import ERPOConfig, default_config

__all__ = [
    "env_config_name",
    "ERPOEnvConfig",
    "ERPOGymEnvConfig",
    "families",
    "family_defaults",
    "make_erpo_env",
    "make_erpo_gym_env",
]

_MODULE = __name__


def families() -> list[str]:
    """The registered environment families, in registration order."""
    return list(dict.fromkeys(get_level(i).family for i in level_ids() if get_level(i).level >= 0))


def env_config_name(family: str) -> str:
    """The name of a family's config in the ``env`` group: ``erpo_`` and the family in lower
    case (``FrozenLake`` -> ``erpo_frozenlake``, ``FrozenLakeSlippery`` ->
    ``erpo_frozenlakeslippery``)."""
    return f"erpo_{family.lower()}"


def family_defaults(env: EnvMaker) -> ERPOConfig:
    """The default hyperparameters of an env's family (``ERPOConfig()`` outside the families)."""
    family = env.family
    return default_config(family) if family is not None else ERPOConfig()


@dataclass
class ERPOEnvConfig(EnvConfig):
    """A level of an ERPO environment family (``env: erpo_<family>``).

    Instantiates to an :class:`~erpo_torchrl.builders.EnvMaker`: a picklable maker of the TorchRL
    env (what TorchRL collectors take as ``create_env_fn``), which also tells the trainer the
    level (its exact model, base policy and discount).

    Attributes:
        family: the family, e.g. ``"FrozenLake"`` (``erpo envs`` lists them).
        level: the level, 0 (the base level) to 3. Default: 1.
        layout: a layout file of the family (same format and size as
            ``envs/<family>/L0.txt``, or as ``base_layout``), used instead of the level's
            layout; ``level`` is then ignored. Default: ``None``.
        base_layout: with ``layout``, the old map (any size the family allows): the base
            policy is value iteration on it instead of on level 0. Default: ``None``.
        gamma: with ``base_layout``, the discount of the pair (``None``: the family's).
        max_steps: with ``base_layout``, the episode cap of the pair (``None``: the family's).
        backend: ``"tabular"`` (the batched env over the exact model) or ``"gym"``
            (``GymEnv``). Default: ``"tabular"``.
        num_envs: env copies stepped together; ``None`` is the family's default.
    """

    family: str = MISSING
    level: int = 1
    layout: str | None = None
    base_layout: str | None = None
    gamma: float | None = None
    max_steps: int | None = None
    backend: str = "tabular"
    num_envs: int | None = None
    _target_: str = f"{_MODULE}.make_erpo_env"

    def __post_init__(self) -> None:
        super().__post_init__()


def make_erpo_env(
    *,
    family: str,
    level: int = 1,
    layout: str | None = None,
    base_layout: str | None = None,
    gamma: float | None = None,
    max_steps: int | None = None,
    backend: str = "tabular",
    num_envs: int | None = None,
) -> EnvMaker:
    """The env maker of a family's level (the target of :class:`ERPOEnvConfig`).

    Raises:
        ValueError: an unknown family or level, or a bad backend, naming what is allowed.
        FileNotFoundError: a layout file that does not exist.
    """
    known = families()
    if family not in known:
        raise ValueError(f"unknown family {family!r}; the families are: {', '.join(known)}.")
    ids = {get_level(i).level: i for i in level_ids() if get_level(i).family == family}
    if base_layout is not None and layout is None:
        raise ValueError("base_layout (the old map) needs layout (the new one).")
    if layout is not None:
        env_id = register_layout(
            ids[0], to_absolute_path(str(layout)), gamma=gamma, max_steps=max_steps,
            base_layout=None if base_layout is None else to_absolute_path(str(base_layout)))
    elif level in ids and level >= 0:
        env_id = ids[level]
    else:
        allowed = sorted(k for k in ids if k >= 0)
        raise ValueError(f"{family} has levels {allowed}, got level={level!r}.")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    if num_envs is None:
        num_envs = default_config(family).num_envs
    return EnvMaker.for_level(env_id, backend=backend, num_envs=num_envs)


@dataclass
class ERPOGymEnvConfig(EnvConfig):
    """Any gymnasium env with discrete observation and action spaces, by id (``env: erpo_gym``).

    An id of a registered level (``erpo/<Family>-L<k>-v0``) keeps its model and base policy. An
    env that exposes its model (a toy-text ``P`` table) is registered as a level
    (:func:`~erpo_torchrl.envs.register_gym_env`, with ``kwargs``, ``max_steps`` and ``gamma``),
    so it is evaluated exactly. Either needs a base policy given to the model
    (``model.pi_star=FILE`` or ``uniform``). An env with no model is not evaluated exactly. An id
    of the form ``"module:Env-v0"`` imports ``module`` first (gymnasium's syntax), also in
    collector worker processes, so an env registered by a user's package works there too.

    Attributes:
        env_id: the gymnasium id, e.g. ``"FrozenLake-v1"`` or ``"my_pkg:MyEnv-v0"``.
        backend: ``"tabular"`` (the batched env over the exact model: an env with a model) or
            ``"gym"`` (``GymEnv``); ``None``: ``"tabular"`` where there is a model, else
            ``"gym"``. Default ``None``.
        num_envs: env copies stepped together; ``None`` is the family's default (or
            ``ERPOConfig``'s outside the families).
        kwargs: keyword arguments of ``gymnasium.make``, each added with a ``+``
            (``+env.kwargs.is_slippery=false``). Default: none.
        max_steps: the episode cap; ``None``: the id's own (an env with a model and no cap is
            refused).
        gamma: the discount of the returns; ``None``: 0.99 (a level has its family's).
    """

    env_id: str = MISSING
    backend: str | None = None
    num_envs: int | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)
    max_steps: int | None = None
    gamma: float | None = None
    _target_: str = f"{_MODULE}.make_erpo_gym_env"

    def __post_init__(self) -> None:
        super().__post_init__()


def _check_discrete_spaces(env_id: str) -> None:
    try:
        env = gym.make(env_id)
    except gym.error.Error as err:
        raise ValueError(f"cannot make the gymnasium env {env_id!r}: {err}") from err
    try:
        spaces = {"observation": env.observation_space, "action": env.action_space}
    finally:
        env.close()
    bad = {
        name: space for name, space in spaces.items() if not isinstance(space, gym.spaces.Discrete)
    }
    if bad:
        found = ", ".join(f"{name} space {space}" for name, space in bad.items())
        raise ValueError(
            f"the gymnasium env {env_id!r} has {found}: ERPO keeps one row of action "
            "probabilities per state, so its observation and action spaces must both be "
            "gymnasium.spaces.Discrete."
        )


def make_erpo_gym_env(
    *,
    env_id: str,
    backend: str | None = None,
    num_envs: int | None = None,
    kwargs: dict | None = None,
    max_steps: int | None = None,
    gamma: float | None = None,
) -> EnvMaker:
    """The env maker of a gymnasium id (the target of :class:`ERPOGymEnvConfig`).

    Raises:
        ValueError: an id gymnasium cannot make, spaces that are not ``Discrete`` (naming
            them), an env with a model but no cap, ``gamma`` for an env with no model, or the
            tabular backend for an env without a tabular model.

    Examples:
        >>> from erpo_torchrl.hydra_configs import make_erpo_gym_env
        >>> make_erpo_gym_env(env_id="FrozenLake-v1", num_envs=1).has_model
        True
        >>> try:
        ...     make_erpo_gym_env(env_id="CartPole-v1")
        ... except ValueError as err:
        ...     print(str(err)[:50])
        the gymnasium env 'CartPole-v1' has observation sp
    """
    own = {"kwargs": dict(kwargs) if kwargs else None, "max_steps": max_steps, "gamma": gamma}
    if env_id in level_ids() and all(v is None for v in own.values()):
        if num_envs is None:
            num_envs = default_config(get_level(env_id).family).num_envs
        return EnvMaker.for_level(env_id, backend=backend or "tabular", num_envs=num_envs)
    _check_discrete_spaces(env_id)
    if num_envs is None:
        num_envs = ERPOConfig().num_envs
    try:
        level_id = register_gym_env(
            env_id, kwargs=dict(kwargs or {}), max_steps=max_steps,
            gamma=0.99 if gamma is None else gamma,
        )
    except NoModelError:
        if gamma is not None:
            raise ValueError(
                f"env.gamma: the discount of an env with a model; {env_id!r} has none, so its "
                "discount is the loss's (loss.gamma)."
            ) from None
        variant = register_gym_variant(env_id, kwargs=dict(kwargs or {}), max_steps=max_steps)
        return EnvMaker.for_env(variant, backend=backend or "gym", num_envs=num_envs)
    return EnvMaker.for_level(level_id, backend=backend or "tabular", num_envs=num_envs)
