"""The run that every TorchRL-trained baseline shares: its options, env, evaluation and trainer.

PPO, A2C and DQN differ in their networks, losses and TorchRL trainers, tabular Q-learning in
its table and trainer; how a run reads its hyperparameters, builds the training env after
seeding, evaluates its policy exactly, builds and trains its trainer and reports the result is
the same for all of them, and is written once, in :class:`BaselineSetup`.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import torch
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger

from erpo_torchrl.baselines.common import (
    EnvFactory,
    check_level_size,
    evaluation_for,
    load_hparams,
    resolve_env_factory,
    train_and_report,
)
from erpo_torchrl.builders import BACKENDS
from erpo_torchrl.envs import get_level, tabular_model
from erpo_torchrl.tabular import TabularModel
from erpo_torchrl.trainers import ExactEvaluation

__all__ = ["BaselineSetup", "quiet_trainer_warnings"]


@contextmanager
def quiet_trainer_warnings() -> Iterator[None]:
    """Silences what TorchRL warns of while a trainer is built: ``"<Name>Trainer is an
    experimental feature"`` and the hook stages it plans to rename."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        warnings.simplefilter("ignore", FutureWarning)
        yield


@dataclass(frozen=True, kw_only=True)
class BaselineSetup:
    """The options of one baseline run, and the steps of set-up its algorithm shares with the
    others.

    Attributes:
        env_id: the level the policy is evaluated on (and trained on, unless ``make_env``).
        algo: the name reported in the result.
        seed: seeds torch, the networks and the collector.
        hparams: overrides of the algorithm's hyperparameter file (its keys only).
        logger: a TorchRL logger, or ``None``.
        backend: ``"tabular"`` (the batched env) or ``"gym"`` (``GymEnv``).
        progress_bar: show a progress bar.
        make_env: ``make_env(num_envs)`` builds the training env (PPO-DR's mixture of levels);
            by default ``num_envs`` copies of ``env_id`` on ``backend``.
        stop_when_converged: stop once the greedy policy is within 1% of ``V*`` (pretraining).
        stop_when_stable: stop once it has stayed there this many frames (a benchmark's cell).
        total_frames: the budget, instead of the file's ``total_frames``.

    Raises:
        ValueError: for an unknown ``backend``.

    Examples:
        >>> from erpo_torchrl.baselines.skeleton import BaselineSetup
        >>> run = BaselineSetup(env_id="erpo/FrozenLake-L1-v0", algo="a2c", total_frames=1000)
        >>> hp = run.load_hparams("a2c")
        >>> hp["total_frames"], hp["n_steps"]  # the budget given, the file's FrozenLake value
        (1000, 250)
        >>> env, model = run.build_env(hp["num_envs"])
        >>> env.batch_size, model.n_states
        (torch.Size([8]), 100)
    """

    env_id: str
    algo: str
    seed: int = 0
    hparams: dict | None = None
    logger: Logger | None = None
    backend: str = "tabular"
    progress_bar: bool = False
    make_env: EnvFactory | None = None
    stop_when_converged: bool = False
    stop_when_stable: int | None = None
    total_frames: int | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}.")

    def load_hparams(self, algo_file: str, *, variant: str | None = None) -> dict[str, Any]:
        """The hyperparameters of ``algo_file`` (a key of
        :data:`~erpo_torchrl.baselines.common.HPARAM_FILES`) for the level's family and
        ``variant``, with the run's overrides and budget."""
        family = get_level(self.env_id).family
        hparams = load_hparams(algo_file, family, variant=variant, overrides=self.hparams)
        if self.total_frames is not None:
            hparams["total_frames"] = self.total_frames
        return hparams

    def build_env(self, num_envs: int) -> tuple[EnvBase, TabularModel]:
        """The training env of ``num_envs`` copies and the level's tabular model.

        The model must have the size of the family's base level. Torch is seeded just before the
        env is built, so that the networks built next start from the seed.
        """
        model = tabular_model(self.env_id)
        check_level_size(self.env_id, model)
        make_env = resolve_env_factory(self.env_id, self.backend, self.make_env)
        torch.manual_seed(self.seed)
        return make_env(num_envs), model

    def evaluation(
        self, policy_table: Callable[[], torch.Tensor], *, eval_interval_frames: int,
        frames_per_batch: int
    ) -> ExactEvaluation:
        """The exact evaluation of ``policy_table()`` every ``eval_interval_frames`` frames
        (:func:`~erpo_torchrl.baselines.common.evaluation_for`), which stops the trainer at the
        optimum with ``stop_when_converged``."""
        return evaluation_for(
            self.env_id, policy_table, eval_interval_frames=eval_interval_frames,
            frames_per_batch=frames_per_batch, stop_at_optimum=self.stop_when_converged,
            stop_when_stable=self.stop_when_stable,
        )

    def train(
        self, trainer_cls: type, *, hparams: dict, evaluation: ExactEvaluation, update_counter,
        batch_process: Callable | None = None, **trainer_kwargs
    ) -> dict[str, Any]:
        """Builds one of TorchRL's trainers, trains it and returns the run's result.

        The trainer gets the settings every deep baseline shares (no frame skip, gradients
        clipped, every metric of every batch logged, the run's logger, progress bar and seed) and
        ``trainer_kwargs``; then ``batch_process`` (a ``"batch_process"`` op), ``update_counter``
        and ``evaluation`` are registered, in that order, and it is trained by :meth:`report`.

        Args:
            trainer_cls: e.g. TorchRL's ``PPOTrainer``.
            hparams: the run's hyperparameters, reported in the result.
            evaluation: the run's exact evaluation.
            update_counter: a hook counting the optimizer steps in ``updates``.
            batch_process: an op on every collected batch, if any.
            **trainer_kwargs: the algorithm's own arguments of ``trainer_cls``.
        """
        with quiet_trainer_warnings():
            trainer = trainer_cls(
                frame_skip=1, logger=self.logger, clip_grad_norm=True,
                progress_bar=self.progress_bar, seed=self.seed,
                log_interval=0,  # every metric of every batch
                **trainer_kwargs,
            )
        if batch_process is not None:
            trainer.register_op("batch_process", batch_process)
        for hook in (update_counter, evaluation):
            hook.register(trainer)
        return self.report(
            trainer, evaluation, hparams=hparams, updates=lambda: update_counter.updates
        )

    def report(
        self, trainer, evaluation: ExactEvaluation, *, hparams: dict, updates: Callable[[], int],
        **result_fields
    ) -> dict[str, Any]:
        """Trains ``trainer`` (its hooks registered) between an exact evaluation at frame 0 and
        the final one, and returns the result dict of
        :func:`~erpo_torchrl.baselines.common.make_result` for this run (``result_fields``: its
        further fields, e.g. ``pretrain_frames``)."""
        return train_and_report(
            trainer, evaluation, updates=updates, env_id=self.env_id, algo=self.algo,
            seed=self.seed, backend=self.backend, hparams=hparams, **result_fields,
        )
