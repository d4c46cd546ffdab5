"""ERPOTrainer: TorchRL's Trainer loop driving the loss-free ERPO objective, on
:class:`TableTrainer`, the set-up it shares with the trainer of tabular Q-learning."""

from __future__ import annotations

import pathlib
from functools import partial
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.record.loggers import Logger
from torchrl.trainers import OptimizationStepper, Trainer, UpdateWeights

from erpo_torchrl import compat
from erpo_torchrl.objectives.erpo import ERPOLoss
from erpo_torchrl.trainers.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["ERPOOptimizationStepper", "ERPOTrainer", "TableTrainer"]


class ERPOOptimizationStepper(OptimizationStepper):
    """One ERPO update per collected batch: no optimizer, no backward pass.

    The objective updates its table in place and returns metrics; when its stopping rule is met
    the stepper asks the trainer to stop at the end of the current batch.
    """

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        metrics = trainer.compute_loss(sub_batch)
        if trainer.loss_module.should_stop:
            trainer.request_stop("ERPO stopping rule met")
        return metrics


class TableTrainer(Trainer):
    """TorchRL's ``Trainer`` loop for an objective that edits its policy's table in place.

    The set-up that ERPO's trainer and tabular Q-learning's
    (:class:`~erpo_torchrl.baselines.qlearning.QLearningTrainer`) share: each collected batch goes
    to the objective once, through ``optimization_stepper`` (no optimizer, no backward pass);
    :meth:`push_table` keeps the collector's policy in step with the objective's.

    Keyword Args:
        collector (BaseCollector): a TorchRL collector running the objective's ``actor_network``
            (or a copy of it).
        total_frames (int): frame budget.
        loss_module: the objective; its ``actor_network`` holds the table.
        optimization_stepper (OptimizationStepper): makes the update of a batch.
        logger (Logger, optional): a TorchRL logger.
        progress_bar (bool): show a tqdm progress bar. Default: True.
        seed (int, optional): seeds torch, numpy and the collector.
        log_interval (int): frames between two writes of a metric to the logger. Default: 0
            (every batch).
        **trainer_kwargs: further arguments of TorchRL's ``Trainer`` (its checkpointing).
    """

    def __init__(
        self,
        *,
        collector: BaseCollector,
        total_frames: int,
        loss_module,
        optimization_stepper: OptimizationStepper,
        logger: Logger | None = None,
        progress_bar: bool = True,
        seed: int | None = None,
        log_interval: int = 0,
        **trainer_kwargs,
    ) -> None:
        if isinstance(total_frames, bool) or not isinstance(total_frames, int) or total_frames < 1:
            raise ValueError(f"total_frames must be a positive integer, got {total_frames!r}.")
        super().__init__(
            collector=collector,
            total_frames=total_frames,
            frame_skip=1,
            optim_steps_per_batch=1,
            loss_module=loss_module,
            optimizer=None,
            optimization_stepper=optimization_stepper,
            logger=logger,
            progress_bar=progress_bar,
            seed=seed,
            log_interval=log_interval,
            **trainer_kwargs,
        )

    #: what the run is (plain values), saved in its checkpoints and checked on resume
    checkpoint_run: dict = {}

    def _save_trainer(self) -> None:
        """Saves to ``save_trainer_file`` in this project's checkpoint format (no pickle on the
        way back; :mod:`~erpo_torchrl.trainers.checkpoint`), not TorchRL's."""
        save_checkpoint(self, self.save_trainer_file, run=self.checkpoint_run)

    def load_from_file(self, file: str | pathlib.Path, **kwargs) -> TableTrainer:
        """Restores the run from the checkpoint directory ``file``
        (:func:`~erpo_torchrl.trainers.checkpoint.load_checkpoint`; no pickle is read).

        Raises:
            CheckpointError: a checkpoint that cannot be read or is of another run, named.
        """
        if kwargs:
            raise TypeError(f"load_from_file takes no options here, got {sorted(kwargs)}.")
        load_checkpoint(self, file, run=self.checkpoint_run)
        # TorchRL's progress bar starts at 0 when training starts: move it to where the run is
        self.register_op("setup", self._progress_from_checkpoint)
        return self

    def _progress_from_checkpoint(self) -> None:
        bar = getattr(self, "_pbar", None)
        if bar is not None and bar.n < self.collected_frames:
            bar.update(self.collected_frames - bar.n)

    def push_table(self, *, weight_update_map: dict[str, str] | None = None) -> None:
        """Has the policy's table pushed to the collector after every batch, by TorchRL's
        :class:`~torchrl.trainers.UpdateWeights` (also once before the first batch, so that
        workers in other processes start from the trainer's table).

        A collector in this process that runs the objective's own policy module sees every
        update as it happens: nothing is pushed to it.

        Args:
            weight_update_map (dict, optional): for collectors configured with weight sync
                schemes, the map from scheme destinations to trainer paths, as in TorchRL's
                on-policy trainers. Default ``{"policy": "loss_module.actor_network"}``.
        """
        collector, actor_network = self.collector, self.loss_module.actor_network
        schemes = compat.weight_sync_schemes(collector)
        if getattr(collector, "policy", None) is actor_network and not schemes:
            return  # the collector acts with the very table the objective updates
        if schemes:
            update_weights = UpdateWeights(
                collector,
                1,
                weight_update_map=weight_update_map or {"policy": "loss_module.actor_network"},
                trainer=self,
            )
        else:
            update_weights = UpdateWeights(
                collector, 1, policy_weights_getter=partial(TensorDict.from_module, actor_network)
            )
        self.register_op("post_steps", update_weights)
        # workers in other processes hold a copy of the policy: start them from our table
        self.register_op("setup", update_weights)


class ERPOTrainer(TableTrainer):
    """The ERPO trainer, beside TorchRL's PPOTrainer, DQNTrainer and A2CTrainer.

    Each collected batch goes to :class:`~erpo_torchrl.objectives.ERPOLoss` once (through
    :class:`ERPOOptimizationStepper`), then the policy's table (``pi_star``, ``pi_new``, ``w``)
    is pushed to the collector (:meth:`TableTrainer.push_table`). Training ends on the
    objective's stopping rule or when ``total_frames`` are collected.

    Keyword Args:
        collector (BaseCollector): a TorchRL collector running the objective's ``actor_network``
            (or a copy of it) on the new environment.
        total_frames (int): frame budget.
        loss_module (ERPOLoss): the objective.
        logger (Logger, optional): a TorchRL logger (``CSVLogger``, ``TensorboardLogger``, ...).
        progress_bar (bool): show a tqdm progress bar. Default: True.
        seed (int, optional): seeds torch, numpy and the collector.
        log_interval (int): frames between two writes of a metric to the logger. Default: 0
            (every batch).
        save_trainer_file (str or Path, optional): the checkpoint directory: the trainer saves
            its whole state there every ``save_trainer_interval`` frames and at the end, in this
            project's format (:mod:`~erpo_torchrl.trainers.checkpoint`), and
            :meth:`TableTrainer.load_from_file` resumes from it.
        save_trainer_interval (int): frames between two saves. Default: 10,000.
        weight_update_map (dict, optional): for collectors configured with weight sync schemes,
            see :meth:`TableTrainer.push_table`.
        hooks (list, optional): more trainer hooks, each with a ``register(trainer)`` method
            (e.g. :class:`~erpo_torchrl.trainers.ExactEvaluation`).

    Examples:
        >>> import erpo_torchrl  # registers erpo/FrozenLake-L<k>-v0
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import GymEnv
        >>> from erpo_torchrl.envs import base_policy
        >>> from erpo_torchrl.modules import TabularPolicy
        >>> from erpo_torchrl.objectives import ERPOLoss
        >>> from erpo_torchrl.trainers import ERPOTrainer
        >>> env_id = "erpo/FrozenLake-L1-v0"
        >>> policy = TabularPolicy.from_env(GymEnv(env_id), pi_star=base_policy(env_id), w=0.2)
        >>> collector = Collector(lambda: GymEnv(env_id), policy, frames_per_batch=200,
        ...                       total_frames=2_000)
        >>> trainer = ERPOTrainer(collector=collector, total_frames=2_000,
        ...                       loss_module=ERPOLoss(policy), progress_bar=False, seed=0)
        >>> trainer.train()
        >>> int(trainer.loss_module.updates) > 0
        True
    """

    def __init__(
        self,
        *,
        collector: BaseCollector,
        total_frames: int,
        loss_module: ERPOLoss,
        logger: Logger | None = None,
        progress_bar: bool = True,
        seed: int | None = None,
        log_interval: int = 0,
        save_trainer_file: str | pathlib.Path | None = None,
        save_trainer_interval: int = 10_000,
        weight_update_map: dict[str, str] | None = None,
        hooks: list[Any] | None = None,
    ) -> None:
        if not isinstance(loss_module, ERPOLoss):
            raise TypeError(f"loss_module must be an ERPOLoss, got {type(loss_module).__name__}.")
        super().__init__(
            collector=collector,
            total_frames=total_frames,
            loss_module=loss_module,
            optimization_stepper=ERPOOptimizationStepper(),
            logger=logger,
            progress_bar=progress_bar,
            seed=seed,
            log_interval=log_interval,
            save_trainer_file=save_trainer_file,
            save_trainer_interval=save_trainer_interval,
        )
        self.push_table(weight_update_map=weight_update_map)
        self.register_op("pre_steps_log", self._log_batch_reward)
        for hook in hooks or ():
            hook.register(self)

    def train(self) -> None:
        """TorchRL's training loop, run under ``torch.inference_mode``.

        Nothing in an ERPO run needs autograd, and outside it every one of the many small
        tensor operations of a step (the collector's, the env's, the policy's) and of an update
        costs less. The tensors a batch holds are then inference tensors; the policy's table and
        the objective's buffers stay ordinary tensors.
        """
        with torch.inference_mode():
            super().train()

    @staticmethod
    def _log_batch_reward(batch: TensorDictBase) -> dict[str, float]:
        done = batch.get(("next", "done"))
        return {
            "reward": batch.get(("next", "reward")).float().mean().item(),
            "episodes_done": int(done.sum()),
        }

    @property
    def policy(self):
        """The trained :class:`~erpo_torchrl.modules.TabularPolicy`."""
        return self.loss_module.actor_network
