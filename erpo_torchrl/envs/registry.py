"""The registry of environment families and levels: gymnasium ids, exact models, base policies."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sys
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
    "InexactModelError",
    "LevelSpec",
    "NoModelError",
    "base_policy",
    "get_level",
    "level_ids",
    "model_check",
    "register_family",
    "register_gym_env",
    "register_gym_variant",
    "register_layout",
    "register_level",
    "register_levels",
    "register_resolver",
    "set_base_policy",
    "tabular_model",
    "variant_source",
]


@dataclass(frozen=True)
class LevelSpec:
    """One level of an environment family.

    Attributes:
        env_id: the gymnasium id, e.g. ``"erpo/FrozenLake-L1-v0"``.
        family: the family name, e.g. ``"FrozenLake"`` or ``"FrozenLakeSlippery"``.
        level: 0 for the base environment, 1..3 for the changed ones, -1 for a user's layout,
            -2 for a user's gymnasium env (:func:`register_gym_env`), -3 for a generated instance
            (:mod:`erpo_torchrl.envs.generated`).
        gamma: the family's discount factor (returns, fitness, value iteration).
        max_steps: the episode cap.
        base_id: id of level 0 of the same family, where the base policy is optimal; ``None``
            for a user's gymnasium env, whose base policy the user gives.
        source: for a user's gymnasium env, ``(gymnasium id, make kwargs)`` it was registered
            from (so that a worker process can register it again).
        entry_point: builds the gymnasium env (before the ``TimeLimit`` that ``gym.make`` adds).
        kwargs: keyword arguments of ``entry_point`` for this level.
    """

    env_id: str
    family: str
    level: int
    gamma: float
    max_steps: int
    base_id: str | None
    entry_point: Callable[..., gym.Env]
    kwargs: dict
    source: tuple[str, tuple] | None = None

    def make(self, **overrides) -> gym.Env:
        """``gym.make`` of this level (with its ``TimeLimit``)."""
        return gym.make(self.env_id, **overrides)


_LEVELS: dict[str, LevelSpec] = {}


def register_level(spec: LevelSpec) -> None:
    """Adds a level to the registry and to gymnasium's (idempotent)."""
    _LEVELS[spec.env_id] = spec
    _register_in_gymnasium(spec)


def register_levels() -> list[str]:
    """Registers in gymnasium every level of this registry that gymnasium does not have
    (idempotent), and returns every level id. :mod:`erpo_torchrl.envs` calls it on import,
    after importing the family modules; call it again after emptying ``gymnasium.registry``."""
    for spec in _LEVELS.values():
        _register_in_gymnasium(spec)
    return list(_LEVELS)


def _register_in_gymnasium(spec: LevelSpec) -> None:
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


def register_layout(
    env_id: str, layout: str | Path, *, base_layout: str | Path | None = None,
    gamma: float | None = None, max_steps: int | None = None,
) -> str:
    """Registers a user's layout file as a new level of ``env_id``'s family and returns its id.

    The level keeps the family's dynamics, and its discount and cap unless ``gamma`` or
    ``max_steps`` is given (a large map needs a longer cap and a discount closer to 1); only
    the layout is the user's. Its base level, where the base policy is optimal, is the family's
    level 0, or with ``base_layout`` that layout (the user's old map: then any size the family
    allows, the same for both, with the same discount and cap). The layouts are checked when
    the env is built.

    Raises:
        FileNotFoundError: if a file does not exist.
        ValueError: a ``gamma`` outside ``(0, 1]`` or a ``max_steps`` below 1, named.

    Examples:
        >>> from importlib import resources
        >>> from erpo_torchrl.envs import get_level, register_layout
        >>> lake = resources.files("erpo_torchrl.layouts") / "frozenlake"
        >>> new = register_layout("erpo/FrozenLake-L0-v0", lake / "L2.txt",
        ...                       base_layout=lake / "L1.txt")
        >>> get_level(new).base_id.startswith("erpo/FrozenLake-L1-")
        True
    """
    spec = get_level(env_id)
    if gamma is not None or max_steps is not None:
        if gamma is not None and not (isinstance(gamma, (int, float)) and 0 < gamma <= 1):
            raise ValueError(f"gamma must be in (0, 1], got {gamma!r}.")
        if max_steps is not None and (isinstance(max_steps, bool)
                                      or not isinstance(max_steps, int) or max_steps < 1):
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}.")
        if base_layout is None:
            raise ValueError("a discount or cap of its own (gamma, max_steps) needs the old map "
                             "too (base_layout): the family's level 0 has the family's.")
        spec = dataclasses.replace(spec, gamma=spec.gamma if gamma is None else float(gamma),
                                   max_steps=spec.max_steps if max_steps is None else max_steps)
    # a discount or cap of its own is in the ids: one model per setting
    suffix = "" if gamma is None and max_steps is None else f"-g{spec.gamma:g}-t{spec.max_steps}"
    base_id = spec.base_id
    if base_layout is not None:
        base_id = _register_layout_level(spec, base_layout, base_id=None, suffix=suffix)
    return _register_layout_level(spec, layout, base_id=base_id, suffix=suffix)


def _register_layout_level(spec: LevelSpec, layout: str | Path, *, base_id: str | None,
                           suffix: str = "") -> str:
    """A level of ``spec``'s family on ``layout``, whose base level is ``base_id`` (``None``:
    itself, a base layout); ``suffix`` ends the id's name (its own discount and cap)."""
    path = Path(layout).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"no layout file {str(layout)!r}.")
    # one id per file, so that the cached model of an edited file is not reused: the content's hash
    digest = hashlib.sha1(path.read_bytes()).hexdigest()[:8]
    new_id = (f"erpo/{spec.family}-{path.stem}-{digest}{suffix}"
              f"{'-base' if base_id is None else ''}-v0")
    register_level(
        dataclasses.replace(
            spec, env_id=new_id, level=-1, base_id=base_id or new_id,
            kwargs={**spec.kwargs, "level": None, "layout": str(path)},
        )
    )
    return new_id


# functions that register the ids they make when first asked for one (ids that carry their
# parameters: erpo_torchrl.envs.generated); each returns whether the id was one of theirs
_RESOLVERS: list[Callable[[str], bool]] = []


def register_resolver(resolver: Callable[[str], bool]) -> None:
    """Adds ``resolver``, called with an id that is not registered: it registers the id and
    returns ``True`` if the id is one it makes, else returns ``False``; it may raise
    ``KeyError`` naming what is wrong with an id of its own. :func:`get_level` and ``env_id in
    level_ids()`` call it, so such ids work in any process, a spawned worker's too."""
    if resolver not in _RESOLVERS:
        _RESOLVERS.append(resolver)


def _resolved(env_id: object) -> bool:
    """Whether a resolver registered ``env_id`` (raises its ``KeyError``)."""
    return isinstance(env_id, str) and any(resolve(env_id) for resolve in _RESOLVERS) and (
        env_id in _LEVELS)


class _LevelIds(list):
    """The registered ids; ``env_id in`` it registers an id a resolver makes."""

    def __contains__(self, env_id: object) -> bool:
        if list.__contains__(self, env_id):
            return True
        try:
            return _resolved(env_id)
        except KeyError:
            return False


def level_ids() -> list[str]:
    """Every registered level id, in registration order (``in`` also finds an id that a
    resolver makes, see :func:`register_resolver`)."""
    return _LevelIds(_LEVELS)


def get_level(env_id: str) -> LevelSpec:
    """The spec of a registered level.

    Raises:
        KeyError: naming the unknown id, the closest known ones, and listing them all.
    """
    if env_id not in _LEVELS and _resolved(env_id):
        return _LEVELS[env_id]
    try:
        return _LEVELS[env_id]
    except KeyError:
        import difflib

        known = [i for i in _LEVELS if not i.startswith("erpo-user/")]
        close = difflib.get_close_matches(str(env_id), known, n=3, cutoff=0.6)
        raise KeyError(
            f"unknown environment id {env_id!r}"
            + (f"; did you mean {' or '.join(close)}?" if close else "")
            + f" Known ids: {', '.join(known)}."
        ) from None


# entry point -> a function of a level's spec giving its model without the gymnasium env's P,
# or None to read P (register_model_builder)
_MODEL_BUILDERS: dict[Callable, Callable[[LevelSpec], TabularModel | None]] = {}


def register_model_builder(entry_point: Callable,
                           builder: Callable[[LevelSpec], TabularModel | None]) -> None:
    """Has :func:`tabular_model` build the levels of ``entry_point`` with ``builder(spec)``
    (a family whose large maps would take too long or too much memory through ``P``); where it
    returns ``None``, the model is read from the env's ``P``."""
    _MODEL_BUILDERS[entry_point] = builder


@lru_cache(maxsize=None)
def tabular_model(env_id: str) -> TabularModel:
    """The exact tabular model of a registered level (cached): its family's builder's
    (:func:`register_model_builder`), or its gymnasium env's ``P``."""
    from erpo_torchrl.tabular import TabularModel

    spec = get_level(env_id)
    builder = _MODEL_BUILDERS.get(spec.entry_point)
    model = builder(spec) if builder is not None else None
    if model is None:
        model = TabularModel.from_toy_text(spec.make(), gamma=spec.gamma,
                                           max_steps=spec.max_steps)
    return model


def base_policy(env_id: str) -> torch.Tensor:
    """The base policy ``pi_star`` of a level: the optimal policy of its family's level 0,
    computed exactly by value iteration (one-hot rows). Returns a new tensor each call.

    Raises:
        ValueError: for a user's gymnasium env, which has no base level.
    """
    spec = get_level(env_id)
    if spec.base_id is None and env_id in _USER_BASE_POLICIES:
        return _USER_BASE_POLICIES[env_id].clone()
    if spec.base_id is None:
        raise ValueError(
            f"{spec.source[0] if spec.source else env_id} is a user's env: it has no base level "
            "to compute a base policy on; give the policy that was optimal before the change "
            "(--base-policy FILE: a [n_states, n_actions] table as .npy or a torch.save'd tensor), "
            "or 'uniform'."
        )
    return _base_policy(spec.base_id).clone()


# the base policies given to users' envs (set_base_policy), by registered id
_USER_BASE_POLICIES: dict[str, torch.Tensor] = {}


def set_base_policy(env_id: str, table: torch.Tensor) -> None:
    """Gives a user's env (registered with :func:`register_gym_env`) its base policy, the
    ``[n_states, n_actions]`` table that was optimal before the change: what
    :func:`base_policy` then returns for it, so that the tabular baselines run on it (the -b
    variants start from it) and every result reports its return.

    Raises:
        ValueError: a family's level (its base policy is its level 0's), or a table of
            another shape than the env's model.
    """
    spec = get_level(env_id)
    if spec.base_id is not None:
        raise ValueError(f"{env_id} is a family's level: its base policy is the optimum of its "
                         "level 0.")
    model = tabular_model(env_id)
    shape = (model.n_states, model.n_actions)
    if tuple(table.shape) != shape:
        raise ValueError(f"the base policy of {spec.source[0] if spec.source else env_id} must "
                         f"be a {list(shape)} table, got {list(table.shape)}.")
    _USER_BASE_POLICIES[env_id] = table.detach().float().clone()


@lru_cache(maxsize=None)
def _base_policy(base_id: str) -> torch.Tensor:
    from erpo_torchrl.tabular import value_iteration

    return value_iteration(tabular_model(base_id)).policy.float()


class NoModelError(ValueError):
    """A gymnasium env that exposes no model (:func:`register_gym_env` cannot make it a level)."""


class InexactModelError(NoModelError):
    """A gymnasium env whose model (``P``) is not what its ``step()`` does: a sampled
    transition the model gives probability 0, or another reward or end flag
    (:mod:`~erpo_torchrl.envs.sampled_check`). ``reason`` names the first such step."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


# what was found of each user env's model: "passed ...", "skipped ..." or "failed: ..."
_MODEL_CHECKS: dict[str, str] = {}


def model_check(env_id: str) -> str | None:
    """What the model check of a user's env registered here found (:func:`register_gym_env`):
    ``"passed: ..."``, ``"skipped: ..."``, or for an env registered by
    :func:`register_gym_variant` after its model failed, ``"failed: <the step>"``; ``None`` for
    any other id."""
    return _MODEL_CHECKS.get(env_id)


def register_gym_env(
    gym_id: str, *, kwargs: dict | None = None, max_steps: int | None = None, gamma: float = 0.99,
    check_model: bool = True,
) -> str:
    """Registers a user's gymnasium env that exposes its model (a toy-text ``P`` table) as a
    level, and returns its id: the exact model, value iteration, exact evaluation and the
    batched tabular backend then work for it as for the families' levels.

    Args:
        gym_id: a registered gymnasium id, or ``"module:Id"`` (the module imported first).
        kwargs: keyword arguments of ``gym.make`` (e.g. ``{"is_slippery": False}``).
        max_steps: the episode cap; by default the id's own. An env with neither is refused.
        gamma: the discount of the returns (gymnasium envs state none). Default: 0.99.
        check_model: compare the model with transitions sampled from ``step()`` first
            (:func:`~erpo_torchrl.envs.sampled_check.model_mismatch`: 10,000 seeded steps, about
            0.15 s on Taxi; once per env and kwargs in a process); ``False`` trusts ``P`` as it
            is. Default: True.

    Raises:
        ValueError: an id gymnasium cannot make, spaces that are not ``Discrete``, or no episode
            cap; :class:`NoModelError` (a ``ValueError``) for an env with no model, and
            :class:`InexactModelError` (a ``NoModelError``) for one whose model is not what its
            ``step()`` does (:func:`register_gym_variant` registers either with its kwargs and
            cap, for Monte-Carlo evaluation); the message names the env and what is needed.

    Examples:
        >>> from erpo_torchrl.envs import get_level, register_gym_env
        >>> env_id = register_gym_env("FrozenLake-v1", kwargs={"is_slippery": False})
        >>> get_level(env_id).max_steps, get_level(env_id).source[0]
        (100, 'FrozenLake-v1')
    """
    found = _user_env(gym_id, kwargs, max_steps, gamma)
    if not found.has_model:
        raise NoModelError(
            f"the gymnasium env {gym_id!r} exposes no model (a toy-text P table and "
            "initial_state_distrib), so it has no exact evaluation: it trains on GymEnv and is "
            "evaluated by Monte Carlo (register_gym_variant gives it make kwargs and a cap)."
        )
    if check_model:
        reason = _model_mismatch(gym_id, found)
        if reason is not None:
            raise InexactModelError(
                f"the model (P) of the gymnasium env {gym_id!r} with {found.given} is not what "
                f"its step() does: {reason}. It has no exact evaluation: it trains on GymEnv "
                "and is evaluated by Monte Carlo (register_gym_variant registers it so; "
                "check_model=False trusts P as it is).", reason)
        _MODEL_CHECKS[found.env_id] = (f"passed: {_CHECKED_STEPS[found.env_id]:,} steps of "
                                       "step() sampled, each one P gives")
    elif found.env_id not in _MODEL_CHECKS:
        _MODEL_CHECKS[found.env_id] = "skipped: P trusted as it is"
    register_level(
        LevelSpec(
            env_id=found.env_id, family=found.name, level=-2, gamma=float(gamma),
            max_steps=found.max_steps, base_id=None, entry_point=found.spec.entry_point,
            kwargs=found.kwargs, source=(gym_id, tuple(sorted(found.given.items()))),
        )
    )
    return found.env_id


def register_gym_variant(
    gym_id: str, *, kwargs: dict | None = None, max_steps: int | None = None,
    model_failed: str | None = None,
) -> str:
    """Registers a gymnasium env with no model under a new gymnasium id that makes it with
    ``kwargs`` and the cap ``max_steps``, and returns that id (``gym_id``'s own when neither is
    given, without a ``module:`` prefix). Such an env trains on ``GymEnv`` and is evaluated by
    Monte Carlo. ``model_failed``: why the env's own model is not used (an
    :class:`InexactModelError`'s ``reason``), kept for :func:`model_check`.

    Raises:
        ValueError: an id gymnasium cannot make, or spaces that are not ``Discrete``.

    Examples:
        >>> import gymnasium as gym
        >>> from erpo_torchrl.envs import register_gym_variant
        >>> env_id = register_gym_variant("FrozenLake-v1", kwargs={"map_name": "8x8"}, max_steps=50)
        >>> env = gym.make(env_id); int(env.observation_space.n), env.spec.max_episode_steps
        (64, 50)
    """
    found = _user_env(gym_id, kwargs, max_steps, None, need_cap=False)
    if model_failed is not None:
        variant_id = found.spec.id if not kwargs and max_steps is None else found.env_id
        _MODEL_CHECKS[variant_id] = f"failed: {model_failed}"
    if not kwargs and max_steps is None:
        # its own id: "module:Id" made once has registered Id
        if found.spec.id != gym_id:
            _VARIANTS[found.spec.id] = (gym_id, (), None)
        return found.spec.id
    if found.env_id not in gym.registry:
        gym.register(found.env_id, entry_point=found.spec.entry_point, kwargs=found.kwargs,
                     max_episode_steps=found.max_steps)
    _VARIANTS[found.env_id] = (gym_id, tuple(sorted(found.given.items())), max_steps)
    return found.env_id


def variant_source(env_id: str) -> tuple | None:
    """``(gymnasium id, kwargs items, max_steps)`` of an id of :func:`register_gym_variant`,
    to register it again in another process; ``None`` for any other id."""
    return _VARIANTS.get(env_id)


_VARIANTS: dict[str, tuple] = {}


_CHECKED: dict[str, str | None] = {}  # the model check of each user env id, once a process
_CHECKED_STEPS: dict[str, int] = {}


def _model_mismatch(gym_id: str, found: _UserEnv) -> str | None:
    """The first sampled step of ``found``'s env that its model does not give, or ``None``
    (:func:`~erpo_torchrl.envs.sampled_check.model_mismatch`; once per id in a process)."""
    from erpo_torchrl.envs.sampled_check import MODEL_CHECK_STEPS, model_mismatch

    if found.env_id not in _CHECKED:
        env = gym.make(gym_id, disable_env_checker=True, **found.given)
        try:
            _CHECKED[found.env_id] = model_mismatch(env, max_steps=found.max_steps)
        finally:
            env.close()
        _CHECKED_STEPS[found.env_id] = MODEL_CHECK_STEPS
    return _CHECKED[found.env_id]


@dataclass(frozen=True)
class _UserEnv:
    """What :func:`register_gym_env` and :func:`register_gym_variant` read of a user's env."""

    env_id: str  # the id it is registered under
    name: str
    spec: gym.envs.registration.EnvSpec
    given: dict  # the kwargs the user gave
    kwargs: dict  # the spec's kwargs with them
    max_steps: int | None
    has_model: bool


def _user_env(gym_id: str, kwargs: dict | None, max_steps: int | None, gamma: float | None, *,
              need_cap: bool = True) -> _UserEnv:
    kwargs = dict(kwargs or {})
    if ":" in gym_id and os.getcwd() not in sys.path and "" not in sys.path:
        # "module:Id" imports module as gymnasium does, from the working directory too (which
        # an installed console script does not have on its path); last, so it shadows nothing
        sys.path.append(os.getcwd())
    try:
        env = gym.make(gym_id, **kwargs)
    except (gym.error.Error, TypeError, ModuleNotFoundError) as err:
        raise ValueError(f"cannot make the gymnasium env {gym_id!r} with {kwargs}: {err}") from err
    try:
        spaces = (env.observation_space, env.action_space)
        has_model = hasattr(env.unwrapped, "P") and hasattr(env.unwrapped, "initial_state_distrib")
        own_cap = env.spec.max_episode_steps if env.spec is not None else None
        spec = env.spec
    finally:
        env.close()
    if not all(isinstance(space, gym.spaces.Discrete) for space in spaces):
        raise ValueError(
            f"the gymnasium env {gym_id!r} has spaces {spaces[0]} and {spaces[1]}: ERPO keeps one "
            "row of action probabilities per state, so both must be gymnasium.spaces.Discrete."
        )
    if max_steps is not None and (
        isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1
    ):
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}.")
    max_steps = max_steps if max_steps is not None else own_cap
    if max_steps is None and need_cap and has_model:
        raise ValueError(
            f"the gymnasium env {gym_id!r} has no episode cap (no TimeLimit): give one "
            "(--max-steps N), or an episode that never ends never counts."
        )
    # one id per (env, kwargs, cap, gamma), so that a changed env never reuses a cached model
    key = repr((gym_id, sorted(kwargs.items()), max_steps,
                None if gamma is None else float(gamma))).encode()
    name = spec.id.replace("/", "_")
    return _UserEnv(
        env_id=f"erpo-user/{name}-{hashlib.sha1(key).hexdigest()[:8]}-v0", name=name, spec=spec,
        given=kwargs, kwargs={**spec.kwargs, **kwargs}, max_steps=max_steps, has_model=has_model,
    )
