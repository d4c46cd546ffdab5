"""PPO with TorchRL's ``ClipPPOLoss`` and ``PPOTrainer``: ``--algo ppo``.

An MLP actor (categorical over the one-hot actions) and a separate MLP critic read the one-hot
observation. Each batch is ``num_envs * n_steps`` frames from a TorchRL ``Collector`` (the batched
tabular env by default, ``GymEnv`` with ``backend="gym"``); GAE is computed on it and
``n_epochs`` passes of minibatches of ``batch_size`` are drawn without replacement, as in
stable-baselines3's PPO, whose hyperparameters (the paper's appendix A.1) are in
``hparams/ppo.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import torch
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.trainers.algorithms import PPOTrainer

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.common import (
    EpochMinibatches,
    compiles,
    actor_critic_loss,
    actor_table,
    make_actor_critic,
    positive_float,
    positive_int,
    unit_float,
)
from erpo_torchrl.baselines.skeleton import BaselineSetup
from erpo_torchrl.builders import make_collector

__all__ = ["train_ppo"]


def _advantages_once(gae: GAE, batch):
    """GAE on a collected batch, once, with the critic as it is before the batch's epochs."""
    with torch.no_grad():
        return gae(batch)


def train_ppo(
    env_id: str,
    *,
    actor=None,
    critic=None,
    algo: str = "ppo",
    variant: str | None = None,
    **options,
) -> tuple[dict, object, object]:
    """Trains PPO on ``env_id`` and evaluates it exactly every ``eval_interval_frames`` frames.

    Args:
        env_id: the level the policy is evaluated on (and trained on, unless ``make_env``).
        actor, critic: networks to start from (the -B and -BC variants); new ones by default.
        algo: the name reported in the result.
        variant: the section of ``variants`` in ``hparams/ppo.yaml`` to apply (e.g. ``"ppo-bc"``).
        **options: the run's other options, those of
            :class:`~erpo_torchrl.baselines.skeleton.BaselineSetup`: ``seed``, ``hparams``
            (overrides of ``hparams/ppo.yaml``), ``logger``, ``backend``, ``progress_bar``,
            ``make_env`` (PPO-DR's mixture of levels), ``stop_when_converged`` (pretraining)
            and ``total_frames``.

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
    run = BaselineSetup(env_id=env_id, algo=algo, **options)
    hp = run.load_hparams("ppo", variant=variant)
    ppo = _PPOSettings.from_hparams(hp)
    env, model = run.build_env(ppo.num_envs)
    if actor is None or critic is None:
        actor, critic = make_actor_critic(env, hidden=hp["hidden"])
    loss = actor_critic_loss(
        ClipPPOLoss, actor, critic, ent_coef=ppo.ent_coef, vf_coef=ppo.vf_coef,
        clip_epsilon=ppo.clip_range, normalize_advantage=bool(hp["normalize_advantage"]),
    )
    # stable-baselines3 normalises advantages per minibatch only (the loss's option), not
    # over the whole batch as TorchRL's default GAE of the on-policy trainers does
    gae = GAE(gamma=ppo.gamma, lmbda=ppo.gae_lambda, value_network=critic, average_gae=False)
    optimizer = torch.optim.Adam(loss.parameters(), lr=ppo.learning_rate, eps=1e-5, fused=True)
    if compiles(hp["compile"], ppo.total_frames):
        # the loss's forward and backward as compiled graphs: the same computation, without the
        # Python of TensorDict and distribution calls at every minibatch (docs/performance.md)
        loss.compile()
    minibatches = EpochMinibatches(ppo.batch_size)
    collector = make_collector(env, actor, ppo.frames_per_batch)
    evaluation = run.evaluation(
        lambda: actor_table(actor, model.n_states),
        eval_interval_frames=ppo.eval_interval_frames, frames_per_batch=ppo.frames_per_batch,
    )
    result = run.train(
        PPOTrainer, hparams=hp, evaluation=evaluation, update_counter=minibatches,
        batch_process=None if ppo.gae_per_epoch else partial(_advantages_once, gae),
        collector=collector, total_frames=ppo.total_frames, loss_module=loss,
        optimizer=optimizer, optim_steps_per_batch=ppo.frames_per_batch // ppo.batch_size,
        clip_norm=ppo.max_grad_norm, num_epochs=ppo.n_epochs, add_gae=ppo.gae_per_epoch,
        gae=gae if ppo.gae_per_epoch else None, log_actions=False,
    )
    return result, actor, critic


@dataclass(frozen=True)
class _PPOSettings:
    """The numbers of ``hparams/ppo.yaml`` (with the run's overrides) that PPO trains with,
    checked; :meth:`from_hparams` names the first that is wrong."""

    num_envs: int
    n_steps: int
    batch_size: int
    n_epochs: int
    total_frames: int
    eval_interval_frames: int
    learning_rate: float
    gamma: float
    gae_lambda: float
    clip_range: float
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    gae_per_epoch: bool

    @property
    def frames_per_batch(self) -> int:
        return self.num_envs * self.n_steps

    @classmethod
    def from_hparams(cls, hp: dict) -> _PPOSettings:
        counts = {name: positive_int(hp, name) for name in (
            "num_envs", "n_steps", "batch_size", "n_epochs", "total_frames",
            "eval_interval_frames")}
        learning_rate = positive_float(hp, "learning_rate")
        units = {name: unit_float(hp, name) for name in ("gamma", "gae_lambda", "clip_range")}
        ent_coef = positive_float(hp, "ent_coef", allow_zero=True)
        vf_coef = positive_float(hp, "vf_coef")
        max_grad_norm = positive_float(hp, "max_grad_norm")
        gae_per_epoch = hp["gae_per_epoch"]
        if not isinstance(gae_per_epoch, bool):
            raise ValueError(f"gae_per_epoch must be true or false, got {gae_per_epoch!r}.")
        settings = cls(**counts, learning_rate=learning_rate, **units, ent_coef=ent_coef,
                       vf_coef=vf_coef, max_grad_norm=max_grad_norm, gae_per_epoch=gae_per_epoch)
        if settings.frames_per_batch % settings.batch_size:
            raise ValueError(
                f"batch_size must divide num_envs * n_steps = {settings.frames_per_batch}, got "
                f"{settings.batch_size}."
            )
        return settings


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_ppo, name="ppo", summary="TorchRL's ClipPPOLoss and PPOTrainer", hparams="ppo")
