"""PPO with TorchRL's ``ClipPPOLoss`` and ``PPOTrainer``: ``--algo ppo``.

An MLP actor (categorical over the one-hot actions) and a separate MLP critic read the one-hot
observation. Each batch is ``num_envs * n_steps`` frames from a TorchRL ``Collector`` (the batched
tabular env by default, ``GymEnv`` with ``backend="gym"``); GAE is computed on it and
``n_epochs`` passes of minibatches of ``batch_size`` are drawn without replacement, as in
stable-baselines3's PPO, whose hyperparameters (the paper's appendix A.1) are in
``hparams/ppo.yaml``.
"""

from __future__ import annotations

import warnings
from functools import partial

import torch
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import Logger
from torchrl.trainers.algorithms import PPOTrainer

from erpo_torchrl.baselines.common import (
    EnvFactory,
    EpochMinibatches,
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

__all__ = ["train_ppo"]


def _advantages_once(gae: GAE, batch):
    """GAE on a collected batch, once, with the critic as it is before the batch's epochs."""
    with torch.no_grad():
        return gae(batch)


def train_ppo(
    env_id: str,
    *,
    seed: int = 0,
    hparams: dict | None = None,
    logger: Logger | None = None,
    backend: str = "tabular",
    progress_bar: bool = False,
    actor=None,
    critic=None,
    algo: str = "ppo",
    variant: str | None = None,
    make_env: EnvFactory | None = None,
    stop_when_converged: bool = False,
    total_frames: int | None = None,
) -> tuple[dict, object, object]:
    """Trains PPO on ``env_id`` and evaluates it exactly every ``eval_interval_frames`` frames.

    Args:
        env_id: the level the policy is evaluated on (and trained on, unless ``make_env``).
        seed: seeds torch, the networks and the collector.
        hparams: overrides of ``hparams/ppo.yaml`` (its keys only).
        logger: a TorchRL logger, or ``None``.
        backend: ``"tabular"`` (the batched env) or ``"gym"`` (``GymEnv``).
        progress_bar: show a progress bar.
        actor, critic: networks to start from (the -B and -BC variants); new ones by default.
        algo: the name reported in the result.
        variant: the section of ``variants`` in the file to apply (e.g. ``"ppo-bc"``).
        make_env: ``make_env(num_envs)`` builds the training env (PPO-DR's mixture of levels);
            by default ``num_envs`` copies of ``env_id`` on ``backend``.
        stop_when_converged: stop once the greedy policy is within 1% of ``V*`` (pretraining).
        total_frames: the budget, instead of the file's ``total_frames``.

    Returns:
        ``(result, actor, critic)``: the dict of :func:`~erpo_torchrl.baselines.common.make_result`
        and the trained networks.

    Examples:
        >>> from erpo_torchrl.baselines.ppo import train_ppo
        >>> result, actor, critic = train_ppo(
        ...     "erpo/FrozenLake-L1-v0", hparams={"total_frames": 1024, "n_steps": 128})
        >>> result["frames"], result["algo"]
        (1024, 'ppo')
    """
    spec = get_level(env_id)
    hp = load_hparams("ppo", spec.family, variant=variant, overrides=hparams)
    if total_frames is not None:
        hp["total_frames"] = total_frames
    num_envs, n_steps = positive_int(hp, "num_envs"), positive_int(hp, "n_steps")
    batch_size, n_epochs = positive_int(hp, "batch_size"), positive_int(hp, "n_epochs")
    budget, eval_interval = positive_int(hp, "total_frames"), positive_int(hp, "eval_interval_frames")
    learning_rate = positive_float(hp, "learning_rate")
    gamma, gae_lambda, clip_range = (unit_float(hp, k) for k in ("gamma", "gae_lambda", "clip_range"))
    ent_coef = positive_float(hp, "ent_coef", allow_zero=True)
    vf_coef = positive_float(hp, "vf_coef")
    max_grad_norm = positive_float(hp, "max_grad_norm")
    gae_per_epoch = hp["gae_per_epoch"]
    if not isinstance(gae_per_epoch, bool):
        raise ValueError(f"gae_per_epoch must be true or false, got {gae_per_epoch!r}.")
    frames_per_batch = num_envs * n_steps
    if frames_per_batch % batch_size:
        raise ValueError(
            f"batch_size must divide num_envs * n_steps = {frames_per_batch}, got {batch_size}."
        )
    model = tabular_model(env_id)
    check_level_size(env_id, model)
    make_env = resolve_env_factory(env_id, backend, make_env)

    torch.manual_seed(seed)
    env = make_env(num_envs)
    if actor is None or critic is None:
        actor, critic = make_actor_critic(env, hidden=hp["hidden"])
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=clip_range,
        entropy_bonus=ent_coef > 0,
        entropy_coeff=ent_coef,
        critic_coeff=vf_coef,
        loss_critic_type="l2",
        normalize_advantage=bool(hp["normalize_advantage"]),
        # the networks' own parameters, not functional copies: a third of the cost per step,
        # and the actor the collector runs is the one being trained
        functional=False,
    )
    # stable-baselines3 normalises advantages per minibatch only (the loss's option), not
    # over the whole batch as TorchRL's default GAE of the on-policy trainers does
    gae = GAE(gamma=gamma, lmbda=gae_lambda, value_network=critic, average_gae=False)
    optimizer = torch.optim.Adam(loss.parameters(), lr=learning_rate, eps=1e-5, foreach=True)
    minibatches = EpochMinibatches(batch_size)
    collector = make_collector(env, actor, frames_per_batch)
    evaluation = evaluation_for(
        env_id, lambda: actor_table(actor, model.n_states),
        eval_interval_frames=eval_interval, frames_per_batch=frames_per_batch,
        stop_at_optimum=stop_when_converged,
    )
    hooks = [minibatches, evaluation]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "PPOTrainer is an experimental feature"
        warnings.simplefilter("ignore", FutureWarning)  # hook stages TorchRL plans to rename
        trainer = PPOTrainer(
            collector=collector,
            total_frames=budget,
            frame_skip=1,
            optim_steps_per_batch=frames_per_batch // batch_size,
            loss_module=loss,
            optimizer=optimizer,
            logger=logger,
            clip_grad_norm=True,
            clip_norm=max_grad_norm,
            progress_bar=progress_bar,
            seed=seed,
            log_interval=0,  # every metric of every batch
            num_epochs=n_epochs,
            add_gae=gae_per_epoch,
            gae=gae if gae_per_epoch else None,
            log_actions=False,
        )
    if not gae_per_epoch:
        trainer.register_op("batch_process", partial(_advantages_once, gae))
    for hook in hooks:
        hook.register(trainer)
    result = train_and_report(
        trainer, evaluation, updates=lambda: minibatches.updates,
        env_id=env_id, algo=algo, seed=seed, backend=backend, hparams=hp,
    )
    return result, actor, critic
