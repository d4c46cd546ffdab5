"""A2C with TorchRL's ``A2CLoss`` and ``A2CTrainer``: ``--algo a2c``.

The actor and critic of :func:`~erpo_torchrl.baselines.common.make_actor_critic`; each batch is
``num_envs * n_steps`` frames, its advantages computed by GAE (``gae_lambda`` 1: n-step returns)
and one RMSprop step taken on the whole batch, as in stable-baselines3's A2C, whose
hyperparameters (the paper's appendix A.1) are in ``hparams/a2c.yaml``.
"""

from __future__ import annotations

import warnings

import torch
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import Logger
from torchrl.trainers.algorithms import A2CTrainer

from erpo_torchrl.baselines.common import (
    EnvFactory,
    UpdateCounter,
    actor_table,
    check_level_size,
    evaluation_for,
    load_hparams,
    make_actor_critic,
    positive_float,
    positive_int,
    resolve_env_factory,
    train_and_report,
    unit_float,
)
from erpo_torchrl.envs import get_level, tabular_model
from erpo_torchrl.builders import make_collector

__all__ = ["train_a2c"]


def train_a2c(
    env_id: str,
    *,
    seed: int = 0,
    hparams: dict | None = None,
    logger: Logger | None = None,
    backend: str = "tabular",
    progress_bar: bool = False,
    actor=None,
    critic=None,
    algo: str = "a2c",
    make_env: EnvFactory | None = None,
    stop_when_converged: bool = False,
    total_frames: int | None = None,
) -> tuple[dict, object, object]:
    """Trains A2C on ``env_id`` and evaluates it exactly every ``eval_interval_frames`` frames.

    The arguments are those of :func:`~erpo_torchrl.baselines.ppo.train_ppo`, with
    ``hparams/a2c.yaml``.

    Returns:
        ``(result, actor, critic)``.

    Examples:
        >>> from erpo_torchrl.baselines.a2c import train_a2c
        >>> result, actor, critic = train_a2c("erpo/FrozenLake-L1-v0", hparams={"total_frames": 1000})
        >>> result["frames"], result["updates"]  # batches of 8 copies * 250 steps
        (2000, 1)
    """
    spec = get_level(env_id)
    hp = load_hparams("a2c", spec.family, overrides=hparams)
    if total_frames is not None:
        hp["total_frames"] = total_frames
    num_envs, n_steps = positive_int(hp, "num_envs"), positive_int(hp, "n_steps")
    budget, eval_interval = positive_int(hp, "total_frames"), positive_int(hp, "eval_interval_frames")
    learning_rate = positive_float(hp, "learning_rate")
    rms_prop_eps = positive_float(hp, "rms_prop_eps")
    gamma, gae_lambda = unit_float(hp, "gamma"), unit_float(hp, "gae_lambda")
    ent_coef = positive_float(hp, "ent_coef", allow_zero=True)
    vf_coef, max_grad_norm = positive_float(hp, "vf_coef"), positive_float(hp, "max_grad_norm")
    if hp["normalize_advantage"]:
        raise ValueError("normalize_advantage must be false for A2C (TorchRL's A2CLoss has no such "
                         f"option), got {hp['normalize_advantage']!r}.")
    frames_per_batch = num_envs * n_steps
    model = tabular_model(env_id)
    check_level_size(env_id, model)
    make_env = resolve_env_factory(env_id, backend, make_env)

    torch.manual_seed(seed)
    env = make_env(num_envs)
    if actor is None or critic is None:
        actor, critic = make_actor_critic(env, hidden=hp["hidden"])
    loss = A2CLoss(
        actor,
        critic,
        entropy_bonus=ent_coef > 0,
        entropy_coeff=ent_coef,
        critic_coeff=vf_coef,
        loss_critic_type="l2",
        functional=False,
    )
    gae = GAE(gamma=gamma, lmbda=gae_lambda, value_network=critic, average_gae=False)
    optimizer = torch.optim.RMSprop(
        loss.parameters(), lr=learning_rate, alpha=0.99, eps=rms_prop_eps, foreach=True
    )
    collector = make_collector(env, actor, frames_per_batch)
    evaluation = evaluation_for(
        env_id, lambda: actor_table(actor, model.n_states),
        eval_interval_frames=eval_interval, frames_per_batch=frames_per_batch,
        stop_at_optimum=stop_when_converged,
    )
    counter = UpdateCounter()
    hooks = [counter, evaluation]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "A2CTrainer is an experimental feature"
        warnings.simplefilter("ignore", FutureWarning)  # hook stages TorchRL plans to rename
        trainer = A2CTrainer(
            collector=collector,
            total_frames=budget,
            frame_skip=1,
            optim_steps_per_batch=1,  # one step on the whole batch
            loss_module=loss,
            optimizer=optimizer,
            logger=logger,
            clip_grad_norm=True,
            clip_norm=max_grad_norm,
            progress_bar=progress_bar,
            seed=seed,
            log_interval=0,  # every metric of every batch
            num_epochs=1,
            gae=gae,
            log_actions=False,
        )
    for hook in hooks:
        hook.register(trainer)
    result = train_and_report(
        trainer, evaluation, updates=lambda: counter.updates,
        env_id=env_id, algo=algo, seed=seed, backend=backend, hparams=hp,
    )
    return result, actor, critic
