"""The baselines' hyperparameter files, ``<algo>.yaml``: ``defaults``, per-family ``families``
entries and per-variant ``variants`` entries. A family that a file does not name may declare its
own values (``baseline_hparams`` of :func:`~erpo_torchrl.families.declare_family`). Reading them
imports no torch; a new file here is a new key of :data:`HPARAM_FILES`."""

from __future__ import annotations

from importlib import resources
from typing import Any

import yaml

__all__ = ["HPARAM_FILES", "load_hparams"]

# The hyperparameter file of each algorithm, every <algo>.yaml of this folder (the -B, -DR and
# -BC variants and the SB3 references read the file of the algorithm they vary).
HPARAM_FILES = {path.name.removesuffix(".yaml"): path.name
                for path in sorted(resources.files(__name__).iterdir(), key=lambda p: p.name)
                if path.name.endswith(".yaml")}


def load_hparams(
    algo: str, family: str | None, *, variant: str | None = None, overrides: dict | None = None
) -> dict[str, Any]:
    """The hyperparameters of ``algo`` on ``family``: the file's ``defaults``, then its
    ``families[family]`` entry (for a family it does not name, the family's declared
    ``baseline_hparams[algo]``), then its ``variants[variant]`` entry, then ``overrides``.

    Args:
        algo: one of the keys of :data:`HPARAM_FILES` (``"ppo"``, ``"a2c"``, ``"dqn"``,
            ``"qlearning"``, ``"rmax"``).
        family: an environment family, e.g. ``"FrozenLake"``; a family the file does not name
            (or ``None``) gets the defaults.
        variant: a section of the file's ``variants`` (e.g. ``"ppo-bc"``), if any.
        overrides: values that replace the file's; every key must be one the file defines.

    Raises:
        ValueError: for an unknown ``algo`` or an override key the file does not define.

    Examples:
        >>> from erpo_torchrl.baselines.hparams import load_hparams
        >>> hp = load_hparams("ppo", "FrozenLake")
        >>> hp["n_steps"], hp["learning_rate"], hp["batch_size"]  # the appendix's FrozenLake values
        (512, 0.00025, 64)
    """
    if algo not in HPARAM_FILES:
        raise ValueError(f"algo must be one of {sorted(HPARAM_FILES)}, got {algo!r}.")
    content = hparam_file(algo)
    hparams = dict(content["defaults"])
    per_family = (content.get("families") or {}).get(family)
    if per_family is None and family is not None:
        from erpo_torchrl.families import family_declaration

        per_family = family_declaration(family).baseline_hparams.get(algo)
    hparams.update(per_family or {})
    if variant is not None:
        hparams.update((content.get("variants") or {}).get(variant) or {})
    for key, value in (overrides or {}).items():
        if key not in hparams:
            raise ValueError(
                f"{key!r} is not a hyperparameter of {algo}; known: {', '.join(sorted(hparams))}."
            )
        hparams[key] = value
    return hparams


def hparam_file(algo: str) -> dict[str, Any]:
    """The content of ``algo``'s hyperparameter file."""
    text = resources.files(__name__).joinpath(HPARAM_FILES[algo]).read_text()
    return yaml.safe_load(text)
