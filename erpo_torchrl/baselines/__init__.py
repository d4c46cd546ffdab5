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
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the registry imports no torch: `erpo --help` reads it
    from torchrl.record.loggers import Logger

__all__ = ["BASELINES", "Baseline", "REGISTRY", "train_baseline"]


@dataclass(frozen=True)
class Baseline:
    """One baseline of ``erpo train --algo``.

    Attributes:
        name: its ``--algo`` name.
        summary: what it is, in a few words.
        module: the module of :mod:`erpo_torchrl.baselines` holding its training function.
        function: that function's name; it takes ``(env_id, *, seed, hparams, logger,
            progress_bar)`` (and ``backend`` where ``backend`` is true) and the ``keywords``.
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

    def train_function(self):
        """The training function (its module imported now: it imports torch)."""
        return getattr(importlib.import_module(f"{__name__}.{self.module}"), self.function)


# The one table of the baselines: ``erpo train --algo``, ``erpo sweep --algo`` and their help
# read it.
REGISTRY: dict[str, Baseline] = {
    b.name: b
    for b in (
        Baseline("ppo", "TorchRL's ClipPPOLoss and PPOTrainer", "ppo", "train_ppo", "ppo"),
        Baseline("a2c", "TorchRL's A2CLoss and A2CTrainer", "a2c", "train_a2c", "a2c"),
        Baseline("dqn", "TorchRL's DQNLoss and DQNTrainer", "dqn", "train_dqn", "dqn"),
        Baseline("ppo-b", "ppo trained on level 0 first", "warm_start", "train_warm_started",
                 "ppo", keywords={"algo": "ppo-b"}),
        Baseline("a2c-b", "a2c trained on level 0 first", "warm_start", "train_warm_started",
                 "a2c", keywords={"algo": "a2c-b"}),
        Baseline("dqn-b", "dqn trained on level 0 first", "warm_start", "train_warm_started",
                 "dqn", keywords={"algo": "dqn-b"}),
        Baseline("ppo-dr", "PPO on a mixture of the family's levels", "ppo_dr", "train_ppo_dr",
                 "ppo"),
        Baseline("ppo-bc", "PPO whose actor starts as the cloned base policy", "ppo_bc",
                 "train_ppo_bc", "ppo"),
        Baseline("qlearning", "tabular Q-learning from zeros", "qlearning", "train_qlearning",
                 "qlearning", keywords={"warm_start": False}),
        Baseline("qlearning-b", "tabular Q-learning from the base level's Q*", "qlearning",
                 "train_qlearning", "qlearning", keywords={"warm_start": True}),
        Baseline("rmax", "R-max: greedy on the empirical model, unknown pairs at v_max", "rmax",
                 "train_rmax", "rmax", keywords={"algo": "rmax"}),
        Baseline("rmax-b", "R-max, ties broken towards the base policy", "rmax", "train_rmax",
                 "rmax", keywords={"algo": "rmax-b"}),
        Baseline("mbie-eb", "MBIE-EB: the empirical model plus a bonus beta/sqrt(n)", "rmax",
                 "train_rmax", "rmax", keywords={"algo": "mbie-eb"}),
        Baseline("mbie-eb-b", "MBIE-EB, ties broken towards the base policy", "rmax",
                 "train_rmax", "rmax", keywords={"algo": "mbie-eb-b"}),
        Baseline("sb3-ppo", "stable-baselines3's PPO", "sb3", "train_sb3", "ppo", backend=False,
                 keywords={"algo": "sb3-ppo"}),
        Baseline("sb3-a2c", "stable-baselines3's A2C", "sb3", "train_sb3", "a2c", backend=False,
                 keywords={"algo": "sb3-a2c"}),
        Baseline("sb3-dqn", "stable-baselines3's DQN", "sb3", "train_sb3", "dqn", backend=False,
                 keywords={"algo": "sb3-dqn"}),
    )
}
BASELINES = tuple(REGISTRY)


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
    if algo not in BASELINES:
        raise ValueError(f"algo must be one of {', '.join(BASELINES)}; got {algo!r}.")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}.")
    if hparams is not None and not isinstance(hparams, dict):
        raise ValueError(f"hparams must be a dict of hyperparameters or None, got {hparams!r}.")
    baseline = REGISTRY[algo]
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
