"""The main job: adapt the base policy of a family to one of its levels with ERPO.

:func:`adapt` is made of small building blocks, each usable on its own and shared with the Hydra
nodes of :mod:`erpo_torchrl.hydra_configs` (so that ``erpo train`` and ``trainers/erpo/train.py``
build the very same objects): the env, base policy and collector builders of
:mod:`erpo_torchrl.builders`, :func:`make_policy`, :func:`make_loss`, :func:`make_trainer`, and
:func:`build_run`, which wires them into an :class:`ERPORun`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger

from erpo_torchrl import compat
from erpo_torchrl.builders import (
    BACKENDS,
    EnvMaker,
    WorkerError,
    make_base_policy,
    make_erpo_collector,
    resolve_level,
)
from erpo_torchrl.options import ERPOConfig, check_seed, default_config
from erpo_torchrl.envs import tabular_model
from erpo_torchrl.envs.registry import LevelSpec
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.modules.tabular_policy import discrete_encoding
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.run_logs import truncate_logs
from erpo_torchrl.run_result import RunResult, exact_returns
from erpo_torchrl.tabular import (
    TabularModel,
    greedy_policy,
    save_table,
    table_sha256,
)
from erpo_torchrl.tabular.tables import DEPLOY_NOTE
from erpo_torchrl.trainers import ERPOTrainer, ExactEvaluation
from erpo_torchrl.trainers.checkpoint import (
    DirectoryLock,
    StopOnSignals,
    checked_checkpoint_dir,
    checkpoint_frames,
    run_finished,
)
from erpo_torchrl.trainers.evaluation import (
    MONTE_CARLO_EPISODES,
    UNCAPPED_LIMIT,
    EpisodeEndWatch,
    episode_cap,
    monte_carlo_estimates,
)
from erpo_torchrl.trainers.curves import draw_learning_curve
from erpo_torchrl.watchdog import dead_workers, stop_collector, watch_collector

__all__ = [
    "CollectionSettings", "ERPORun", "RunIO", "adapt", "build_run", "make_loss", "make_policy",
    "make_trainer", "save_policy",
]

_log = logging.getLogger(__name__)

def make_policy(env: EnvBase, *, pi_star: torch.Tensor, w: float) -> TabularPolicy:
    """The ERPO training policy over ``env``'s states and actions (encodings from its specs)."""
    return TabularPolicy.from_env(env, pi_star=pi_star, w=w)


def make_loss(policy: TabularPolicy, *, config: ERPOConfig, gamma: float | None = None) -> ERPOLoss:
    """The ERPO objective of ``policy`` with the options of ``config`` and the discount ``gamma``
    (the env's; ``None`` keeps ERPOLoss's default)."""
    kwargs = config.loss_kwargs()
    if gamma is not None:
        kwargs["gamma"] = gamma
    return ERPOLoss(policy, **kwargs)


def make_trainer(
    *,
    collector: BaseCollector,
    loss: ERPOLoss,
    config: ERPOConfig,
    evaluation: ExactEvaluation | None = None,
    seed: int = 0,
    logger: Logger | None = None,
    checkpoint_path: str | Path | None = None,
    progress_bar: bool = False,
    **kwargs,
) -> ERPOTrainer:
    """The :class:`~erpo_torchrl.trainers.ERPOTrainer` of a run, with its exact evaluation hook
    (if any) registered; ``kwargs`` go to the trainer (``save_trainer_interval``, ...)."""
    return ERPOTrainer(
        collector=collector,
        total_frames=config.total_frames,
        loss_module=loss,
        logger=logger,
        progress_bar=progress_bar,
        seed=seed,
        save_trainer_file=checkpoint_path,
        hooks=[evaluation] if evaluation is not None else None,
        **kwargs,
    )


@dataclass
class ERPORun:
    """Everything of one ERPO run, built by :func:`build_run`; :meth:`train` runs it.

    ``model`` and ``evaluation`` are ``None`` for a gymnasium env without a tabular model: the
    run is then not evaluated exactly, and the returns of its result are Monte-Carlo estimates
    (``evaluation: "monte-carlo"``, with their standard errors; ``V*`` and ``converged`` are
    ``None``).
    """

    env_id: str
    backend: str
    seed: int
    config: ERPOConfig
    spec: LevelSpec | None
    model: TabularModel | None
    pi_star: torch.Tensor
    policy: TabularPolicy
    loss: ERPOLoss
    collector: BaseCollector
    evaluation: ExactEvaluation | None
    trainer: ERPOTrainer
    episode_watch: EpisodeEndWatch | None = None
    lock: DirectoryLock | None = None  # the claim on the checkpoint directory

    def train(self) -> dict:
        """Trains until the stopping rule, the frame budget or SIGINT/SIGTERM (the run then
        stops at the end of its batch and saves its checkpoint; ``stopped_by`` names the
        signal), then returns :meth:`result`."""
        start = time.perf_counter()
        dead = None
        watch = watch_collector(self.collector)  # a dead worker stops the run, where it waits
        try:
            with StopOnSignals(self.trainer), watch:
                if run_finished(self.trainer):  # resumed at its budget: nothing to do
                    self.collector.shutdown()
                else:
                    self.trainer.train()  # shuts the collector down at the end
        except BaseException as err:
            dead = dead_workers(self.collector, err, watch)
            if not dead:
                raise
            stop_collector(self.collector)  # its other workers (and a Ray it started) end too
        finally:
            if self.lock is not None:
                self.lock.release()
        if dead:  # raised out here: the error holds no frame of the collector
            kept = checkpoint_frames(self.trainer.save_trainer_file) if (
                self.trainer.save_trainer_file is not None) else None
            raise WorkerError(
                f"collector {', '.join(dead)} died mid-run; the run stopped at "
                f"{self.trainer.collected_frames} frames"
                + (f"; its last checkpoint ({kept} frames) is in {self.trainer.save_trainer_file}"
                   ": resume it" if kept is not None else "") + ".")
        return self.result(wall_s=time.perf_counter() - start)

    def result(self, *, wall_s: float) -> dict:
        """The result of :func:`adapt` (see there) for the run's state now: the dict of
        :meth:`run_result`.

        Raises:
            NoEpisodeEndedError: no episode ended in the run (a ``ValueError``).
        """
        return self.run_result(wall_s=wall_s).to_dict()

    def run_result(self, *, wall_s: float) -> RunResult:
        """The :class:`~erpo_torchrl.run_result.RunResult` of the run's state now (see
        :meth:`result`)."""
        if self.episode_watch is not None:
            self.episode_watch.check()
        trainer, loss, evaluation = self.trainer, self.loss, self.evaluation
        if evaluation is not None:
            returns = {**exact_returns(evaluation, frames=trainer.collected_frames,
                                       base_policy=self.pi_star), "evaluation": "exact"}
        else:
            returns = _monte_carlo_returns(self.env_id, self.policy, self.pi_star, loss.gamma,
                                           self.seed)
        level = self.spec
        return RunResult(
            env=self.env_id,
            algo="erpo",
            seed=self.seed,
            frames=int(trainer.collected_frames),
            wall_s=round(wall_s, 3),
            table_sha256=table_sha256(self.policy.training_policy()),
            updates=int(loss.updates),
            stopped_by=_stopped_by(trainer, loss),
            gamma=level.gamma if level is not None else loss.gamma,
            max_steps=level.max_steps if level is not None else episode_cap(self.env_id),
            backend=self.backend,
            config=vars(self.config),
            policy=self.policy,
            **returns,
        )


def _monte_carlo_returns(env_id: str, policy: TabularPolicy, pi_star: torch.Tensor,
                         gamma: float, seed: int) -> dict:
    """The :class:`~erpo_torchrl.run_result.RunResult` fields of a run on an env with no
    model: its returns estimated from
    :data:`~erpo_torchrl.trainers.evaluation.MONTE_CARLO_EPISODES` episodes each, with their
    standard errors (``estimates``); no ``V*``, so no convergence."""
    estimates = monte_carlo_estimates(
        env_id, {"final": policy.training_policy(), "greedy": policy.training_policy(),
                 "base": pi_star}, gamma=gamma, seed=seed, greedy=("greedy",))
    (final, final_err), (greedy, greedy_err), (base, base_err) = estimates.values()
    return {
        "frames_to_converge": None, "optimal_return": None, "converged": None,
        "final_return": final, "greedy_return": greedy, "min_greedy_return": None,
        "base_return": base, "evaluation": "monte-carlo",
        "estimates": {
            "final_return_stderr": final_err, "greedy_return_stderr": greedy_err,
            "base_return_stderr": base_err, "mc_episodes": MONTE_CARLO_EPISODES,
            "mc_max_steps": episode_cap(env_id) or UNCAPPED_LIMIT,
        },
    }


def save_policy(run: ERPORun, path: str | Path) -> Path:
    """Writes the adapted policy of ``run`` to ``path`` as plain tensors
    (:func:`~erpo_torchrl.tabular.save_table`): ``"policy"``, the table the run reports
    (``w * pi_star + (1 - w) * pi_new``, whose digest is the result's ``table_sha256``), and
    ``"greedy"``, the one-hot table of its greedy policy (the policy to deploy, whose return is
    the result's ``greedy_return``), ``"pi_new"``, ``"pi_star"`` and ``"w"``, and ``"deploy"``,
    a note that says which to deploy (:data:`~erpo_torchrl.tabular.tables.DEPLOY_NOTE`).
    ``erpo eval --policy`` and ``--base-policy`` read ``"policy"``."""
    policy = run.policy
    table = policy.training_policy()
    # the greedy policy the run judged: of the loss's reported table where it has one
    reported = getattr(run.loss, "reported_policy", None)
    source = reported() if callable(reported) else table
    return save_table(path, table, greedy=greedy_policy(source.detach().to(table.dtype)),
                      pi_new=policy.pi_new, pi_star=policy.pi_star, w=policy.w,
                      deploy=DEPLOY_NOTE)


def _stopped_by(trainer: ERPOTrainer, loss: ERPOLoss) -> str:
    """What ended a run: ``"stopping rule"``, ``"exact optimum reached"``, ``"stable at the
    optimum"``, ``"SIGINT"`` or
    ``"SIGTERM"`` (:class:`~erpo_torchrl.trainers.checkpoint.StopOnSignals`) or
    ``"frame budget"``."""
    if loss.should_stop:
        return "stopping rule"
    reason = compat.stop_reason(trainer)
    if reason in (ExactEvaluation.STOP_REASON, ExactEvaluation.STABLE_REASON,
                  *StopOnSignals.SIGNALS):
        return reason
    return "frame budget"


@dataclass(frozen=True, kw_only=True)
class RunIO:
    """What a run writes and shows, as :func:`build_run` takes it.

    Attributes:
        logger: the TorchRL logger of the training metrics (``None``: none).
        checkpoint_path: the checkpoint directory (``None``: no checkpoint).
        resume: continue the run of the checkpoint in ``checkpoint_path``.
        progress_bar: show a progress bar.
    """

    logger: Logger | None = None
    checkpoint_path: str | Path | None = None
    resume: bool = False
    progress_bar: bool = False


@dataclass(frozen=True, kw_only=True)
class CollectionSettings:
    """How a run collects its frames, as :func:`build_run` takes it
    (:func:`~erpo_torchrl.builders.make_erpo_collector`).

    Attributes:
        num_workers: collector processes, or Ray workers with a ``RayCollector``.
        collector_cls: the collector class (``None``: the default for ``num_workers``).
        collector_kwargs: more keyword arguments of the collector.
        ray_address: the Ray cluster of a ``RayCollector``.
    """

    num_workers: int = 1
    collector_cls: type[BaseCollector] | None = None
    collector_kwargs: dict[str, Any] | None = None
    ray_address: str | None = None


def build_run(
    env: EnvMaker,
    *,
    seed: int = 0,
    config: ERPOConfig | None = None,
    logger: Logger | None = None,
    num_workers: int = 1,
    checkpoint_path: str | Path | None = None,
    progress_bar: bool = False,
    pi_star: str | Path | torch.Tensor = "base",
    gamma: float | None = None,
    collector_cls: type[BaseCollector] | None = None,
    collector_kwargs: dict[str, Any] | None = None,
    trainer_kwargs: dict[str, Any] | None = None,
    resume: bool = False,
    stop_when_stable: int | None = None,
    ray_address: str | None = None,
) -> ERPORun:
    """Builds every object of an ERPO run on ``env`` from the building blocks of this module.

    Args:
        env (EnvMaker): the env; its ``num_envs`` should be ``config.num_envs``.

    Keyword Args:
        seed (int): seeds torch before the env is made, then the trainer. Default: 0.
        config (ERPOConfig, optional): defaults to the family's (``default_config``), or
            ``ERPOConfig()`` for a gymnasium env outside the families.
        logger (Logger, optional): a TorchRL logger.
        num_workers (int): collector processes (1: collect in this process), or Ray workers
            with ``collector_cls=RayCollector``. Default: 1.
        ray_address (str, optional): the Ray cluster of a ``RayCollector`` (``"auto"`` or
            ``HOST:PORT``); ``None`` starts a local one where Ray is not running
            (:func:`~erpo_torchrl.builders.make_ray_collector`).
        checkpoint_path (str or Path, optional): the checkpoint directory: the trainer saves its
            whole state there (:mod:`~erpo_torchrl.trainers.checkpoint`). One that holds a
            checkpoint already is refused unless ``resume``.
        resume (bool): continue the run of the checkpoint in ``checkpoint_path``: the same
            env, base policy and settings (``config.total_frames`` may differ). On the tabular
            backend with one collector process the resumed run ends with exactly the table of
            an uninterrupted one. Default: False.
        stop_when_stable (int, optional): stop once the greedy policy has stayed converged for
            this many frames (:class:`~erpo_torchrl.trainers.ExactEvaluation`). Default: never.
        progress_bar (bool): show a progress bar. Default: False.
        pi_star: the base policy, see :func:`make_base_policy`. Default: ``"base"``.
        gamma (float, optional): the fitness discount; ``None`` is the level's discount (or
            ERPOLoss's default for a gymnasium env outside the families).
        collector_cls (type, optional): see :func:`make_erpo_collector`.
        collector_kwargs (dict, optional): more keyword arguments of the collector.
        trainer_kwargs (dict, optional): more keyword arguments of the trainer.

    Without a tabular model (a gymnasium env outside the families) there is no exact
    evaluation: a warning says so, and the run's returns are Monte-Carlo estimates. The
    keywords stay flat here, as :func:`adapt` and the Hydra nodes give them; the builders of
    the run take them grouped, as a :class:`RunIO` and a :class:`CollectionSettings`.
    """
    check_seed(seed)
    spec = env.spec
    config = _checked_config(config, spec)
    io = RunIO(logger=logger, checkpoint_path=checkpoint_path, resume=resume,
               progress_bar=progress_bar)
    collection = CollectionSettings(num_workers=num_workers, collector_cls=collector_cls,
                                    collector_kwargs=collector_kwargs, ray_address=ray_address)
    if config.explorers and (num_workers > 1 or collector_cls is not None and
                             collector_cls.__name__ == "RayCollector"):
        # the workers' copies of the policy hold no exploring table: they would sample the
        # mixture on every copy, silently
        raise ValueError(f"explorers={config.explorers} needs the collector in this process "
                         f"(num_workers=1, not Ray), got num_workers={num_workers}.")
    lock = DirectoryLock(checkpoint_path) if checkpoint_path is not None else None
    try:
        saved_frames = checked_checkpoint_dir(checkpoint_path, resume)
        return _assemble_run(env, spec, seed=seed, config=config, io=io, collection=collection,
                             pi_star=pi_star, gamma=gamma, trainer_kwargs=trainer_kwargs or {},
                             stop_when_stable=stop_when_stable, saved_frames=saved_frames,
                             lock=lock)
    except BaseException:  # the directory is not left claimed by a run never built
        if lock is not None:
            lock.release()
        raise


def _checked_config(config: ERPOConfig | None, spec: LevelSpec | None) -> ERPOConfig:
    """``config``, by default the family's (``ERPOConfig()`` outside the families), checked to
    hold at least one batch."""
    if config is None:
        config = default_config(spec.family) if spec is not None else ERPOConfig()
    if config.total_frames < config.frames_per_batch:
        raise ValueError(
            f"total_frames={config.total_frames} is less than one batch (frames_per_batch="
            f"{config.frames_per_batch}): give at least {config.frames_per_batch} frames."
        )
    return config


def _assemble_run(env: EnvMaker, spec: LevelSpec | None, *, seed: int, config: ERPOConfig,
                  io: RunIO, collection: CollectionSettings, pi_star, gamma: float | None,
                  trainer_kwargs: dict[str, Any], stop_when_stable: int | None,
                  saved_frames: int | None, lock: DirectoryLock | None) -> ERPORun:
    """The objects of :func:`build_run`, wired together, once its settings are checked."""
    model = tabular_model(env.env_id) if spec is not None else None
    if gamma is None and spec is not None:
        gamma = spec.gamma
    torch_env, pi_star = _env_and_base_policy(env, model, pi_star, seed=seed)
    policy = make_policy(torch_env, pi_star=pi_star, w=config.w)
    loss = make_loss(policy, config=config, gamma=gamma)
    collector = make_erpo_collector(
        env, policy, config.frames_per_batch, num_workers=collection.num_workers, env=torch_env,
        collector_cls=collection.collector_cls, ray_address=collection.ray_address,
        **(collection.collector_kwargs or {}),
    )
    evaluation = None if model is None else ExactEvaluation(
        model, policy.training_policy, loss.reported_policy, interval=config.eval_interval,
        stop_at_optimum=config.stop_at_optimum, stop_when_stable=stop_when_stable,
    )
    trainer = make_trainer(
        collector=collector, loss=loss, config=config, evaluation=evaluation, seed=seed,
        logger=io.logger, checkpoint_path=io.checkpoint_path, progress_bar=io.progress_bar,
        **trainer_kwargs,
    )
    episode_watch = _episode_watch(trainer, env, spec, config, has_model=model is not None)
    trainer.checkpoint_run = {
        "env": env.env_id, "algo": "erpo", "table": list(pi_star.shape), "backend": env.backend,
        "num_envs": env.num_envs, "num_workers": collection.num_workers, "seed": seed,
        "pi_star_sha256": table_sha256(pi_star), "gamma": loss.gamma, "config": vars(config),
    }
    if io.resume:
        trainer.load_from_file(io.checkpoint_path)
        if io.logger is not None:
            truncate_logs(io.logger, saved_frames)  # the rows logged after the checkpoint go
    elif io.logger is not None and io.checkpoint_path is not None:
        truncate_logs(io.logger, None)  # of a run killed before its first checkpoint: all go
    return ERPORun(
        env_id=env.env_id, backend=env.backend, seed=seed, config=config, spec=spec, model=model,
        pi_star=pi_star, policy=policy, loss=loss, collector=collector, evaluation=evaluation,
        trainer=trainer, episode_watch=episode_watch, lock=lock,
    )


def _env_and_base_policy(env: EnvMaker, model: TabularModel | None, source,
                         *, seed: int) -> tuple[EnvBase, torch.Tensor]:
    """The run's TorchRL env (made after seeding torch with ``seed``) and its base policy
    from ``source`` (:func:`~erpo_torchrl.builders.make_base_policy`), sized by the model, or
    by the env's specs for an env with no model (which a warning names)."""
    pi_star = None
    if model is not None:
        pi_star = make_base_policy(
            source, env_id=env.env_id, n_states=model.n_states, n_actions=model.n_actions
        )
    torch.manual_seed(seed)
    torch_env = env()
    if model is None:
        _log.warning(
            "%s has no tabular model: exact evaluation skipped (no V*; the result's returns "
            "are Monte-Carlo estimates); only the training metrics are logged.",
            env.env_id,
        )
        n_states, _ = discrete_encoding(
            torch_env.observation_spec_unbatched["observation"], "observation"
        )
        n_actions, _ = discrete_encoding(torch_env.action_spec_unbatched, "action")
        pi_star = make_base_policy(
            source, env_id=env.env_id, n_states=n_states, n_actions=n_actions
        )
    return torch_env, pi_star


def _episode_watch(trainer: ERPOTrainer, env: EnvMaker, spec: LevelSpec | None,
                   config: ERPOConfig, *, has_model: bool) -> EpisodeEndWatch | None:
    """The watch registered on ``trainer`` that raises if the episodes never end: mid-run
    with no cap, at the end for a cap too long; ``None`` where none is needed."""
    # the paper's credit learns from whole episodes, a Monte-Carlo evaluation needs them to
    # end; the model's credit with an exact evaluation needs neither
    if config.credit != "episode" and has_model:
        return None
    cap = spec.max_steps if spec is not None else episode_cap(env.env_id)
    episode_watch = EpisodeEndWatch(limit=UNCAPPED_LIMIT if cap is None else cap + 1, cap=cap)
    episode_watch.register(trainer)
    return episode_watch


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
    collector_cls: type[BaseCollector] | None = None,
    pi_star: str | Path | torch.Tensor = "base",
    policy_path: str | Path | None = None,
    curve_path: str | Path | None = None,
    gamma: float | None = None,
    resume: bool = False,
    stop_when_stable: int | None = None,
    ray_address: str | None = None,
) -> dict:
    """Adapts a base policy to ``env_id``: by default its family's (value iteration on level 0),
    or ``pi_star`` (see :func:`~erpo_torchrl.builders.make_base_policy`: a table or a table
    file, as for a user's env registered with :func:`~erpo_torchrl.envs.register_gym_env`).

    Collection runs through a TorchRL collector (:class:`~erpo_torchrl.collectors.TabularCollector`,
    TorchRL's ``Collector`` with the tabular backend's steps fused, or ``collector_cls``;
    ``MultiSyncCollector`` with ``num_workers > 1``; TorchRL's ``RayCollector`` for
    ``num_workers`` Ray workers, on the cluster at ``ray_address`` if given) over
    ``config.num_envs`` copies of the level: the batched :class:`~erpo_torchrl.envs.tabular_env.TabularEnv` simulating its exact model
    (``backend="tabular"``), or ``GymEnv`` over the gymnasium env (``backend="gym"``, copies in a
    ``SerialEnv``). Every number of the result is computed exactly on the level's tabular model.
    The run is :func:`build_run` on :meth:`EnvMaker.for_env`, then :meth:`ERPORun.train`;
    ``gamma`` is its discount, ``None`` the level's (0.99 for an env with no model);
    ``resume`` continues the run of the checkpoint in ``checkpoint_path`` and
    ``stop_when_stable`` ends it once its greedy policy has stayed optimal that many frames
    (see :func:`build_run`).

    Returns:
        The dict of the run's :class:`~erpo_torchrl.run_result.RunResult` (the fields of every
        baseline's result too), with ``env``, ``algo``, ``seed``, ``frames``,
        ``frames_to_converge``, ``wall_s``,
        ``final_return`` (the training policy), ``greedy_return`` (its greedy policy),
        ``optimal_return`` (V*), ``base_return`` (the base policy), ``converged``, ``updates``,
        ``table_sha256`` (the digest of the training policy's table), ``stopped_by``, ``config``,
        ``curve`` (the exact evaluations: ``frames``, ``return``, ``greedy_return``; not
        printed by ``erpo train``) and ``policy`` (the adapted TabularPolicy); with
        ``policy_path``, also ``policy_path``,
        where the adapted table was written (:func:`save_policy`), and with ``curve_path``,
        ``curve_path``, the PNG of the exact returns against the frames
        (:func:`~erpo_torchrl.trainers.curves.draw_learning_curve`).

    Examples:
        >>> from erpo_torchrl.options import ERPOConfig
        >>> from erpo_torchrl.run import adapt
        >>> result = adapt("erpo/FrozenLake-L1-v0", config=ERPOConfig(total_frames=1_000))
        >>> result["frames"] >= 1_000, result["optimal_return"] > result["base_return"]
        (True, True)
    """
    level = resolve_level(env_id)  # None: a gymnasium id with no model
    config = config if config is not None else default_config(level.family if level else None)
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive integer, got {num_workers!r}.")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    env = EnvMaker.for_env(env_id, backend=backend, num_envs=config.num_envs, level=level)
    run = build_run(
        env, seed=seed, config=config, logger=logger, num_workers=num_workers,
        checkpoint_path=checkpoint_path, progress_bar=progress_bar, collector_cls=collector_cls,
        pi_star=pi_star, gamma=gamma, resume=resume, stop_when_stable=stop_when_stable,
        ray_address=ray_address,
    )
    result = run.train()
    _add_written_files(result, run, policy_path=policy_path, curve_path=curve_path)
    return result


def _add_written_files(result: dict, run: ERPORun, *, policy_path: str | Path | None,
                       curve_path: str | Path | None) -> None:
    """Writes the adapted table to ``policy_path`` and the learning curve to ``curve_path``
    (where given) and adds their paths to ``result`` (``curve_path`` ``None``: no exact
    evaluation to draw)."""
    if policy_path is not None:
        result["policy_path"] = str(save_policy(run, policy_path))
    if curve_path is not None:
        result["curve_path"] = None if run.evaluation is None else str(draw_learning_curve(
            run.evaluation.history, curve_path, optimal_return=result["optimal_return"],
            base_return=result["base_return"], title=f"{run.env_id}, seed {run.seed}",
        ))
