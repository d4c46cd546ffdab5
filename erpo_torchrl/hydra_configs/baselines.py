"""Hydra nodes of the TorchRL baselines (``trainer: baseline_ppo``, ``baseline_a2c``,
``baseline_dqn``): each instantiates to a :class:`BaselineRun` of
:func:`erpo_torchrl.baselines.train_baseline`."""

from __future__ import annotations

import dataclasses
import functools
import sys
from dataclasses import dataclass
from typing import Any, Optional

from omegaconf import DictConfig, ListConfig, OmegaConf
from torchrl.record.loggers import Logger
from torchrl.trainers.algorithms.configs.envs import EnvConfig
from torchrl.trainers.algorithms.configs.trainers import TrainerConfig

from erpo_torchrl.baselines import train_baseline
from erpo_torchrl.baselines.hparams import hparam_file, load_hparams
from erpo_torchrl.builders import EnvMaker
from erpo_torchrl.hydra_configs.envs import make_erpo_env, make_erpo_gym_env

__all__ = [
    "A2CBaselineConfig",
    "BASELINE_ALGOS",
    "baseline_config_name",
    "BASELINE_CONFIGS",
    "BaselineRun",
    "BaselineTrainerConfig",
    "DQNBaselineConfig",
    "make_a2c_baseline",
    "make_baseline_run",
    "make_dqn_baseline",
    "make_ppo_baseline",
    "PPOBaselineConfig",
]

_MODULE = __name__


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
    if not env.has_model or env.spec.base_id is None:  # a user's env has no base level
        name = env.spec.source[0] if env.has_model and env.spec.source else env.env_id
        raise ValueError(
            f"{name!r} is not a level of an ERPO family: a baseline is evaluated exactly on "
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
        >>> from erpo_torchrl.hydra_configs import make_baseline_run, make_erpo_env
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
    ``erpo train --algo ppo``: a field per hyperparameter of ``hparams/ppo.yaml``, written out
    from it by ``scripts/write_option_code.py``; :class:`BaselineTrainerConfig` has the others."""

    # <generated ppo hyperparameter fields>
    n_steps: Optional[int] = None
    learning_rate: Optional[float] = None
    batch_size: Optional[int] = None
    n_epochs: Optional[int] = None
    gamma: Optional[float] = None
    gae_lambda: Optional[float] = None
    clip_range: Optional[float] = None
    normalize_advantage: Optional[bool] = None
    ent_coef: Optional[float] = None
    vf_coef: Optional[float] = None
    max_grad_norm: Optional[float] = None
    hidden: Optional[list[int]] = None
    gae_per_epoch: Optional[bool] = None
    compile: Optional[str] = None
    # </generated ppo hyperparameter fields>
    _target_: str = f"{_MODULE}.make_ppo_baseline"


@dataclass
class A2CBaselineConfig(BaselineTrainerConfig):
    """A2C with TorchRL's ``A2CLoss`` and ``A2CTrainer`` (``trainer: baseline_a2c``), as
    ``erpo train --algo a2c``: a field per hyperparameter of ``hparams/a2c.yaml``, written out
    from it by ``scripts/write_option_code.py``; :class:`BaselineTrainerConfig` has the others."""

    # <generated a2c hyperparameter fields>
    n_steps: Optional[int] = None
    learning_rate: Optional[float] = None
    rms_prop_eps: Optional[float] = None
    gamma: Optional[float] = None
    gae_lambda: Optional[float] = None
    ent_coef: Optional[float] = None
    vf_coef: Optional[float] = None
    max_grad_norm: Optional[float] = None
    normalize_advantage: Optional[bool] = None
    hidden: Optional[list[int]] = None
    # </generated a2c hyperparameter fields>
    _target_: str = f"{_MODULE}.make_a2c_baseline"


@dataclass
class DQNBaselineConfig(BaselineTrainerConfig):
    """DQN with TorchRL's ``DQNLoss`` and ``DQNTrainer`` (``trainer: baseline_dqn``), as
    ``erpo train --algo dqn``: a field per hyperparameter of ``hparams/dqn.yaml``, written out
    from it by ``scripts/write_option_code.py``; :class:`BaselineTrainerConfig` has the others."""

    # <generated dqn hyperparameter fields>
    learning_rate: Optional[float] = None
    buffer_size: Optional[int] = None
    learning_starts: Optional[int] = None
    batch_size: Optional[int] = None
    tau: Optional[float] = None
    gamma: Optional[float] = None
    train_freq: Optional[int] = None
    gradient_steps: Optional[int] = None
    target_update_interval: Optional[int] = None
    exploration_fraction: Optional[float] = None
    exploration_initial_eps: Optional[float] = None
    exploration_final_eps: Optional[float] = None
    max_grad_norm: Optional[float] = None
    hidden: Optional[list[int]] = None
    frames_per_batch: Optional[int] = None
    # </generated dqn hyperparameter fields>
    _target_: str = f"{_MODULE}.make_dqn_baseline"


BASELINE_CONFIGS = {
    "ppo": PPOBaselineConfig,
    "a2c": A2CBaselineConfig,
    "dqn": DQNBaselineConfig,
}
