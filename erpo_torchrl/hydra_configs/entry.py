"""What every ``trainers/<algo>/train.py`` does with its composed config, and run names."""

from __future__ import annotations

import copy
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig

from erpo_torchrl.envs import register_levels
from erpo_torchrl.compat import apply_patches
from erpo_torchrl.envs import run_name as registry_run_name
from erpo_torchrl.run import save_policy
from erpo_torchrl.tabular import save_table
from erpo_torchrl.hydra_configs.baselines import BASELINE_ALGOS, BaselineRun, baseline_config_name
from erpo_torchrl.trainers.curves import draw_learning_curve
from erpo_torchrl.trainers.erpo import ERPOTrainer

__all__ = [
    "run_name",
    "train_from_config",
]

_MODULE = __name__


_train_log = logging.getLogger("erpo.train")
# the nodes of a composed config (ERPO's and the baselines'; Hydra's own is not among them)
_TOP_LEVEL_KEYS = frozenset({"env", "model", "loss", "collector", "logger", "trainer",
                             "num_threads"})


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


def train_from_config(
    cfg: DictConfig,
    *,
    result_file: str | Path | None = "result.json",
    policy_file: str | Path = "policy.pt",
) -> dict:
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
        policy_file: where the adapted table is written (plain tensors,
            :func:`~erpo_torchrl.tabular.save_table`); the result names it as ``policy_path``.
            An ERPO run evaluated exactly also draws its learning curve beside it
            (``curve.png``, ``curve_path``). Default: ``"policy.pt"``.

    Raises:
        TypeError: a trainer node that instantiates to something else.
    """
    # TorchRL logs every storage allocation at INFO; keep the log to the run's results
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    unknown = sorted(set(cfg) - _TOP_LEVEL_KEYS)
    if unknown:  # a `+key=...` Hydra lets through: a typo would be ignored
        raise TypeError(f"unknown top-level settings {unknown}: a config takes "
                        f"{sorted(_TOP_LEVEL_KEYS)}.")
    threads = cfg.get("num_threads")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int)
                                or threads < 1):
        raise ValueError(f"num_threads must be a positive integer, got {threads!r}.")
    apply_patches()
    register_levels()
    if threads is not None:
        torch.set_num_threads(threads)
    trainer = instantiate(cfg.trainer)
    if isinstance(trainer, BaselineRun):
        _train_log.info(
            "%s, %s, seed %d, %s backend: %s",
            trainer.env_id, trainer.algo, trainer.seed, trainer.backend, trainer.config,
        )
        result = trainer.train()
        result["policy_path"] = str(save_table(policy_file, result["policy"]))
    elif isinstance(trainer, ERPOTrainer) and hasattr(trainer, "erpo_run"):
        run = trainer.erpo_run
        _train_log.info(
            "%s, seed %d, %s backend: %s", run.env_id, run.seed, run.backend, run.config
        )
        start = time.perf_counter()
        trainer.train()
        result = run.result(wall_s=time.perf_counter() - start)
        result["policy_path"] = str(save_policy(run, policy_file))
        if run.evaluation is not None:
            result["curve_path"] = str(draw_learning_curve(
                run.evaluation.history, Path(policy_file).with_name("curve.png"),
                optimal_return=result["optimal_return"], base_return=result["base_return"],
                title=f"{run.env_id}, seed {run.seed}",
            ))
    else:
        raise TypeError(
            "cfg.trainer must instantiate to an ERPO trainer (trainer: erpo) or a baseline run "
            f"(trainer: {', '.join(map(baseline_config_name, BASELINE_ALGOS))}), got {trainer!r}."
        )
    result = {k: v for k, v in result.items() if k not in ("policy", "initial_policy", "curve")}
    _log_result(result)
    if result_file is not None:
        with open(result_file, "w") as f:
            json.dump(result, f, indent=1)
    return result




def run_name(env: Any, seed: Any, algo: str = "erpo") -> str:
    """The experiment name of a run, as ``erpo train`` names it:
    ``<algo>_<family>_L<level>_seed<seed>`` (the layout file's stem instead of ``L<level>`` with
    a layout), or
    ``<algo>_<gym id>_seed<seed>`` (a registered level's id named as its family's config would
    name it). Registered as the OmegaConf resolver ``erpo_run_name``
    (``${erpo_run_name:${env},${trainer.seed}}`` for ERPO,
    ``${erpo_run_name:${env},${trainer.seed},ppo}`` for a baseline).

    Examples:
        >>> from erpo_torchrl.hydra_configs import run_name
        >>> run_name({"family": "Taxi", "level": 2}, 0), run_name({"env_id": "FrozenLake-v1"}, 1)
        ('erpo_Taxi_L2_seed0', 'erpo_FrozenLake-v1_seed1')
        >>> run_name({"family": "Taxi", "level": 2}, 0, "dqn")
        'dqn_Taxi_L2_seed0'
    """
    if env.get("family") is not None:
        layout = env.get("layout")
        if layout is not None:
            return f"{algo}_{env['family']}_{Path(layout).stem}_seed{seed}"
        return registry_run_name(algo, f"erpo/{env['family']}-L{env['level']}-v0", seed)
    return registry_run_name(algo, str(env["env_id"]), seed)

def hydra_main(script: str):
    """The ``main`` of a ``trainers/<algo>/train.py``: ``hydra.main`` over the ``config`` folder
    beside ``script`` (its ``config.yaml``), running :func:`train_from_config` on the composed
    config."""
    config_path = str(Path(script).resolve().parent / "config")
    if {"--help", "-h"} & set(sys.argv[1:]):
        _copy_config_repository_once()

    @hydra.main(config_path=config_path, config_name="config", version_base="1.3")
    def main(cfg: DictConfig) -> None:
        try:
            train_from_config(cfg)
        except (ValueError, TypeError, InstantiationException) as err:
            # a refused setting: one line naming it, as erpo train prints it, not Hydra's
            # report of where in the code it was refused
            cause = err.__cause__ if isinstance(err, InstantiationException) else None
            print(f"{Path(script).parent.name}/{Path(script).name}: "
                  f"{str(cause or err).splitlines()[0]}", file=sys.stderr)
            sys.exit(2)

    return main


def _copy_config_repository_once() -> None:
    """For ``--help``: Hydra lists each config group on a fresh deep copy of its whole config
    repository (TorchRL's config store included), about 150 copies, most of a minute; the listing
    reads the copies only, each set up with the same search path, so one copy serves them all
    (the same help, in a few seconds)."""
    try:  # private Hydra names (hydra-core 1.3): without them, Hydra's own listing runs
        from hydra._internal import config_loader_impl
        from hydra._internal.config_repository import CachingConfigRepository
    except ImportError:
        return
    if getattr(config_loader_impl, "CachingConfigRepository", None) is not CachingConfigRepository:
        return

    copies: dict[int, Any] = {}

    class _SharedCopy(CachingConfigRepository):
        def __init__(self, delegate) -> None:  # noqa: D107  (Hydra's, with the copy kept)
            if id(delegate) not in copies:
                copies[id(delegate)] = (delegate, copy.deepcopy(delegate))
            self.delegate = copies[id(delegate)][1]
            self.cache = {}

    config_loader_impl.CachingConfigRepository = _SharedCopy
