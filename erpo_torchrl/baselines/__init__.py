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
``sb3-ppo`` ... ``sb3-dqn``  stable-baselines3's PPO, A2C, DQN (references)
========================  ===============================================================

Hyperparameters are in ``erpo_torchrl/baselines/hparams/<algo>.yaml`` (the paper's appendix
values, per family).
"""

from __future__ import annotations

from torchrl.record.loggers import Logger

__all__ = ["BASELINES", "train_baseline"]

BASELINES = (
    "ppo", "a2c", "dqn", "ppo-b", "a2c-b", "dqn-b", "ppo-dr", "ppo-bc", "qlearning",
    "qlearning-b", "sb3-ppo", "sb3-a2c", "sb3-dqn",
)


def train_baseline(
    env_id: str,
    algo: str,
    *,
    seed: int = 0,
    hparams: dict | None = None,
    logger: Logger | None = None,
    backend: str = "tabular",
    progress_bar: bool = False,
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
    run = dict(seed=seed, hparams=hparams, logger=logger, progress_bar=progress_bar)
    if algo.startswith("sb3-"):
        from erpo_torchrl.baselines.sb3 import train_sb3

        return train_sb3(env_id, algo, **run)
    run["backend"] = backend
    if algo in ("qlearning", "qlearning-b"):
        from erpo_torchrl.baselines.qlearning import train_qlearning

        return train_qlearning(env_id, warm_start=algo == "qlearning-b", **run)
    if algo.endswith("-b"):
        from erpo_torchrl.baselines.warm_start import train_warm_started

        return train_warm_started(env_id, algo, **run)
    if algo == "ppo-dr":
        from erpo_torchrl.baselines.ppo_dr import train_ppo_dr

        return train_ppo_dr(env_id, **run)
    if algo == "ppo-bc":
        from erpo_torchrl.baselines.ppo_bc import train_ppo_bc

        return train_ppo_bc(env_id, **run)
    from erpo_torchrl.baselines.a2c import train_a2c
    from erpo_torchrl.baselines.dqn import train_dqn
    from erpo_torchrl.baselines.ppo import train_ppo

    train = {"ppo": train_ppo, "a2c": train_a2c, "dqn": train_dqn}[algo]
    return train(env_id, **run)[0]
