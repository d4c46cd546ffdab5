"""Hydra configs of ERPO, registered in TorchRL's ConfigStore beside PPO, DQN and A2C.

Importing this module registers TorchRL's own configs (``torchrl.trainers.algorithms.configs``)
and ERPO's, in the same groups:

========== ============================================================================
group      names
========== ============================================================================
trainer    ``erpo`` (:class:`ERPOTrainerConfig`)
loss       ``erpo`` (:class:`ERPOLossConfig`)
model      ``tabular_policy`` (:class:`TabularPolicyConfig`)
env        ``erpo_<family>`` for every registered family, e.g. ``erpo_frozenlake``
           (:class:`ERPOEnvConfig`), and ``erpo_gym`` (:class:`ERPOGymEnvConfig`: any
           gymnasium id with discrete spaces)
trainer    ``baseline_ppo``, ``baseline_a2c``, ``baseline_dqn`` (:class:`PPOBaselineConfig`,
           :class:`A2CBaselineConfig`, :class:`DQNBaselineConfig`): the TorchRL baselines of
           ``erpo train --algo ppo|a2c|dqn``
========== ============================================================================

Collectors and loggers are TorchRL's own (``collector: sync``, ``multi_sync``, ...;
``logger: csv``, ``tensorboard``, ...). The hyperparameters are those of
:class:`~erpo_torchrl.configs.ERPOConfig`: a field left ``None`` takes the family's default
(:func:`~erpo_torchrl.configs.default_config`), so no default is written twice.

One code path: :func:`make_erpo_trainer` turns the instantiated nodes into the arguments of
:func:`erpo_torchrl.run.build_run`, the builder behind ``erpo train``
(:func:`erpo_torchrl.run.adapt`).
The model and loss nodes are partials; the trainer reads their settings, and called on their own
they build their object with the same building blocks (:func:`~erpo_torchrl.run.make_policy`,
:func:`~erpo_torchrl.run.make_loss`).

The baselines' trainer configs instantiate to a :class:`BaselineRun`, whose ``train()`` is
:func:`erpo_torchrl.baselines.train_baseline`, the function behind ``erpo train --algo``; their
hyperparameters left ``None`` take the value of the algorithm's hyperparameter file
(``erpo_torchrl/baselines/hparams/<algo>.yaml``) for the env's family.
:func:`train_from_config` is what every ``trainers/<algo>/train.py`` does with its config.

Examples:
    >>> from hydra.utils import instantiate
    >>> from erpo_torchrl.trainers.configs import ERPOEnvConfig
    >>> make_env = instantiate(ERPOEnvConfig(family="FrozenLake", level=2, num_envs=4))
    >>> make_env.env_id, make_env().batch_size
    ('erpo/FrozenLake-L2-v0', torch.Size([4]))
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from hydra.core.config_store import ConfigStore
from hydra.utils import get_class, instantiate, to_absolute_path
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from torchrl.collectors import BaseCollector, Collector
from torchrl.record.loggers import Logger

# registers TorchRL's configs (trainer: ppo, dqn, a2c, ...; collector; logger; ...)
from torchrl.trainers.algorithms.configs import collectors as _torchrl_collectors
from torchrl.trainers.algorithms.configs.common import ConfigBase
from torchrl.trainers.algorithms.configs.envs import EnvConfig
from torchrl.trainers.algorithms.configs.objectives import LossConfig
from torchrl.trainers.algorithms.configs.trainers import TrainerConfig

from erpo_torchrl.baselines import train_baseline
from erpo_torchrl.baselines.common import load_hparams
from erpo_torchrl.collectors import TabularCollector
from erpo_torchrl.configs import ERPOConfig, default_config
from erpo_torchrl.envs import get_level, level_ids, register_layout
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.modules.tabular_policy import discrete_encoding
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.builders import BACKENDS, EnvMaker, make_base_policy
from erpo_torchrl.run import ERPORun, build_run, make_loss, make_policy
from erpo_torchrl.trainers.erpo import ERPOTrainer

__all__ = [
    "A2CBaselineConfig",
    "BASELINE_ALGOS",
    "BaselineRun",
    "BaselineTrainerConfig",
    "DQNBaselineConfig",
    "ERPOEnvConfig",
    "ERPOGymEnvConfig",
    "ERPOLossConfig",
    "ERPOTrainerConfig",
    "PPOBaselineConfig",
    "TabularPolicyConfig",
    "baseline_config_name",
    "env_config_name",
    "families",
    "make_a2c_baseline",
    "make_baseline_run",
    "make_dqn_baseline",
    "make_erpo_env",
    "make_erpo_gym_env",
    "make_erpo_loss",
    "make_erpo_run",
    "make_erpo_trainer",
    "make_ppo_baseline",
    "make_tabular_policy",
    "register_configs",
    "run_name",
    "train_from_config",
]

_MODULE = __name__


# --------------------------------------------------------------------------------------------
# environments
# --------------------------------------------------------------------------------------------


def families() -> list[str]:
    """The registered environment families, in registration order."""
    return list(dict.fromkeys(get_level(i).family for i in level_ids() if get_level(i).level >= 0))


def env_config_name(family: str) -> str:
    """The name of a family's config in the ``env`` group: ``erpo_`` and the family in lower
    case (``FrozenLake`` -> ``erpo_frozenlake``, ``FrozenLakeSlippery`` ->
    ``erpo_frozenlakeslippery``)."""
    return f"erpo_{family.lower()}"


def _defaults(env: EnvMaker) -> ERPOConfig:
    """The default hyperparameters of an env's family (``ERPOConfig()`` outside the families)."""
    family = env.family
    return default_config(family) if family is not None else ERPOConfig()


@dataclass
class ERPOEnvConfig(EnvConfig):
    """A level of an ERPO environment family (``env: erpo_<family>``).

    Instantiates to an :class:`~erpo_torchrl.builders.EnvMaker`: a picklable maker of the TorchRL
    env (what TorchRL collectors take as ``create_env_fn``), which also tells the trainer the
    level (its exact model, base policy and discount).

    Attributes:
        family: the family, e.g. ``"FrozenLake"`` (``erpo envs`` lists them).
        level: the level, 0 (the base level) to 3. Default: 1.
        layout: a layout file of the family (same format and size as
            ``envs/<family>/L0.txt``), used instead of the level's layout; ``level`` is then
            ignored. Default: ``None``.
        backend: ``"tabular"`` (the batched env over the exact model) or ``"gym"``
            (``GymEnv``). Default: ``"tabular"``.
        num_envs: env copies stepped together; ``None`` is the family's default.
    """

    family: str = MISSING
    level: int = 1
    layout: str | None = None
    backend: str = "tabular"
    num_envs: int | None = None
    _target_: str = f"{_MODULE}.make_erpo_env"

    def __post_init__(self) -> None:
        super().__post_init__()


def make_erpo_env(
    *,
    family: str,
    level: int = 1,
    layout: str | None = None,
    backend: str = "tabular",
    num_envs: int | None = None,
) -> EnvMaker:
    """The env maker of a family's level (the target of :class:`ERPOEnvConfig`).

    Raises:
        ValueError: an unknown family or level, or a bad backend, naming what is allowed.
        FileNotFoundError: a layout file that does not exist.
    """
    known = families()
    if family not in known:
        raise ValueError(f"unknown family {family!r}; the families are: {', '.join(known)}.")
    ids = {get_level(i).level: i for i in level_ids() if get_level(i).family == family}
    if layout is not None:
        env_id = register_layout(ids[0], to_absolute_path(str(layout)))
    elif level in ids and level >= 0:
        env_id = ids[level]
    else:
        allowed = sorted(k for k in ids if k >= 0)
        raise ValueError(f"{family} has levels {allowed}, got level={level!r}.")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    if num_envs is None:
        num_envs = default_config(family).num_envs
    return EnvMaker.for_level(env_id, backend=backend, num_envs=num_envs)


@dataclass
class ERPOGymEnvConfig(EnvConfig):
    """Any gymnasium env with discrete observation and action spaces, by id (``env: erpo_gym``).

    An id of a registered level (``erpo/<Family>-L<k>-v0``) keeps its model and base policy.
    Any other env has no tabular model: ERPO then needs a base policy given to the model
    (``model.pi_star=uniform`` or a file), and the run is not evaluated exactly. An id of the
    form ``"module:Env-v0"`` imports ``module`` first (gymnasium's syntax), also in collector
    worker processes, so an env registered by a user's package works there too.

    Attributes:
        env_id: the gymnasium id, e.g. ``"FrozenLake-v1"`` or ``"my_pkg:MyEnv-v0"``.
        backend: ``"gym"`` (``GymEnv``), or ``"tabular"`` for a registered level. Default
            ``"gym"``.
        num_envs: env copies stepped together; ``None`` is the family's default (or
            ``ERPOConfig``'s outside the families).
    """

    env_id: str = MISSING
    backend: str = "gym"
    num_envs: int | None = None
    _target_: str = f"{_MODULE}.make_erpo_gym_env"

    def __post_init__(self) -> None:
        super().__post_init__()


def _check_discrete_spaces(env_id: str) -> None:
    try:
        env = gym.make(env_id)
    except gym.error.Error as err:
        raise ValueError(f"cannot make the gymnasium env {env_id!r}: {err}") from err
    try:
        spaces = {"observation": env.observation_space, "action": env.action_space}
    finally:
        env.close()
    bad = {
        name: space for name, space in spaces.items() if not isinstance(space, gym.spaces.Discrete)
    }
    if bad:
        found = ", ".join(f"{name} space {space}" for name, space in bad.items())
        raise ValueError(
            f"the gymnasium env {env_id!r} has {found}: ERPO keeps one row of action "
            "probabilities per state, so its observation and action spaces must both be "
            "gymnasium.spaces.Discrete."
        )


def make_erpo_gym_env(
    *, env_id: str, backend: str = "gym", num_envs: int | None = None
) -> EnvMaker:
    """The env maker of a gymnasium id (the target of :class:`ERPOGymEnvConfig`).

    Raises:
        ValueError: an id gymnasium cannot make, spaces that are not ``Discrete`` (naming
            them), or the tabular backend for an env without a tabular model.

    Examples:
        >>> from erpo_torchrl.trainers.configs import make_erpo_gym_env
        >>> make_erpo_gym_env(env_id="FrozenLake-v1", num_envs=1).has_model
        False
        >>> try:
        ...     make_erpo_gym_env(env_id="CartPole-v1")
        ... except ValueError as err:
        ...     print(str(err)[:50])
        the gymnasium env 'CartPole-v1' has observation sp
    """
    if env_id in level_ids():
        if num_envs is None:
            num_envs = default_config(get_level(env_id).family).num_envs
        return EnvMaker.for_level(env_id, backend=backend, num_envs=num_envs)
    _check_discrete_spaces(env_id)
    if num_envs is None:
        num_envs = ERPOConfig().num_envs
    return EnvMaker(env_id, backend=backend, num_envs=num_envs)


# --------------------------------------------------------------------------------------------
# policy and objective
# --------------------------------------------------------------------------------------------


@dataclass
class TabularPolicyConfig(ConfigBase):
    """The ERPO training policy (``model: tabular_policy``), a
    :class:`~erpo_torchrl.modules.TabularPolicy`; a partial that takes the env.

    Attributes:
        w: initial weight of the base policy in the training policy; ``None`` is the family's
            default.
        pi_star: the base policy: ``"base"`` (the family's level-0 optimum by value iteration;
            registered levels only), ``"uniform"``, or the path of a ``[n_states, n_actions]``
            table saved with ``torch.save`` (or a ``.npy`` file). Default: ``"base"``.
    """

    w: float | None = None
    pi_star: str = "base"
    _partial_: bool = True
    _target_: str = f"{_MODULE}.make_tabular_policy"

    def __post_init__(self) -> None:
        pass


def _pi_star_source(pi_star: str) -> str:
    return pi_star if pi_star in ("base", "uniform") else to_absolute_path(str(pi_star))


def make_tabular_policy(
    create_env_fn: EnvMaker, *, w: float | None = None, pi_star: str = "base"
) -> TabularPolicy:
    """The tabular policy over an env's states and actions (the target of
    :class:`TabularPolicyConfig`), built as :func:`~erpo_torchrl.run.build_run` builds it.

    Examples:
        >>> from hydra.utils import instantiate
        >>> from erpo_torchrl.trainers.configs import ERPOEnvConfig, TabularPolicyConfig
        >>> make_env = instantiate(ERPOEnvConfig(family="FrozenLake", level=1, num_envs=1))
        >>> policy = instantiate(TabularPolicyConfig(w=0.5))(make_env)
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
    w = w if w is not None else _defaults(create_env_fn).w
    return make_policy(env, pi_star=table, w=w)


@dataclass
class ERPOLossConfig(LossConfig):
    """The ERPO objective (``loss: erpo``), :class:`~erpo_torchrl.objectives.ERPOLoss`; a
    partial that takes the policy.

    Every field is an option of ``ERPOLoss`` (and of :class:`~erpo_torchrl.configs.ERPOConfig`);
    ``None`` is the family's default. ``gamma`` is the fitness discount, ``None`` the level's
    (the exact evaluation always uses the level's).
    """

    alpha: float | None = None
    nu: float | None = None
    epsilon: float | None = None
    delta: float | None = None
    gamma: float | None = None
    counting: str | None = None
    fitness_transform: str | None = None
    alpha_scope: str | None = None
    min_prob: float | None = None
    stopping: str | None = None
    window: int | None = None
    patience: int | None = None
    episodes_per_batch: int | None = None
    credit: str | None = None
    selection: str | None = None
    eta: float | None = None
    sweeps: int | None = None
    confidence: float | None = None
    optimism: float | None = None
    exploration: float | None = None
    prior: float | None = None
    _partial_: bool = True
    _target_: str = f"{_MODULE}.make_erpo_loss"

    def __post_init__(self) -> None:
        super().__post_init__()


_LOSS_OPTIONS = tuple(
    f.name
    for f in dataclasses.fields(ERPOLossConfig)
    if not f.name.startswith("_") and f.name != "gamma"
)


def make_erpo_loss(
    actor_network: TabularPolicy,
    *,
    create_env_fn: EnvMaker | None = None,
    gamma: float | None = None,
    **options: Any,
) -> ERPOLoss:
    """The ERPO objective of a policy (the target of :class:`ERPOLossConfig`), built as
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
    defaults = _defaults(create_env_fn) if create_env_fn is not None else ERPOConfig()
    config = defaults.replace(**options)
    if gamma is None and create_env_fn is not None and create_env_fn.spec is not None:
        gamma = create_env_fn.spec.gamma
    return make_loss(actor_network, config=config, gamma=gamma)


# --------------------------------------------------------------------------------------------
# trainer
# --------------------------------------------------------------------------------------------


@dataclass
class ERPOTrainerConfig(TrainerConfig):
    """The ERPO trainer (``trainer: erpo``), :class:`~erpo_torchrl.trainers.ERPOTrainer`.

    Attributes:
        create_env_fn: the env node (``${env}``), an :class:`ERPOEnvConfig` or
            :class:`ERPOGymEnvConfig`.
        actor_network: the policy node (``${model}``), a :class:`TabularPolicyConfig`.
        loss_module: the objective node (``${loss}``), an :class:`ERPOLossConfig`.
        collector: a TorchRL collector node instantiated as a partial (``collector: sync``,
            ``multi_sync`` or ``multi_async``, with ``_partial_: true``). Its class (``sync``'s
            ``Collector`` runs as :class:`~erpo_torchrl.collectors.TabularCollector`, as in
            ``erpo train``: the same batches, fused on the tabular backend), ``num_workers`` and
            ``frames_per_batch`` (``None``: the family's default) are read;
            every other field that differs from TorchRL's default goes to the collector.
            ``create_env_fn`` must be the trainer's env or unset, ``policy`` unset (the
            collector runs the trainer's policy), and ``total_frames`` is ignored (the trainer
            counts).
        logger: a TorchRL logger (``logger: csv``, ``tensorboard``, ...) or ``None``.
        total_frames: frame budget; ``None`` is the family's default.
        eval_interval: exact evaluation after every this many batches; ``None``: the default.
        stop_at_optimum: stop once the exact evaluation finds the greedy policy within 1% of
            V*; ``None``: the default (no).
        seed: seeds torch, then the trainer. Default: 0.
        progress_bar: show a progress bar; ``None``: when stderr is a terminal.
        save_trainer_file: a checkpoint directory (``torchrl.checkpoint``), or ``None``.
        save_trainer_interval: frames between two checkpoints; ``None``: the trainer's default.
        log_interval: frames between two writes of a metric; ``None``: the trainer's default.
    """

    create_env_fn: Any = None
    actor_network: Any = None
    loss_module: Any = None
    collector: Any = None
    logger: Any = None
    total_frames: int | None = None
    eval_interval: int | None = None
    stop_at_optimum: bool | None = None
    seed: int = 0
    progress_bar: bool | None = None
    save_trainer_file: str | None = None
    save_trainer_interval: int | None = None
    log_interval: int | None = None
    _target_: str = f"{_MODULE}.make_erpo_trainer"

    def __post_init__(self) -> None:
        super().__post_init__()


def _partial_settings(node: Any, factory, what: str) -> dict[str, Any]:
    """The settings of a node instantiated as a partial of ``factory`` (``{}`` for ``None``)."""
    if node is None:
        return {}
    if isinstance(node, functools.partial) and node.func is factory and not node.args:
        return dict(node.keywords)
    raise TypeError(
        f"{what} must be a config of {factory.__name__} instantiated as a partial "
        f"(_partial_: true) or None, got {node!r}."
    )


def _collector_config_defaults(cls: type) -> dict[str, Any]:
    """The field defaults of TorchRL's config of collector class ``cls`` (``{}`` if none)."""
    configs = (
        _torchrl_collectors.CollectorConfig,
        _torchrl_collectors.MultiSyncCollectorConfig,
        _torchrl_collectors.MultiAsyncCollectorConfig,
        _torchrl_collectors.AsyncCollectorConfig,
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
    total_frames: int | None = None,
    eval_interval: int | None = None,
    stop_at_optimum: bool | None = None,
    seed: int = 0,
    progress_bar: bool | None = None,
    save_trainer_file: str | None = None,
    save_trainer_interval: int | None = None,
    log_interval: int | None = None,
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
    policy_settings = _partial_settings(actor_network, make_tabular_policy, "trainer.actor_network")
    if not env.has_model and policy_settings.get("pi_star", "base") == "base":
        raise ValueError(
            f"{env.env_id!r} is not a level of an ERPO family, so it has no base policy: set "
            "model.pi_star=uniform, or model.pi_star=FILE (a [n_states, n_actions] table saved "
            "with torch.save, or a .npy file)."
        )
    loss_settings = _partial_settings(loss_module, make_erpo_loss, "trainer.loss_module")
    gamma = loss_settings.pop("gamma", None)
    loss_settings.pop("create_env_fn", None)
    unknown = set(loss_settings) - set(_LOSS_OPTIONS)
    if unknown:
        raise TypeError(f"unknown ERPO loss options {sorted(unknown)}; allowed: {_LOSS_OPTIONS}.")
    collector_cls, num_workers, frames_per_batch, collector_kwargs = _collector_settings(
        collector, env
    )
    if collector_cls is Collector:
        collector_cls = TabularCollector  # erpo train's collector: the same batches, fused
    config = _defaults(env).replace(
        total_frames=total_frames,
        eval_interval=eval_interval,
        stop_at_optimum=stop_at_optimum,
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
    )


def make_erpo_trainer(**kwargs: Any) -> ERPOTrainer:
    """The ERPO trainer of instantiated config nodes (the target of :class:`ERPOTrainerConfig`;
    arguments as in :func:`make_erpo_run`).

    The trainer's ``erpo_run`` attribute is its :class:`~erpo_torchrl.run.ERPORun`, whose
    ``result(wall_s=...)`` after training is the result of ``adapt``.

    Examples:
        >>> from hydra.utils import instantiate
        >>> from erpo_torchrl.trainers.configs import ERPOEnvConfig, ERPOTrainerConfig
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


# --------------------------------------------------------------------------------------------
# the TorchRL baselines (PPO, A2C, DQN)
# --------------------------------------------------------------------------------------------

BASELINE_ALGOS = ("ppo", "a2c", "dqn")

# settings of the hyperparameter files that are not fields of the trainer configs: num_envs is
# the env node's (env.num_envs), pretrain_frames a setting of the -B variants (ppo-b, ...) only
_NOT_TRAINER_FIELDS = ("num_envs", "pretrain_frames")


def baseline_config_name(algo: str) -> str:
    """The name of a baseline's config in the ``trainer`` group: ``baseline_<algo>`` (TorchRL's
    own ``trainer: ppo``, ``a2c`` and ``dqn`` keep their names)."""
    return f"baseline_{algo}"


@dataclass
class BaselineRun:
    """One run of a TorchRL baseline, what ``trainer: baseline_<algo>`` instantiates to.

    Instantiating checks the env and the hyperparameters' names and resolves the
    hyperparameters; :meth:`train` then runs :func:`erpo_torchrl.baselines.train_baseline`, the
    function behind ``erpo train ENV_ID --algo <algo>``, which builds the algorithm's TorchRL
    objective, collector and trainer and evaluates the policy exactly on the level's model.

    Attributes:
        env_id: the level, e.g. ``"erpo/FrozenLake-L1-v0"``.
        algo: ``"ppo"``, ``"a2c"`` or ``"dqn"``.
        seed: the seed of the run.
        backend: ``"tabular"`` (the batched env over the exact model) or ``"gym"`` (``GymEnv``).
        hparams: the hyperparameters set (``train_baseline``'s ``hparams``); every other one is
            the hyperparameter file's value for the level's family.
        config: every hyperparameter of the run (the file's values with ``hparams`` replaced),
            as the result's ``config`` reports them.
        logger: a TorchRL logger, or ``None``.
        progress_bar: show a progress bar.
        result: the result dict of ``train_baseline`` once :meth:`train` has run, else ``None``.
    """

    env_id: str
    algo: str
    seed: int
    backend: str
    hparams: dict[str, Any]
    config: dict[str, Any]
    logger: Logger | None = None
    progress_bar: bool = False
    result: dict[str, Any] | None = None

    @property
    def total_frames(self) -> int:
        """The frame budget (the trainers finish the batch that crosses it)."""
        return self.config["total_frames"]

    def train(self) -> dict[str, Any]:
        """Runs :func:`~erpo_torchrl.baselines.train_baseline` and returns its result (the
        fields of :func:`erpo_torchrl.run.adapt`, with ``policy`` and ``initial_policy`` the
        final and the initial ``[n_states, n_actions]`` tables)."""
        self.result = train_baseline(
            self.env_id,
            self.algo,
            seed=self.seed,
            hparams=dict(self.hparams),
            logger=self.logger,
            backend=self.backend,
            progress_bar=self.progress_bar,
        )
        return self.result


def _baseline_env(node: Any) -> tuple[EnvMaker, int | None]:
    """``(env maker, num_envs or None)`` of an env node instantiated as a partial."""
    factories = (make_erpo_env, make_erpo_gym_env)
    if not (isinstance(node, functools.partial) and node.func in factories and not node.args):
        raise TypeError(
            "trainer.create_env_fn must be an ERPO env config (env=erpo_<family> or env=erpo_gym) "
            "instantiated as a partial (_partial_: true): a baseline makes its env itself, with "
            f"num_envs from the hyperparameter file unless env.num_envs is set. Got {node!r}."
        )
    settings = dict(node.keywords)
    num_envs = settings.pop("num_envs", None)
    # num_envs=1 keeps the env maker from taking ERPO's default; the baseline makes its own env
    env = node.func(**settings, num_envs=1 if num_envs is None else num_envs)
    if not env.has_model:
        raise ValueError(
            f"{env.env_id!r} is not a level of an ERPO family: a baseline is evaluated exactly on "
            "a level's tabular model, so it needs env=erpo_<family>, or env=erpo_gym with "
            "env.env_id=erpo/<Family>-L<k>-v0."
        )
    return env, num_envs


def _plain(value: Any) -> Any:
    """An OmegaConf list or dict as a plain Python one (the hyperparameters go to JSON)."""
    if isinstance(value, (ListConfig, DictConfig)):
        return OmegaConf.to_container(value, resolve=True)
    return value


def make_baseline_run(
    *,
    algo: str,
    create_env_fn: Any,
    logger: Logger | None = None,
    seed: int = 0,
    progress_bar: bool | None = None,
    **hparams: Any,
) -> BaselineRun:
    """The :class:`BaselineRun` of instantiated config nodes (arguments as the fields of
    :class:`BaselineTrainerConfig` and of the algorithm's config).

    Keyword Args:
        algo: one of :data:`BASELINE_ALGOS`.
        create_env_fn: the env node instantiated as a partial of :func:`make_erpo_env` or
            :func:`make_erpo_gym_env` (a registered level); its ``num_envs`` is the
            ``num_envs`` hyperparameter, ``None``: the file's.
        logger: a TorchRL logger, or ``None``.
        seed: the seed. Default: 0.
        progress_bar: show a progress bar; ``None``: when stderr is a terminal.
        **hparams: hyperparameters of the algorithm's file
            (``erpo_torchrl/baselines/hparams/<algo>.yaml``); ``None`` is the file's value.

    Raises:
        ValueError: an unknown ``algo``, an env outside the families, or a name that is not a
            hyperparameter of the algorithm (naming the allowed ones).
        TypeError: an env node that is not an ERPO env config instantiated as a partial.

    Examples:
        >>> import functools
        >>> from erpo_torchrl.trainers.configs import make_baseline_run, make_erpo_env
        >>> env = functools.partial(make_erpo_env, family="Taxi", level=2)
        >>> run = make_baseline_run(algo="a2c", create_env_fn=env, learning_rate=1e-3)
        >>> run.env_id, run.hparams, run.config["n_steps"], run.config["learning_rate"]
        ('erpo/Taxi-L2-v0', {'learning_rate': 0.001}, 5, 0.001)
    """
    if algo not in BASELINE_ALGOS:
        raise ValueError(f"algo must be one of {', '.join(BASELINE_ALGOS)}, got {algo!r}.")
    env, num_envs = _baseline_env(create_env_fn)
    not_fields = sorted(set(hparams) & set(_NOT_TRAINER_FIELDS))
    if not_fields:
        raise ValueError(
            f"{', '.join(not_fields)}: not settings of the {algo} trainer config (num_envs is "
            "env.num_envs; pretrain_frames a setting of the -B variants only)."
        )
    overrides = {name: _plain(value) for name, value in hparams.items() if value is not None}
    if num_envs is not None:
        overrides["num_envs"] = num_envs
    try:
        config = load_hparams(algo, env.family, overrides=overrides)
    except ValueError as err:
        raise ValueError(f"trainer: {err}") from err
    return BaselineRun(
        env_id=env.env_id,
        algo=algo,
        seed=seed,
        backend=env.backend,
        hparams=overrides,
        config=config,
        logger=logger,
        progress_bar=sys.stderr.isatty() if progress_bar is None else bool(progress_bar),
    )


def make_ppo_baseline(**settings: Any) -> BaselineRun:
    """The target of :class:`PPOBaselineConfig`: :func:`make_baseline_run` with ``algo="ppo"``."""
    return make_baseline_run(algo="ppo", **settings)


def make_a2c_baseline(**settings: Any) -> BaselineRun:
    """The target of :class:`A2CBaselineConfig`: :func:`make_baseline_run` with ``algo="a2c"``."""
    return make_baseline_run(algo="a2c", **settings)


def make_dqn_baseline(**settings: Any) -> BaselineRun:
    """The target of :class:`DQNBaselineConfig`: :func:`make_baseline_run` with ``algo="dqn"``."""
    return make_baseline_run(algo="dqn", **settings)


@dataclass
class BaselineTrainerConfig(TrainerConfig):
    """What the trainer configs of the baselines share (``trainer: baseline_<algo>``).

    Every hyperparameter is a field named as in the algorithm's file
    (``erpo_torchrl/baselines/hparams/<algo>.yaml``), and ``None`` is the file's value for the
    env's family, so no value is written twice; ``num_envs`` is the env node's
    (``env.num_envs``).

    Attributes:
        create_env_fn: the env node (``${env}``), an :class:`ERPOEnvConfig` or
            :class:`ERPOGymEnvConfig` of a registered level, instantiated as a partial
            (``_partial_: true``, set here for a dataclass given as it is).
        logger: a TorchRL logger (``logger: csv``, ``tensorboard``, ...) or ``None``.
        seed: the seed. Default: 0.
        progress_bar: show a progress bar; ``None``: when stderr is a terminal.
        total_frames: the frame budget.
        eval_interval_frames: frames between two exact evaluations of the policy.
    """

    create_env_fn: Any = None
    logger: Any = None
    seed: int = 0
    progress_bar: bool | None = None
    total_frames: int | None = None
    eval_interval_frames: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.create_env_fn, EnvConfig):
            self.create_env_fn._partial_ = True


@dataclass
class PPOBaselineConfig(BaselineTrainerConfig):
    """PPO with TorchRL's ``ClipPPOLoss`` and ``PPOTrainer`` (``trainer: baseline_ppo``), as
    ``erpo train --algo ppo`` (:func:`erpo_torchrl.baselines.ppo.train_ppo`).

    The fields are the hyperparameters of ``hparams/ppo.yaml`` (a batch is
    ``env.num_envs * n_steps`` frames, then ``n_epochs`` passes of minibatches of
    ``batch_size``); see :class:`BaselineTrainerConfig` for the others.
    """

    n_steps: int | None = None
    learning_rate: float | None = None
    batch_size: int | None = None
    n_epochs: int | None = None
    gamma: float | None = None
    gae_lambda: float | None = None
    clip_range: float | None = None
    normalize_advantage: bool | None = None
    ent_coef: float | None = None
    vf_coef: float | None = None
    max_grad_norm: float | None = None
    hidden: list[int] | None = None
    gae_per_epoch: bool | None = None
    _target_: str = f"{_MODULE}.make_ppo_baseline"


@dataclass
class A2CBaselineConfig(BaselineTrainerConfig):
    """A2C with TorchRL's ``A2CLoss`` and ``A2CTrainer`` (``trainer: baseline_a2c``), as
    ``erpo train --algo a2c`` (:func:`erpo_torchrl.baselines.a2c.train_a2c`).

    The fields are the hyperparameters of ``hparams/a2c.yaml`` (one RMSprop step per batch of
    ``env.num_envs * n_steps`` frames); see :class:`BaselineTrainerConfig` for the others.
    """

    n_steps: int | None = None
    learning_rate: float | None = None
    rms_prop_eps: float | None = None
    gamma: float | None = None
    gae_lambda: float | None = None
    ent_coef: float | None = None
    vf_coef: float | None = None
    max_grad_norm: float | None = None
    normalize_advantage: bool | None = None
    hidden: list[int] | None = None
    _target_: str = f"{_MODULE}.make_a2c_baseline"


@dataclass
class DQNBaselineConfig(BaselineTrainerConfig):
    """DQN with TorchRL's ``DQNLoss`` and ``DQNTrainer`` (``trainer: baseline_dqn``), as
    ``erpo train --algo dqn`` (:func:`erpo_torchrl.baselines.dqn.train_dqn`).

    The fields are the hyperparameters of ``hparams/dqn.yaml`` (``gradient_steps`` per
    ``env.num_envs * train_freq`` frames, ``frames_per_batch`` frames per collector batch); see
    :class:`BaselineTrainerConfig` for the others.
    """

    learning_rate: float | None = None
    buffer_size: int | None = None
    learning_starts: int | None = None
    batch_size: int | None = None
    tau: float | None = None
    gamma: float | None = None
    train_freq: int | None = None
    gradient_steps: int | None = None
    target_update_interval: int | None = None
    exploration_fraction: float | None = None
    exploration_initial_eps: float | None = None
    exploration_final_eps: float | None = None
    max_grad_norm: float | None = None
    hidden: list[int] | None = None
    frames_per_batch: int | None = None
    _target_: str = f"{_MODULE}.make_dqn_baseline"


_BASELINE_CONFIGS = {
    "ppo": PPOBaselineConfig,
    "a2c": A2CBaselineConfig,
    "dqn": DQNBaselineConfig,
}


# --------------------------------------------------------------------------------------------
# the entry points (trainers/<algo>/train.py)
# --------------------------------------------------------------------------------------------

_train_log = logging.getLogger("erpo.train")


def _log_result(result: dict[str, Any]) -> None:
    if result["optimal_return"] is not None:
        ftc = result["frames_to_converge"]
        _train_log.info(
            "%s: greedy return %.4f, optimal V* %.4f, base policy %.4f, training policy %.4f; "
            "frames to converge %s",
            "converged" if result["converged"] else "NOT converged",
            result["greedy_return"],
            result["optimal_return"],
            result["base_return"],
            result["final_return"],
            ftc if ftc is not None else "never",
        )
    _train_log.info(
        "frames %d, %d updates, stopped by the %s, %.1f s",
        result["frames"],
        result["updates"],
        result["stopped_by"],
        result["wall_s"],
    )
    _train_log.info("result: %s", json.dumps(result))


def train_from_config(cfg: DictConfig, *, result_file: str | Path | None = "result.json") -> dict:
    """What ``trainers/<algo>/train.py`` does with its composed config: instantiates
    ``cfg.trainer``, trains it, logs the result and writes it to ``result_file``.

    The result has the fields of ``erpo train --json`` (the policy tables left out). The log
    (logger ``erpo.train``; Hydra writes it to the run directory's ``train.log``) gives the
    run's settings, a summary against ``V*`` and the line ``result: {...}`` (the result as
    JSON). ``cfg.num_threads``, if set, is the number of torch threads.

    Args:
        cfg: a composed config whose ``trainer`` instantiates to an
            :class:`~erpo_torchrl.trainers.ERPOTrainer` (``trainer: erpo``) or a
            :class:`BaselineRun` (``trainer: baseline_ppo``, ``baseline_a2c``,
            ``baseline_dqn``).

    Keyword Args:
        result_file: where the result is written as JSON, relative to the working directory
            (Hydra's run directory with ``hydra.job.chdir``); ``None``: nowhere.
            Default: ``"result.json"``.

    Raises:
        TypeError: a trainer node that instantiates to something else.
    """
    # TorchRL logs every storage allocation at INFO; keep the log to the run's results
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    if cfg.get("num_threads") is not None:
        torch.set_num_threads(cfg.num_threads)
    trainer = instantiate(cfg.trainer)
    if isinstance(trainer, BaselineRun):
        _train_log.info(
            "%s, %s, seed %d, %s backend: %s",
            trainer.env_id, trainer.algo, trainer.seed, trainer.backend, trainer.config,
        )
        result = trainer.train()
    elif isinstance(trainer, ERPOTrainer) and hasattr(trainer, "erpo_run"):
        run = trainer.erpo_run
        _train_log.info(
            "%s, seed %d, %s backend: %s", run.env_id, run.seed, run.backend, run.config
        )
        start = time.perf_counter()
        trainer.train()
        result = run.result(wall_s=time.perf_counter() - start)
    else:
        raise TypeError(
            "cfg.trainer must instantiate to an ERPO trainer (trainer: erpo) or a baseline run "
            f"(trainer: {', '.join(map(baseline_config_name, BASELINE_ALGOS))}), got {trainer!r}."
        )
    result = {k: v for k, v in result.items() if k not in ("policy", "initial_policy")}
    _log_result(result)
    if result_file is not None:
        with open(result_file, "w") as f:
            json.dump(result, f, indent=1)
    return result


# --------------------------------------------------------------------------------------------
# registration
# --------------------------------------------------------------------------------------------


def run_name(env: Any, seed: Any, algo: str = "erpo") -> str:
    """The experiment name of a run, as ``erpo train`` names it:
    ``<algo>_<family>_L<level>_seed<seed>`` (the layout file's stem instead of ``L<level>`` with
    a layout), or
    ``<algo>_<gym id>_seed<seed>`` (a registered level's id named as its family's config would
    name it). Registered as the OmegaConf resolver ``erpo_run_name``
    (``${erpo_run_name:${env},${trainer.seed}}`` for ERPO,
    ``${erpo_run_name:${env},${trainer.seed},ppo}`` for a baseline).

    Examples:
        >>> from erpo_torchrl.trainers.configs import run_name
        >>> run_name({"family": "Taxi", "level": 2}, 0), run_name({"env_id": "FrozenLake-v1"}, 1)
        ('erpo_Taxi_L2_seed0', 'erpo_FrozenLake-v1_seed1')
        >>> run_name({"family": "Taxi", "level": 2}, 0, "dqn")
        'dqn_Taxi_L2_seed0'
    """
    if env.get("family") is not None:
        layout = env.get("layout")
        level = Path(layout).stem if layout is not None else f"L{env['level']}"
        return f"{algo}_{env['family']}_{level}_seed{seed}"
    env_id = str(env["env_id"])
    if env_id in level_ids() and get_level(env_id).level >= 0:
        spec = get_level(env_id)
        return f"{algo}_{spec.family}_L{spec.level}_seed{seed}"
    return f"{algo}_{env_id.replace('/', '_').replace(':', '_')}_seed{seed}"


def register_configs() -> None:
    """Stores ERPO's configs in Hydra's ConfigStore (done on import; again after registering a
    new family, to add its ``env`` config) and the OmegaConf resolver ``erpo_run_name``."""
    cs = ConfigStore.instance()
    cs.store(group="trainer", name="erpo", node=ERPOTrainerConfig)
    cs.store(group="loss", name="erpo", node=ERPOLossConfig)
    cs.store(group="model", name="tabular_policy", node=TabularPolicyConfig)
    for family in families():
        cs.store(group="env", name=env_config_name(family), node=ERPOEnvConfig(family=family))
    cs.store(group="env", name="erpo_gym", node=ERPOGymEnvConfig)
    for algo, node in _BASELINE_CONFIGS.items():
        cs.store(group="trainer", name=baseline_config_name(algo), node=node)
    OmegaConf.register_new_resolver("erpo_run_name", run_name, replace=True)


register_configs()
