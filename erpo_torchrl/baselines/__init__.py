"""Baselines of ERPO, each measured the way ERPO is (exact evaluation of the tabulated policy
during training, on the level's tabular model).

========================  ===============================================================
``--algo``                what
========================  ===============================================================
``ppo``, ``a2c``, ``dqn``  TorchRL's ClipPPOLoss / A2CLoss / DQNLoss and their trainers
``ppo-b`` ... ``dqn-b``    the same, trained on level 0 first, then on the new level
``ppo-dr``                 PPO on a mixture of the family's levels (one per episode)
``ppo-bc``                 PPO whose actor starts as a behaviour-cloned base policy
``qlearning``              tabular Q-learning from zeros
``qlearning-b``            tabular Q-learning from the base level's Q*
``rmax``, ``rmax-b``       R-max on the empirical model (-b: ties to the base policy)
``mbie-eb``, ``mbie-eb-b``  MBIE-EB, the empirical model plus a count bonus
``sb3-ppo`` ... ``sb3-dqn``  stable-baselines3's PPO, A2C, DQN (references)
========================  ===============================================================

Hyperparameters are in ``erpo_torchrl/baselines/hparams/<algo>.yaml`` (the paper's appendix
values, per family).

Each baseline declares itself in its own module, with a :func:`register_baseline` call whose
arguments (besides the training function) are literals: its ``--algo`` name, summary,
hyperparameter file, backend and fixed keywords. :data:`BASELINE_MODULES` lists those modules;
``erpo --help`` reads the declarations from their source without importing them (they import
torch), and a baseline's module is imported when it is first trained. A new baseline is one
module, its name in :data:`BASELINE_MODULES` and, if it has its own, a hyperparameter file.
"""

from __future__ import annotations

import ast
import functools
import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the registry imports no torch: `erpo --help` reads it
    from torchrl.record.loggers import Logger

__all__ = ["BASELINES", "BASELINE_MODULES", "Baseline", "REGISTRY", "register_baseline",
           "train_baseline"]

# The modules that declare baselines, in the order of ``erpo train --algo`` (and within each,
# the order of its declarations).
BASELINE_MODULES = (
    "ppo",
    "a2c",
    "dqn",
    "warm_start",
    "ppo_dr",
    "ppo_bc",
    "qlearning",
    "rmax",
    "sb3",
)


@dataclass(frozen=True, kw_only=True)
class Baseline:
    """One baseline of ``erpo train --algo``, as its module declares it.

    Attributes:
        name: its ``--algo`` name.
        summary: what it is, in a few words.
        module: the module of :mod:`erpo_torchrl.baselines` that declares it.
        function: the name of its training function there; it takes ``(env_id, *, seed,
            hparams, logger, progress_bar)`` (and ``backend`` where ``backend`` is true) and
            the ``keywords``.
        hparams: the algorithm whose hyperparameter file it reads (``hparams/<hparams>.yaml``).
        backend: whether it runs on this project's envs (``--backend``); the stable-baselines3
            references run on gymnasium's own.
        keywords: fixed keyword arguments of the function.
    """

    name: str
    summary: str
    module: str
    function: str
    hparams: str
    backend: bool = True
    keywords: dict[str, Any] = field(default_factory=dict)

    def train_function(self) -> Callable[..., Any]:
        """The training function (its module imported now: it imports torch)."""
        if self.name not in _TRAINING:
            importlib.import_module(f"{__name__}.{self.module}")  # registers it
        return _TRAINING[self.name]


# the training function of each baseline, set by register_baseline when its module is imported
_TRAINING: dict[str, Callable[..., Any]] = {}


def register_baseline(train: Callable[..., Any], *, name: str, summary: str, hparams: str,
                      backend: bool = True, keywords: dict[str, Any] | None = None
                      ) -> Callable[..., Any]:
    """Declares the baseline ``name`` of ``erpo train --algo``, trained by ``train``, and
    returns ``train``. Called at the top level of a module of :data:`BASELINE_MODULES`, with
    literal values for every argument but ``train``: the registry reads them from the module's
    source (see :class:`Baseline` for what each is).

    Raises:
        ValueError: a declaration that the registry did not read from its module's source
            (a module missing from :data:`BASELINE_MODULES`, or arguments that are not literal).
    """
    declared = _registry().get(name)
    given = dict(name=name, summary=summary, hparams=hparams, backend=backend,
                 keywords=dict(keywords or {}))
    if declared is None or any(getattr(declared, k) != v for k, v in given.items()):
        raise ValueError(
            f"register_baseline({name!r}, ...) in {train.__module__} is not what the registry "
            "read: call it at the top level of a module listed in "
            "erpo_torchrl.baselines.BASELINE_MODULES, with literal arguments."
        )
    _TRAINING[name] = train
    return train


def _read_declarations(module: str) -> list[Baseline]:
    """The ``register_baseline(...)`` calls at the top level of ``module``'s source."""
    path = Path(__file__).with_name(f"{module}.py")
    found = []
    for node in ast.parse(path.read_text(), filename=str(path)).body:
        call = node.value if isinstance(node, ast.Expr) else None
        if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Name)
                and call.func.id == "register_baseline"):
            continue
        try:
            function = call.args[0].id
            fields = {k.arg: ast.literal_eval(k.value) for k in call.keywords}
        except (IndexError, AttributeError, ValueError):
            raise ValueError(f"{path}, line {call.lineno}: register_baseline takes the training "
                             "function by its name, then literal keyword arguments.") from None
        found.append(Baseline(module=module, function=function, **fields))
    return found


@functools.cache
def _registry() -> dict[str, Baseline]:
    from erpo_torchrl.baselines.hparams import HPARAM_FILES

    registry: dict[str, Baseline] = {}
    for module in BASELINE_MODULES:
        for baseline in _read_declarations(module):
            if baseline.name in registry or baseline.name == "erpo":
                raise ValueError(f"the baseline {baseline.name!r} of {module} is declared twice.")
            if baseline.hparams not in HPARAM_FILES:
                raise ValueError(f"the baseline {baseline.name!r} of {module} reads the "
                                 f"hyperparameter file {baseline.hparams!r}, which is none of "
                                 f"{sorted(HPARAM_FILES)}.")
            registry[baseline.name] = baseline
    return registry


def __getattr__(name: str):
    # The one table of the baselines: ``erpo train --algo``, ``erpo sweep --algo`` and their
    # help read it.
    if name == "REGISTRY":
        return _registry()
    if name == "BASELINES":
        return tuple(_registry())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def train_baseline(
    env_id: str,
    algo: str,
    *,
    seed: int = 0,
    hparams: dict | None = None,
    logger: Logger | None = None,
    backend: str = "tabular",
    progress_bar: bool = False,
    stop_when_stable: int | None = None,
) -> dict:
    """Runs one baseline on ``env_id`` and returns the result dict of
    :func:`erpo_torchrl.run.adapt` (same fields; ``pretrain_frames`` too for the -B, -DR and -BC
    variants and ``qlearning-b``).

    Args:
        env_id: a registered level.
        algo: one of :data:`BASELINES`.
        seed: the seed.
        hparams: overrides of the algorithm's hyperparameter file (its keys only), e.g.
            ``{"total_frames": 100_000}``.
        logger: a TorchRL logger, or ``None``.
        backend: ``"tabular"`` (the batched env over the exact model) or ``"gym"`` (``GymEnv``);
            the stable-baselines3 references always run on gymnasium's own envs.
        progress_bar: show a progress bar.
        stop_when_stable: stop once the greedy policy has stayed within 1% of ``V*`` for this
            many frames (not for the stable-baselines3 references). Default: never.

    Raises:
        ValueError: for an unknown ``algo`` (listing the known ones) or a bad hyperparameter.

    Examples:
        >>> from erpo_torchrl.baselines import train_baseline
        >>> result = train_baseline("erpo/FrozenLake-L1-v0", "qlearning",
        ...                         hparams={"total_frames": 2048})
        >>> result["algo"], result["optimal_return"] > result["base_return"]
        ('qlearning', True)
    """
    if algo not in _registry():
        raise ValueError(f"algo must be one of {', '.join(_registry())}; got {algo!r}.")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}.")
    if hparams is not None and not isinstance(hparams, dict):
        raise ValueError(f"hparams must be a dict of hyperparameters or None, got {hparams!r}.")
    baseline = _registry()[algo]
    run = dict(seed=seed, hparams=hparams, logger=logger, progress_bar=progress_bar,
               **baseline.keywords)
    if baseline.backend:
        run["backend"] = backend
    if stop_when_stable is not None:
        if not baseline.backend:
            raise ValueError(f"stop_when_stable applies to this project's baselines, not to "
                             f"{algo}.")
        run["stop_when_stable"] = stop_when_stable
    result = baseline.train_function()(env_id, **run)
    # the deep baselines' functions also return their trainer
    return result[0] if isinstance(result, tuple) else result
