"""Hydra nodes of ERPO: the policy (``model: tabular_policy``), the objective (``loss: erpo``,
its fields derived from the schema of :mod:`erpo_torchrl.options`) and the trainer
(``trainer: erpo``), which builds the run with :func:`erpo_torchrl.run.build_run`."""

from __future__ import annotations

import dataclasses
import functools
import sys
from dataclasses import dataclass
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf

from hydra.utils import get_class, to_absolute_path
from torchrl.collectors import BaseCollector, Collector
from torchrl.trainers.algorithms.configs import collectors as _torchrl_collectors
from torchrl.trainers.algorithms.configs.common import ConfigBase
from torchrl.trainers.algorithms.configs.trainers import TrainerConfig

from erpo_torchrl.builders import EnvMaker, make_base_policy
from erpo_torchrl.collectors import TabularCollector
from erpo_torchrl.hydra_configs.envs import family_defaults
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.modules.tabular_policy import discrete_encoding
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.options import ERPOConfig, options
from erpo_torchrl.run import ERPORun, build_run, make_loss, make_policy
from erpo_torchrl.trainers.erpo import ERPOTrainer

__all__ = [
    "ERPOLossConfig",
    "ERPOTrainerConfig",
    "RayCollectorConfig",
    "make_erpo_loss",
    "make_erpo_run",
    "make_erpo_trainer",
    "make_tabular_policy",
    "TabularPolicyConfig",
]

_MODULE = __name__


@dataclass
class TabularPolicyConfig(ConfigBase):
    """The settings of the ERPO training policy (``model: tabular_policy``), a
    :class:`~erpo_torchrl.modules.TabularPolicy` over the trainer's env: plain settings, which
    the trainer reads (:func:`make_tabular_policy` builds the policy from them).

    Attributes:
        w: initial weight of the base policy in the training policy; ``None`` is the family's
            default.
        pi_star: the base policy: ``"base"`` (the family's level-0 optimum by value iteration;
            registered levels only), ``"uniform"``, or the path of a ``[n_states, n_actions]``
            table saved with ``torch.save`` (or a ``.npy`` file). Default: ``"base"``.
    """

    w: float | None = None
    pi_star: str = "base"


def _pi_star_source(pi_star: str) -> str:
    return pi_star if pi_star in ("base", "uniform") else to_absolute_path(str(pi_star))


def make_tabular_policy(
    create_env_fn: EnvMaker, *, w: float | None = None, pi_star: str = "base"
) -> TabularPolicy:
    """The tabular policy over an env's states and actions from the settings of
    :class:`TabularPolicyConfig`, built as :func:`~erpo_torchrl.run.build_run` builds it.

    Examples:
        >>> from hydra.utils import instantiate
        >>> from erpo_torchrl.hydra_configs import ERPOEnvConfig, make_tabular_policy
        >>> make_env = instantiate(ERPOEnvConfig(family="FrozenLake", level=1, num_envs=1))
        >>> policy = make_tabular_policy(make_env, w=0.5)
        >>> policy.n_states, policy.n_actions, float(policy.w)
        (100, 4, 0.5)
    """
    env = create_env_fn()
    obs_spec = env.observation_spec_unbatched["observation"]
    n_states, _ = discrete_encoding(obs_spec, "observation")
    n_actions, _ = discrete_encoding(env.action_spec_unbatched, "action")
    table = make_base_policy(
        _pi_star_source(pi_star),
        env_id=create_env_fn.env_id,
        n_states=n_states,
        n_actions=n_actions,
    )
    w = w if w is not None else family_defaults(create_env_fn).w
    return make_policy(env, pi_star=table, w=w)


@dataclass
class ERPOLossConfig(ConfigBase):
    """The settings of the ERPO objective (``loss: erpo``),
    :class:`~erpo_torchrl.objectives.ERPOLoss`: plain settings, which the trainer reads
    (:func:`make_erpo_loss` builds the loss from them).

    A field per option of the schema whose node is ``loss`` (:class:`~erpo_torchrl.options.
    ERPOConfig` says what each does), written out from it by ``scripts/write_option_code.py``;
    ``None`` is the family's default. ``gamma`` is the fitness discount, ``None`` the level's
    (the exact evaluation always uses the level's).
    """

    # <generated loss node fields>
    credit: Optional[str] = None
    selection: Optional[str] = None
    alpha: Optional[float] = None
    nu: Optional[float] = None
    epsilon: Optional[float] = None
    delta: Optional[float] = None
    min_prob: Optional[float] = None
    stopping: Optional[str] = None
    window: Optional[int] = None
    patience: Optional[int] = None
    episodes_per_batch: Optional[int] = None
    counting: Optional[str] = None
    fitness_transform: Optional[str] = None
    alpha_scope: Optional[str] = None
    max_pending_steps: Optional[int] = None
    eta: Optional[float] = None
    sweeps: Optional[int] = None
    confidence: Optional[float] = None
    safe_report: Optional[float] = None
    optimism: Optional[float] = None
    replan: Optional[str] = None
    behaviour: Optional[str] = None
    bonus: Optional[float] = None
    exploration: Optional[float] = None
    exploration_states: Optional[str] = None
    planner_ties: Optional[str] = None
    explorers: Optional[int] = None
    prior: Optional[float] = None
    # </generated loss node fields>
    gamma: Optional[float] = None

    def __post_init__(self) -> None:
        super().__post_init__()


_LOSS_OPTIONS = tuple(o.name for o in options() if o.node == "loss")


def make_erpo_loss(
    actor_network: TabularPolicy,
    *,
    create_env_fn: EnvMaker | None = None,
    gamma: float | None = None,
    **options: Any,
) -> ERPOLoss:
    """The ERPO objective of a policy from the settings of :class:`ERPOLossConfig`, built as
    :func:`~erpo_torchrl.run.build_run` builds it.

    Args:
        actor_network (TabularPolicy): the policy to adapt.

    Keyword Args:
        create_env_fn (EnvMaker, optional): the env, whose family gives the defaults and
            whose level gives ``gamma``; without it, ``ERPOConfig()``'s defaults.
        gamma (float, optional): the fitness discount.
        **options: the other fields of :class:`ERPOLossConfig` (``None``: the default).
    """
    unknown = set(options) - set(_LOSS_OPTIONS)
    if unknown:
        raise TypeError(f"unknown ERPO loss options {sorted(unknown)}; allowed: {_LOSS_OPTIONS}.")
    defaults = family_defaults(create_env_fn) if create_env_fn is not None else ERPOConfig()
    config = defaults.replace(**options)
    if gamma is None and create_env_fn is not None and create_env_fn.spec is not None:
        gamma = create_env_fn.spec.gamma
    return make_loss(actor_network, config=config, gamma=gamma)




# the schema's options whose node is the trainer's (total_frames, eval_interval, ...), None: the
# family's default
@dataclass
class _TrainerOptions(TrainerConfig):
    """The schema's options whose node is the trainer (``None``: the family's default), written
    out from it by ``scripts/write_option_code.py``."""

    # <generated trainer node fields>
    total_frames: Optional[int] = None
    eval_interval: Optional[int] = None
    stop_at_optimum: Optional[bool] = None
    # </generated trainer node fields>


_TRAINER_OPTIONS = tuple(o.name for o in options() if o.node == "trainer")


@dataclass
class ERPOTrainerConfig(_TrainerOptions):
    """The ERPO trainer (``trainer: erpo``), :class:`~erpo_torchrl.trainers.ERPOTrainer`.

    Attributes:
        create_env_fn: the env node (``${env}``), an :class:`ERPOEnvConfig` or
            :class:`ERPOGymEnvConfig`.
        actor_network: the policy node (``${model}``), a :class:`TabularPolicyConfig`.
        loss_module: the objective node (``${loss}``), an :class:`ERPOLossConfig`.
        collector: a TorchRL collector node instantiated as a partial (``collector: sync``,
            ``multi_sync``, ``multi_async`` or ``ray`` (:class:`RayCollectorConfig`), with
            ``_partial_: true``). Its class (``sync``'s
            ``Collector`` runs as :class:`~erpo_torchrl.collectors.TabularCollector`, as in
            ``erpo train``: the same batches, fused on the tabular backend), ``num_workers`` and
            ``frames_per_batch`` (``None``: the family's default) are read;
            every other field that differs from TorchRL's default goes to the collector.
            ``create_env_fn`` must be the trainer's env or unset, ``policy`` unset (the
            collector runs the trainer's policy), and ``total_frames`` is ignored (the trainer
            counts).
        logger: a TorchRL logger (``logger: csv``, ``tensorboard``, ...) or ``None``.
        total_frames, eval_interval, stop_at_optimum: the options of the schema
            (:mod:`erpo_torchrl.options`) whose node is the trainer, a field each, derived from
            there; ``None``: the family's default.
        seed: seeds torch, then the trainer. Default: 0.
        progress_bar: show a progress bar; ``None``: when stderr is a terminal.
        save_trainer_file: the checkpoint directory (this project's format,
            :mod:`erpo_torchrl.trainers.checkpoint`; relative to the run's directory), or
            ``None``. One that holds a checkpoint is refused unless ``resume``.
        save_trainer_interval: frames between two checkpoints; ``None``: the trainer's default.
        resume: continue the run of the checkpoint in ``save_trainer_file``. Default: False.
        log_interval: frames between two writes of a metric; ``None``: the trainer's default.
    """

    create_env_fn: Any = None
    actor_network: Any = None
    loss_module: Any = None
    collector: Any = None
    logger: Any = None
    seed: int = 0
    progress_bar: bool | None = None
    save_trainer_file: str | None = None
    save_trainer_interval: int | None = None
    resume: bool = False
    log_interval: int | None = None
    _target_: str = f"{_MODULE}.make_erpo_trainer"

    def __post_init__(self) -> None:
        super().__post_init__()


@dataclass
class RayCollectorConfig(_torchrl_collectors.BaseCollectorConfig):
    """ERPO's collection on Ray workers (``collector: ray``): TorchRL's ``RayCollector`` as
    :func:`~erpo_torchrl.builders.make_ray_collector` builds it, as ``erpo train --collector
    ray`` does (TorchRL registers no Ray collector config of its own).

    Attributes:
        create_env_fn: the trainer's env (``${env}``) or unset.
        num_workers: Ray workers, one CPU each, a batched env in each. Default: 1.
        frames_per_batch: frames per batch, all workers together; ``None``: the family's
            default. A multiple of ``num_workers``.
        ray_address: the Ray cluster (``auto`` or ``HOST:PORT``); ``None``: a local cluster
            started for the run (or the Ray already running in the process).
        total_frames: ignored (the trainer counts).
    """

    create_env_fn: Any = None
    num_workers: int = 1
    frames_per_batch: Optional[int] = None
    ray_address: Optional[str] = None
    total_frames: int = -1
    _target_: str = "torchrl.collectors.distributed.RayCollector"
    _partial_: bool = True

    def __post_init__(self) -> None:
        pass


def _node_settings(node: Any, config: type, what: str) -> dict[str, Any]:
    """The settings of a plain node (``None``: none set), checked against the fields of its
    config class ``config``."""
    if node is None:
        return {}
    if dataclasses.is_dataclass(node) and isinstance(node, config):
        settings = dataclasses.asdict(node)
    elif isinstance(node, DictConfig):
        settings = OmegaConf.to_container(node, resolve=True)
    elif isinstance(node, dict):
        settings = dict(node)
    else:
        raise TypeError(f"{what} must be the settings of {config.__name__} (a dict, a config "
                        f"node or a {config.__name__}) or None, got {node!r}.")
    allowed = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(settings) - allowed)
    if unknown:
        raise TypeError(f"{what}: unknown settings {unknown}; allowed: {sorted(allowed)}.")
    return {name: value for name, value in settings.items() if value is not None}


def _collector_config_defaults(cls: type) -> dict[str, Any]:
    """The field defaults of TorchRL's config of collector class ``cls`` (``{}`` if none)."""
    configs = (
        _torchrl_collectors.CollectorConfig,
        _torchrl_collectors.MultiSyncCollectorConfig,
        _torchrl_collectors.MultiAsyncCollectorConfig,
        _torchrl_collectors.AsyncCollectorConfig,
        RayCollectorConfig,
    )
    for config in configs:
        if get_class(config._target_) is cls:
            return {
                f.name: f.default
                for f in dataclasses.fields(config)
                if f.default is not dataclasses.MISSING
            }
    return {}


def _collector_settings(collector: Any, env: EnvMaker) -> tuple[Any, int, Any, dict]:
    """``(collector class, num_workers, frames_per_batch, other keyword arguments)`` of a
    collector node instantiated as a partial."""
    if collector is None:
        return None, 1, None, {}
    if isinstance(collector, BaseCollector) or not isinstance(collector, functools.partial):
        raise TypeError(
            "trainer.collector must be a TorchRL collector config instantiated as a partial "
            "(_partial_: true), such as collector=sync or collector=multi_sync: ERPO builds the "
            f"collector around its own policy. Got {collector!r}."
        )
    cls, settings = collector.func, dict(collector.keywords)
    defaults = _collector_config_defaults(cls)
    create_env_fn = settings.pop("create_env_fn", None)
    if create_env_fn is not None and create_env_fn != env:
        raise ValueError(
            "collector.create_env_fn must be the trainer's env (${env}) or unset, got "
            f"{create_env_fn!r}."
        )
    for name in ("policy", "policy_factory"):
        if settings.pop(name, None) is not None:
            raise ValueError(
                f"collector.{name} must be unset: the collector runs the trainer's tabular policy."
            )
    settings.pop("total_frames", None)  # the trainer's frame budget counts
    frames_per_batch = settings.pop("frames_per_batch", None)
    num_workers = settings.pop("num_workers", None) or 1
    kwargs = {
        name: value
        for name, value in settings.items()
        if name not in defaults or value != defaults[name]
    }
    return cls, num_workers, frames_per_batch, kwargs


def make_erpo_run(
    *,
    create_env_fn: EnvMaker,
    actor_network: Any = None,
    loss_module: Any = None,
    collector: Any = None,
    logger: Any = None,
    seed: int = 0,
    progress_bar: bool | None = None,
    save_trainer_file: str | None = None,
    save_trainer_interval: int | None = None,
    resume: bool = False,
    log_interval: int | None = None,
    **run_options: Any,
) -> ERPORun:
    """The :class:`~erpo_torchrl.run.ERPORun` of instantiated config nodes (arguments as the
    fields of :class:`ERPOTrainerConfig`), built by :func:`~erpo_torchrl.run.build_run`.

    The hyperparameters are ``default_config(family)`` with every setting that is not ``None``
    replaced, so the run equals ``adapt`` (and ``erpo train``) with the same settings.
    """
    if not isinstance(create_env_fn, EnvMaker):
        raise TypeError(
            "trainer.create_env_fn must be an ERPO env (env=erpo_<family> or env=erpo_gym), got "
            f"{create_env_fn!r}."
        )
    env = create_env_fn
    unknown = sorted(set(run_options) - set(_TRAINER_OPTIONS))
    if unknown:
        raise TypeError(f"trainer: unknown settings {unknown}; the ERPO options of the trainer "
                        f"node: {list(_TRAINER_OPTIONS)}.")
    policy_settings = _node_settings(actor_network, TabularPolicyConfig, "trainer.actor_network")
    no_base_level = not env.has_model or env.spec.base_id is None
    if no_base_level and policy_settings.get("pi_star", "base") == "base":
        raise ValueError(
            f"{env.env_id!r} is not a level of an ERPO family, so it has no base policy: set "
            "model.pi_star=uniform, or model.pi_star=FILE (a [n_states, n_actions] table saved "
            "with torch.save, or a .npy file)."
        )
    loss_settings = _node_settings(loss_module, ERPOLossConfig, "trainer.loss_module")
    gamma = loss_settings.pop("gamma", None)
    collector_cls, num_workers, frames_per_batch, collector_kwargs = _collector_settings(
        collector, env
    )
    if collector_cls is Collector:
        collector_cls = TabularCollector  # erpo train's collector: the same batches, fused
    config = family_defaults(env).replace(
        **run_options,
        num_envs=env.num_envs,
        frames_per_batch=frames_per_batch,
        w=policy_settings.get("w"),
        **loss_settings,
    )
    trainer_kwargs = {
        name: value
        for name, value in (
            ("save_trainer_interval", save_trainer_interval),
            ("log_interval", log_interval),
        )
        if value is not None
    }
    return build_run(
        env,
        seed=seed,
        config=config,
        logger=logger,
        num_workers=num_workers,
        checkpoint_path=save_trainer_file,
        progress_bar=sys.stderr.isatty() if progress_bar is None else progress_bar,
        pi_star=_pi_star_source(policy_settings.get("pi_star", "base")),
        gamma=gamma,
        collector_cls=collector_cls,
        collector_kwargs=collector_kwargs,
        trainer_kwargs=trainer_kwargs,
        resume=resume,
    )


def make_erpo_trainer(**kwargs: Any) -> ERPOTrainer:
    """The ERPO trainer of instantiated config nodes (the target of :class:`ERPOTrainerConfig`;
    arguments as in :func:`make_erpo_run`).

    The trainer's ``erpo_run`` attribute is its :class:`~erpo_torchrl.run.ERPORun`, whose
    ``result(wall_s=...)`` after training is the result of ``adapt``.

    Examples:
        >>> from hydra.utils import instantiate
        >>> from erpo_torchrl.hydra_configs import ERPOEnvConfig, ERPOTrainerConfig
        >>> trainer = instantiate(ERPOTrainerConfig(
        ...     create_env_fn=ERPOEnvConfig(family="FrozenLake", level=1), total_frames=600,
        ...     progress_bar=False))
        >>> trainer.train()
        >>> trainer.erpo_run.result(wall_s=0.0)["frames"]
        600
    """
    run = make_erpo_run(**kwargs)
    run.trainer.erpo_run = run
    return run.trainer
