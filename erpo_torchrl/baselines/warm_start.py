"""The -B variants: ``--algo ppo-b``, ``a2c-b``, ``dqn-b``.

The algorithm is first trained on level 0 of the family (until its greedy policy is within 1% of
``V*`` there, or ``pretrain_frames`` frames), then trained on the new level with the same
settings, starting from the networks it ended with (a fresh optimizer, replay buffer and
exploration schedule, as a second ``learn`` call of stable-baselines3 would have). ``frames``
and ``frames_to_converge`` count the frames on the new level only; ``pretrain_frames`` those on
level 0.
"""

from __future__ import annotations

from torchrl.record.loggers import Logger

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.a2c import train_a2c
from erpo_torchrl.baselines.common import load_hparams, positive_int
from erpo_torchrl.baselines.dqn import train_dqn
from erpo_torchrl.baselines.ppo import train_ppo
from erpo_torchrl.envs import get_level

__all__ = ["WARM_STARTED", "train_warm_started"]

WARM_STARTED = {"ppo-b": "ppo", "a2c-b": "a2c", "dqn-b": "dqn"}


def train_warm_started(
    env_id: str,
    algo: str,
    *,
    hparams: dict | None = None,
    logger: Logger | None = None,
    progress_bar: bool = False,
    **options,
) -> dict:
    """Pretrains ``algo``'s base algorithm on level 0, then trains it on ``env_id``.

    Args:
        env_id: the new level.
        algo: ``"ppo-b"``, ``"a2c-b"`` or ``"dqn-b"``.
        hparams: overrides of the base algorithm's file (its keys only), on both levels.
        logger, progress_bar: as for the base algorithm, for the training on the new level only.
        **options: the base algorithm's other options (``seed``, ``backend``), on both levels.

    Returns:
        The base algorithm's result dict on ``env_id``, with ``algo``, ``pretrain_frames`` and
        ``pretrain_converged`` (whether level 0 was learnt before the budget ran out).

    Examples:
        >>> from erpo_torchrl.baselines.warm_start import train_warm_started
        >>> result = train_warm_started("erpo/FrozenLake-L1-v0", "a2c-b",
        ...                             hparams={"total_frames": 2000, "pretrain_frames": 2000})
        >>> result["algo"], result["frames"], result["pretrain_frames"]
        ('a2c-b', 2000, 2000)
    """
    if algo not in WARM_STARTED:
        raise ValueError(f"algo must be one of {sorted(WARM_STARTED)}, got {algo!r}.")
    base_algo = WARM_STARTED[algo]
    train = {"ppo": train_ppo, "a2c": train_a2c, "dqn": train_dqn}[base_algo]
    spec = get_level(env_id)
    hp = load_hparams(base_algo, spec.family, overrides=hparams)
    # the same settings on both levels: the same budget unless pretrain_frames says otherwise
    pretrain_budget = hp["total_frames"] if hp["pretrain_frames"] is None else hp["pretrain_frames"]
    positive_int({"pretrain_frames": pretrain_budget}, "pretrain_frames")
    common = dict(hparams=hparams, **options)
    pretrained = train(spec.base_id, stop_when_converged=True, total_frames=pretrain_budget, **common)
    pre_result, networks = pretrained[0], pretrained[1:]
    if base_algo == "dqn":
        start = dict(q_network=networks[0])
    else:
        start = dict(actor=networks[0], critic=networks[1])
    result = train(env_id, algo=algo, logger=logger, progress_bar=progress_bar, **start, **common)[0]
    result["pretrain_frames"] = pre_result["frames"]
    result["pretrain_converged"] = pre_result["frames_to_converge"] is not None
    return result


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_warm_started, name="ppo-b", summary="ppo trained on level 0 first", hparams="ppo",
                  keywords={"algo": "ppo-b"})
register_baseline(train_warm_started, name="a2c-b", summary="a2c trained on level 0 first", hparams="a2c",
                  keywords={"algo": "a2c-b"})
register_baseline(train_warm_started, name="dqn-b", summary="dqn trained on level 0 first", hparams="dqn",
                  keywords={"algo": "dqn-b"})
