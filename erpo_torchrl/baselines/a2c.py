"""A2C with TorchRL's ``A2CLoss`` and ``A2CTrainer``: ``--algo a2c``.

The actor and critic of :func:`~erpo_torchrl.baselines.common.make_actor_critic`; each batch is
``num_envs * n_steps`` frames, its advantages computed by GAE (``gae_lambda`` 1: n-step returns)
and one RMSprop step taken on the whole batch, as in stable-baselines3's A2C, whose
hyperparameters (the paper's appendix A.1) are in ``hparams/a2c.yaml``.
"""

from __future__ import annotations

import torch
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE
from torchrl.trainers.algorithms import A2CTrainer

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.common import (
    UpdateCounter,
    actor_critic_loss,
    actor_table,
    make_actor_critic,
    positive_float,
    positive_int,
    unit_float,
)
from erpo_torchrl.baselines.skeleton import BaselineSetup
from erpo_torchrl.builders import make_collector

__all__ = ["train_a2c"]


def train_a2c(
    env_id: str, *, actor=None, critic=None, algo: str = "a2c", **options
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
    run = BaselineSetup(env_id=env_id, algo=algo, **options)
    hp = run.load_hparams("a2c")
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

    env, model = run.build_env(num_envs)
    if actor is None or critic is None:
        actor, critic = make_actor_critic(env, hidden=hp["hidden"])
    loss = actor_critic_loss(A2CLoss, actor, critic, ent_coef=ent_coef, vf_coef=vf_coef)
    gae = GAE(gamma=gamma, lmbda=gae_lambda, value_network=critic, average_gae=False)
    optimizer = torch.optim.RMSprop(
        loss.parameters(), lr=learning_rate, alpha=0.99, eps=rms_prop_eps, foreach=True
    )
    collector = make_collector(env, actor, frames_per_batch)
    evaluation = run.evaluation(
        lambda: actor_table(actor, model.n_states),
        eval_interval_frames=eval_interval, frames_per_batch=frames_per_batch,
    )
    result = run.train(
        A2CTrainer, hparams=hp, evaluation=evaluation, update_counter=UpdateCounter(),
        collector=collector, total_frames=budget, loss_module=loss, optimizer=optimizer,
        optim_steps_per_batch=1,  # one step on the whole batch
        clip_norm=max_grad_norm, num_epochs=1, gae=gae, log_actions=False,
    )
    return result, actor, critic


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_a2c, name="a2c", summary="TorchRL's A2CLoss and A2CTrainer", hparams="a2c")
