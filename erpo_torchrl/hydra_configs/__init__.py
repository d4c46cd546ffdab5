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
collector  ``ray`` (:class:`RayCollectorConfig`): ERPO's collection on Ray workers
========== ============================================================================

Collectors and loggers are TorchRL's own (``collector: sync``, ``multi_sync``, ...; ``ray``
builds TorchRL's ``RayCollector``; ``logger: csv``, ``tensorboard``, ...). The hyperparameters are those of
:class:`~erpo_torchrl.options.ERPOConfig` (the loss node's fields are derived from it): a field left ``None`` takes the family's default
(:func:`~erpo_torchrl.options.default_config`), so no default is written twice.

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
    >>> from erpo_torchrl.hydra_configs import ERPOEnvConfig
    >>> make_env = instantiate(ERPOEnvConfig(family="FrozenLake", level=2, num_envs=4))
    >>> make_env.env_id, make_env().batch_size
    ('erpo/FrozenLake-L2-v0', torch.Size([4]))
"""

from __future__ import annotations

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from erpo_torchrl.hydra_configs.baselines import (
    BASELINE_ALGOS,
    BASELINE_CONFIGS,
    A2CBaselineConfig,
    BaselineRun,
    BaselineTrainerConfig,
    DQNBaselineConfig,
    PPOBaselineConfig,
    baseline_config_name,
    make_a2c_baseline,
    make_baseline_run,
    make_dqn_baseline,
    make_ppo_baseline,
)
from erpo_torchrl.hydra_configs.entry import hydra_main, run_name, train_from_config
from erpo_torchrl.hydra_configs.envs import (
    ERPOEnvConfig,
    ERPOGymEnvConfig,
    env_config_name,
    families,
    make_erpo_env,
    make_erpo_gym_env,
)
from erpo_torchrl.hydra_configs.erpo import (
    ERPOLossConfig,
    ERPOTrainerConfig,
    RayCollectorConfig,
    TabularPolicyConfig,
    make_erpo_loss,
    make_erpo_run,
    make_erpo_trainer,
    make_tabular_policy,
)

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
    "RayCollectorConfig",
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
    "hydra_main",
    "register_configs",
    "run_name",
    "train_from_config",
]


def register_configs() -> None:
    """Stores ERPO's configs in Hydra's ConfigStore (done on import; again after registering a
    new family, to add its ``env`` config) and the OmegaConf resolver ``erpo_run_name``."""
    cs = ConfigStore.instance()
    cs.store(group="trainer", name="erpo", node=ERPOTrainerConfig)
    cs.store(group="loss", name="erpo", node=ERPOLossConfig)
    cs.store(group="model", name="tabular_policy", node=TabularPolicyConfig)
    cs.store(group="collector", name="ray", node=RayCollectorConfig)
    for family in families():
        cs.store(group="env", name=env_config_name(family), node=ERPOEnvConfig(family=family))
    cs.store(group="env", name="erpo_gym", node=ERPOGymEnvConfig)
    for algo, node in BASELINE_CONFIGS.items():
        cs.store(group="trainer", name=baseline_config_name(algo), node=node)
    OmegaConf.register_new_resolver("erpo_run_name", run_name, replace=True)


register_configs()
