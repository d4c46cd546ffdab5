"""What an environment family brings beside its levels, declared in the family's own module.

A family's module in :mod:`erpo_torchrl.envs` registers its levels
(:func:`~erpo_torchrl.envs.register_family`) and declares the rest with :func:`declare_family`:
its ERPO defaults, how its levels are drawn, whether and with what budgets the benchmark runs it,
and its baselines' hyperparameters. The places that need one of these read it here
(:func:`~erpo_torchrl.options.default_config`, :mod:`~erpo_torchrl.envs.pictures`,
:func:`~erpo_torchrl.benchmark.cells.make_cells`,
:func:`~erpo_torchrl.baselines.hparams.load_hparams`); a family that declares nothing gets the
generic defaults everywhere. The shipped families' values are kept in those places' own tables
(``FAMILY_DEFAULTS``, ``profiles.yaml``, the ``families:`` of ``hparams/*.yaml``), which
``erpo --help`` reads without importing gymnasium; a table's entry comes before a declaration.

Importing this module imports neither torch nor gymnasium; looking up a family that is not
declared yet imports the family modules (:mod:`erpo_torchrl.envs`, which imports gymnasium).

Examples:
    >>> from erpo_torchrl.families import family_declaration
    >>> family_declaration("WallsLava").picture.scene
    'minigrid'
    >>> family_declaration("NoSuchFamily").erpo_defaults  # the generic defaults
    {}
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Family", "Picture", "declare_family", "declared_families", "family_declaration"]

# the scenes erpo_torchrl.envs.pictures draws, by the name a Picture gives (its _SCENES' keys)
SCENES = ("cells", "taxi", "minigrid")


@dataclass(frozen=True, kw_only=True)
class Picture:
    """How ``erpo envs --draw`` draws a family's levels.

    Attributes:
        scene: ``"cells"`` (a toy-text ``desc`` grid, one colour per layout character),
            ``"taxi"`` (walls and stations), ``"minigrid"`` (cells, walls, lava, the start's
            direction), or a function of the unwrapped env returning ``draw(ax)``, which draws
            on a matplotlib ``Axes`` and returns ``position(state) -> (row, column)`` for the
            paths (or ``None``: no path drawn).
        colours: for ``"cells"``: the colour of each layout character.
    """

    scene: str | Callable[[Any], Callable]
    colours: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not callable(self.scene) and self.scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES} or a function, got {self.scene!r}.")
        if self.scene == "cells" and not self.colours:
            raise ValueError("a 'cells' picture needs the colour of each layout character.")


@dataclass(frozen=True, kw_only=True)
class Family:
    """What a family declares beside its levels; every field but ``name`` is optional.

    Attributes:
        name: the family, as its levels' ``LevelSpec.family`` (``erpo/<name>-L<k>-v0``).
        erpo_defaults: ERPO's options that differ from ``ERPOConfig()``'s on this family (keys:
            fields of :class:`~erpo_torchrl.options.ERPOConfig`, e.g. ``total_frames``).
        picture: how its levels are drawn; ``None``: as a minigrid family where its envs are
            minigrid's, else no picture.
        benchmark: whether ``erpo bench run`` runs it by default (beside the paper's five).
        budgets: frame budgets per benchmark profile and algorithm kind, e.g.
            ``{"standard": {"erpo": 40_000}}``; a kind not given takes the profile's
            ``default`` entry of ``profiles.yaml``.
        baseline_hparams: hyperparameters per hyperparameter file (``"ppo"``, ``"a2c"``,
            ``"dqn"``, ...) that replace the file's ``defaults`` on this family.
    """

    name: str
    erpo_defaults: Mapping[str, Any] = field(default_factory=dict)
    picture: Picture | None = None
    benchmark: bool = False
    budgets: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    baseline_hparams: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a family's name must be a non-empty string, got {self.name!r}.")
        if self.erpo_defaults:
            from erpo_torchrl.options import ERPOConfig

            ERPOConfig(**self.erpo_defaults)  # an unknown option or a bad value, named now


_DECLARED: dict[str, Family] = {}


def declare_family(*, name: str, **declared: Any) -> Family:
    """Declares what the family ``name`` brings beside its levels (the fields of
    :class:`Family`) and returns the declaration. Declaring the same again is a no-op.

    Raises:
        TypeError: an unknown field.
        ValueError: a bad value (an ERPO option that the schema refuses, a picture's unknown
            scene), or a different declaration of a family already declared.
    """
    family = Family(name=name, **declared)
    known = _DECLARED.setdefault(name, family)
    if known != family:
        raise ValueError(f"the family {name!r} is already declared, differently: {known}.")
    return family


def family_declaration(name: str) -> Family:
    """The declaration of the family ``name``, or a generic one (every default) for a family
    that declares nothing (a user's env, a generated one). The family modules are imported
    first where ``name`` is not declared yet."""
    if name not in _DECLARED:
        _import_families()
    return _DECLARED.get(name) or Family(name=name)


def declared_families(*, import_families: bool = True) -> tuple[Family, ...]:
    """Every declared family, in declaration order (the order in which
    :mod:`erpo_torchrl.envs` imports the family modules); with ``import_families=False``
    only those declared so far."""
    if import_families:
        _import_families()
    return tuple(_DECLARED.values())


def _import_families() -> None:
    # the family modules declare on import; erpo_torchrl.envs imports every one (gymnasium)
    from erpo_torchrl import envs  # noqa: F401
