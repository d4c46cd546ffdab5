"""The main job: adapt the base policy of a family to one of its levels with ERPO."""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, GymEnv, SerialEnv
from torchrl.record.loggers import Logger

from erpo_torchrl.configs import ERPOConfig, default_config
from erpo_torchrl.envs import base_policy, get_level, tabular_model
from erpo_torchrl.envs.tabular_env import make_tabular_env
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.tabular import evaluate_policy
from erpo_torchrl.trainers import ERPOTrainer, ExactEvaluation, is_converged

__all__ = ["BACKENDS", "adapt", "make_collector", "make_env_for", "make_logger"]

BACKENDS = ("tabular", "gym")


def make_env_for(env_id: str, *, backend: str = "tabular", num_envs: int = 1) -> EnvBase:
    """A TorchRL env of ``num_envs`` copies of a registered level, on either backend.

    Both give the same specs (one-hot observations and actions, as ``GymEnv`` does for
    ``Discrete`` spaces), so policies and objectives run on either unchanged.
    """
    if backend == "tabular":
        return make_tabular_env(env_id, num_envs=num_envs)
    if backend == "gym":
        if num_envs == 1:
            return GymEnv(env_id)
        return SerialEnv(num_envs, partial(GymEnv, env_id))
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")


def make_collector(env: EnvBase, policy, frames_per_batch: int) -> Collector:
    """A TorchRL ``Collector`` running ``policy`` on ``env`` without end (the trainer counts).

    The collector lives on the env's device: otherwise it keeps a device-less carrier and casts
    every step's data to the env's device. A tabular policy needs no env transform, so none is
    registered (which also keeps the collector from wrapping the env and warning about it).
    """
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        device=env.device,
        auto_register_policy_transforms=False,
    )


def make_logger(kind: str | None, log_dir: str | Path, exp_name: str) -> Logger | None:
    """A TorchRL logger: ``"csv"``, ``"tensorboard"`` or ``None`` (no logging)."""
    if kind is None or kind == "none":
        return None
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    if kind == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
    raise ValueError(f"logger must be one of 'csv', 'tensorboard', 'none', got {kind!r}.")


def adapt(
    env_id: str,
    *,
    seed: int = 0,
    config: ERPOConfig | None = None,
    logger: Logger | None = None,
    backend: str = "tabular",
    num_workers: int = 1,
    checkpoint_path: str | Path | None = None,
    progress_bar: bool = False,
) -> dict:
    """Adapts the base policy of ``env_id``'s family (value iteration on level 0) to ``env_id``.

    Collection runs through TorchRL's ``Collector`` (``MultiSyncCollector`` with
    ``num_workers > 1``) over ``config.num_envs`` copies of the level: the batched
    :class:`~erpo_torchrl.envs.tabular_env.TabularEnv` simulating its exact model
    (``backend="tabular"``), or ``GymEnv`` over the gymnasium env (``backend="gym"``, copies in a
    ``SerialEnv``). Every number of the result is computed exactly on the level's tabular model.

    Returns:
        A dict with ``env``, ``algo``, ``seed``, ``frames``, ``frames_to_converge``, ``wall_s``,
        ``final_return`` (the training policy), ``greedy_return`` (its greedy policy),
        ``optimal_return`` (V*), ``base_return`` (the base policy), ``converged``, ``updates``,
        ``stopped_by``, ``config`` and ``policy`` (the adapted TabularPolicy).

    Examples:
        >>> from erpo_torchrl.configs import ERPOConfig
        >>> from erpo_torchrl.run import adapt
        >>> result = adapt("erpo/FrozenLake-L1-v0", config=ERPOConfig(total_frames=1_000))
        >>> result["frames"] >= 1_000, result["optimal_return"] > result["base_return"]
        (True, True)
    """
    spec = get_level(env_id)
    config = config if config is not None else default_config(spec.family)
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive integer, got {num_workers!r}.")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    model = tabular_model(env_id)
    pi_star = base_policy(env_id)
    if pi_star.shape != (model.n_states, model.n_actions):
        raise ValueError(
            f"{env_id} has {model.n_states} states and {model.n_actions} actions, its base level "
            f"{spec.base_id} has {pi_star.shape[0]} and {pi_star.shape[1]}: a layout must have the "
            "size of its family's base level."
        )
    torch.manual_seed(seed)
    make_env = partial(make_env_for, env_id, backend=backend, num_envs=config.num_envs)

    env = make_env()
    policy = TabularPolicy.from_env(env, pi_star=pi_star, w=config.w)
    loss = ERPOLoss(policy, gamma=spec.gamma, **config.loss_kwargs())
    if num_workers == 1:
        collector = make_collector(env, policy, config.frames_per_batch)
    else:
        collector = MultiSyncCollector(
            [make_env] * num_workers,
            policy,
            frames_per_batch=config.frames_per_batch,
            total_frames=-1,
            auto_register_policy_transforms=False,
        )
    evaluation = ExactEvaluation(
        model,
        policy.training_policy,
        interval=config.eval_interval,
        stop_at_optimum=config.stop_at_optimum,
    )
    trainer = ERPOTrainer(
        collector=collector,
        total_frames=config.total_frames,
        loss_module=loss,
        logger=logger,
        progress_bar=progress_bar,
        seed=seed,
        save_trainer_file=checkpoint_path,
        hooks=[evaluation],
    )
    start = time.perf_counter()
    trainer.train()
    wall_s = time.perf_counter() - start

    final = evaluation.evaluate(trainer.collected_frames)
    return {
        "env": env_id,
        "algo": "erpo",
        "seed": seed,
        "frames": int(trainer.collected_frames),
        "frames_to_converge": evaluation.frames_to_converge,
        "wall_s": round(wall_s, 3),
        "final_return": final["return"],
        "greedy_return": final["greedy_return"],
        "optimal_return": evaluation.optimal_return,
        "base_return": evaluate_policy(model, pi_star),
        "converged": is_converged(final["greedy_return"], evaluation.optimal_return),
        "updates": int(loss.updates),
        "stopped_by": _stopped_by(trainer, loss),
        "gamma": spec.gamma,
        "max_steps": spec.max_steps,
        "backend": backend,
        "config": vars(config),
        "policy": policy,
    }


def _stopped_by(trainer: ERPOTrainer, loss: ERPOLoss) -> str:
    """What ended a run: ``"stopping rule"``, ``"exact optimum reached"`` or ``"frame budget"``."""
    if loss.should_stop:
        return "stopping rule"
    if getattr(trainer, "_stop_reason", None) == ExactEvaluation.STOP_REASON:
        return ExactEvaluation.STOP_REASON
    return "frame budget"
