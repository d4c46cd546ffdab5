"""The name of a run's directory and experiment: the algorithm, the level or the user's env in
words, and the seed."""

from __future__ import annotations

import hashlib
from pathlib import Path

import gymnasium as gym

from erpo_torchrl.envs.registry import _LEVELS, _VARIANTS

__all__ = ["run_name"]


def run_name(algo: str, env_id: str, seed: object) -> str:
    """The experiment name of a run: ``<algo>_<family>_L<level>_seed<seed>`` for a level (the
    layout file's stem instead of ``L<level>`` for a user's layout), else
    ``<algo>_<gymnasium id>[-<key>-<value>...]_seed<seed>``: a user's env (of
    :func:`register_gym_env` or :func:`register_gym_variant`) is named by its gymnasium id and
    its make kwargs, each ``-key-value`` (a value that is long or not a plain word by a short
    hash of it), then ``-max_steps-N`` and ``-gamma-G`` where they are not the id's own; all of
    it past 80 characters by the id and one hash. ``erpo train`` and the Hydra entry points use
    it.

    Examples:
        >>> from erpo_torchrl.envs import register_gym_env, run_name
        >>> run_name("erpo", "erpo/Taxi-L2-v0", 0), run_name("dqn", "FrozenLake-v1", 1)
        ('erpo_Taxi_L2_seed0', 'dqn_FrozenLake-v1_seed1')
        >>> run_name("erpo", register_gym_env("FrozenLake8x8-v1", kwargs={"is_slippery": False}), 0)
        'erpo_FrozenLake8x8-v1-is_slippery-False_seed0'
    """
    source = None
    if env_id in _LEVELS:
        spec = _LEVELS[env_id]
        if spec.source is None:
            if spec.level >= 0:
                level = f"L{spec.level}"
            elif "layout" in spec.kwargs:
                level = Path(spec.kwargs["layout"]).stem
            else:  # a generated instance: its parameters
                level = spec.env_id.removeprefix(f"erpo/{spec.family}-").removesuffix("-v0")
            return f"{algo}_{spec.family}_{level}_seed{seed}"
        source = (*spec.source, spec.max_steps, spec.gamma)
    elif env_id in _VARIANTS:
        source = (*_VARIANTS[env_id], None)
    if source is None:  # a gymnasium id as it is
        return f"{algo}_{_plain(env_id)}_seed{seed}"
    return f"{algo}_{_readable_name(*source)}_seed{seed}"


def _plain(text: str) -> str:
    return text.replace("/", "_").replace(":", "_")


def _readable_name(gym_id: str, items: tuple, max_steps: int | None, gamma: float | None) -> str:
    """A user's env in words for a run name (see :func:`run_name`)."""
    parts = [f"{key}-{_word(value)}" for key, value in items]
    try:
        own = gym.spec(gym_id.rpartition(":")[2]).max_episode_steps
    except gym.error.Error:
        own = None
    if max_steps is not None and max_steps != own and "max_episode_steps" not in dict(items):
        parts.append(f"max_steps-{max_steps}")
    if gamma is not None and float(gamma) != 0.99:
        parts.append(f"gamma-{float(gamma)!r}")
    name = "-".join([_plain(gym_id), *parts])
    if len(name) > 80:
        key = repr((gym_id, items, max_steps, gamma)).encode()
        name = f"{_plain(gym_id)}-{hashlib.sha1(key).hexdigest()[:8]}"
    return name


def _word(value) -> str:
    """A make kwarg's value in a run name: itself where it is a short plain word, else a short
    hash of it."""
    text = repr(value) if not isinstance(value, str) else value
    if len(text) <= 16 and text and all(c.isalnum() or c in "._+" for c in text.replace("-", "")):
        return text
    return hashlib.sha1(repr(value).encode()).hexdigest()[:6]
