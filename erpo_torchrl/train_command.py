"""``erpo train``: ERPO, or a baseline (``--algo``), on one env, from the checked arguments to
the printed result; and what every command needs before its work (TorchRL's import, the
threads) or after a fault (what was saved)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from functools import partial

from erpo_torchrl.collector_options import collector_class
from erpo_torchrl.options import ERPOConfig, default_config, options, preset
from erpo_torchrl.policy_commands import (
    add_model_check,
    base_policy_source,
    give_base_policy,
    resolve_env,
)
from erpo_torchrl.train_output import check_save_paths, drop_run_dir, run_dir_of, save_and_print

__all__ = ["SHARED_OPTIONS", "load_torchrl", "train_command", "what_was_saved"]

# the options every algorithm takes (a baseline's default is its hyperparameter file's)
SHARED_OPTIONS = ("total_frames", "num_envs")


def train_command(args: argparse.Namespace) -> int:
    """``erpo train``: ERPO (or ``--algo``'s baseline) on one env; the exit status."""
    from erpo_torchrl.envs import get_level, level_ids, run_name

    try:  # the files to write after the run: refused now, before any frame
        check_save_paths(args)
        env_id = resolve_env(args)
    except (KeyError, FileNotFoundError, ValueError) as err:
        print(f"erpo train: {err.args[0]}", file=sys.stderr)
        return 2
    spec = get_level(env_id) if env_id in level_ids() else None  # None: an env with no model
    if spec is None:
        args.backend = "gym"
    if args.algo != "erpo":
        return _train_baseline(args, env_id, spec)
    try:
        config = _erpo_config(args, spec)
    except (ValueError, TypeError) as err:
        print(f"erpo train: {err}", file=sys.stderr)
        return 2
    load_torchrl(args)  # the arguments are checked: now the run's imports
    from erpo_torchrl.builders import WorkerError
    from erpo_torchrl.run_logs import make_logger
    from erpo_torchrl.run import adapt
    from erpo_torchrl.watchdog import exit_when_stuck

    made = None
    try:
        run_dir, made = run_dir_of(args, run_name("erpo", env_id, args.seed))
        exit_when_stuck(partial(_stuck_line, args, made))
        logger = make_logger(args.logger, run_dir.parent, run_dir.name)
        result = adapt(
            env_id,
            seed=args.seed,
            config=config,
            logger=logger,
            backend=args.backend,
            num_workers=args.num_workers,
            checkpoint_path=args.checkpoint,
            progress_bar=sys.stderr.isatty() if args.progress is None else args.progress,
            collector_cls=collector_class(args.collector),
            ray_address=args.ray_address,
            pi_star=base_policy_source(args.base_policy, env_id),
            policy_path=run_dir / "policy.pt",
            curve_path=run_dir / "curve.png",
            gamma=None if spec is not None else args.gamma,  # a level has its own
            resume=args.resume,
        )
    except (ValueError, TypeError, ImportError) as err:
        print(f"erpo train: {err}{drop_run_dir(made)}", file=sys.stderr)
        return 2
    except WorkerError as err:
        print(f"erpo train: {err}{drop_run_dir(made)}", file=sys.stderr)
        return 1
    except BaseException:
        drop_run_dir(made)
        raise
    return _report(args, env_id, result)


def _erpo_config(args: argparse.Namespace, spec) -> ERPOConfig:
    """The run's settings: the family's defaults, then the preset, then the options given.

    Raises:
        ValueError, TypeError: a bad preset or option value, or ``--resume`` without
            ``--checkpoint``, named.
    """
    chosen = preset(args.preset) if args.preset is not None else {}
    config = default_config(spec and spec.family).replace(**chosen).replace(
        **{o.name: getattr(args, o.name) for o in options()})
    if args.resume and args.checkpoint is None:
        raise ValueError("--resume continues the run of a checkpoint: give its directory "
                         "(--checkpoint DIR).")
    return config


def _report(args: argparse.Namespace, env_id: str, result: dict) -> int:
    """Prints a finished ERPO run's result (or, for a run a signal stopped, where it is and how
    to go on) and writes its exports; the exit status."""
    result.pop("policy")
    if env_id.startswith("erpo-user/"):  # a user's env: named as the user gave it
        result["env"], result["registered_id"] = args.env_id, env_id
    add_model_check(result, env_id)
    signum = {"SIGINT": signal.SIGINT, "SIGTERM": signal.SIGTERM}.get(result["stopped_by"])
    if signum is not None:  # one line: where the run is, and how to go on
        where = (f"its checkpoint is in {args.checkpoint}: run the same command with --resume "
                 "to continue it" if args.checkpoint is not None else
                 "no checkpoint (--checkpoint DIR keeps one to resume from)")
        print(f"erpo train: stopped by {result['stopped_by']} at {result['frames']} frames; "
              f"{where}; the table so far is in {result['policy_path']}.", file=sys.stderr)
        return 128 + signum
    return save_and_print(args, env_id, result)


# the baselines a user's env with a model runs: they need only the model and the base policy
_ON_USER_ENVS = ("qlearning", "rmax", "rmax-b", "mbie-eb", "mbie-eb-b")


# options of `erpo train` that only ERPO has
_ERPO_ONLY = tuple(o.name for o in options() if o.name not in SHARED_OPTIONS) + (
    "preset", "checkpoint", "collector", "ray_address"
)


def _train_baseline(args: argparse.Namespace, env_id: str, spec) -> int:
    from erpo_torchrl.envs import run_name

    user_env = spec is not None and spec.source is not None
    if spec is None or (user_env and args.algo not in _ON_USER_ENVS):
        print(f"erpo train: {args.algo} runs on the families' levels (erpo envs); on a user's "
              f"env with a model ({args.env_id}) the tabular baselines do: "
              f"{', '.join(_ON_USER_ENVS)}.", file=sys.stderr)
        return 2
    if user_env and args.base_policy == "base":
        print(f"erpo train: {args.env_id} is a user's env: give the policy that was optimal "
              "before the change (--base-policy FILE, or 'uniform'); the results report its "
              "return, and the -b baselines start from it.", file=sys.stderr)
        return 2
    given = [name for name in _ERPO_ONLY if getattr(args, name, None) is not None]
    if args.num_workers != 1:
        given.append("num_workers")
    if args.base_policy != "base" and not user_env:
        given.append("base_policy")
    if args.resume:
        given.append("resume")
    if given:
        options = ", ".join("--" + name.replace("_", "-") for name in given)
        print(f"erpo train: {options}: options of --algo erpo only, not of {args.algo}.",
              file=sys.stderr)
        return 2
    hparams = {k: v for k, v in (("total_frames", args.total_frames), ("num_envs", args.num_envs))
               if v is not None}
    load_torchrl(args)  # the arguments are checked: now the run's imports
    if user_env:
        try:
            give_base_policy(env_id, args.base_policy)
        except (ValueError, TypeError) as err:
            print(f"erpo train: {err}", file=sys.stderr)
            return 2
    from erpo_torchrl.baselines import train_baseline
    from erpo_torchrl.run_logs import make_logger
    from erpo_torchrl.tabular import greedy_policy, save_table
    from erpo_torchrl.tabular.tables import DEPLOY_NOTE

    made = None
    try:
        run_dir, made = run_dir_of(args, run_name(args.algo, env_id, args.seed))
        logger = make_logger(args.logger, run_dir.parent, run_dir.name)
        result = train_baseline(
            env_id,
            args.algo,
            seed=args.seed,
            hparams=hparams,
            logger=logger,
            backend=args.backend,
            progress_bar=sys.stderr.isatty() if args.progress is None else args.progress,
        )
    except (ValueError, TypeError) as err:
        print(f"erpo train: {err}{drop_run_dir(made)}", file=sys.stderr)
        return 2
    except BaseException:
        drop_run_dir(made)
        raise
    table = result.pop("policy")
    result["policy_path"] = str(save_table(run_dir / "policy.pt", table, deploy=DEPLOY_NOTE,
                                           greedy=greedy_policy(table)))
    result.pop("initial_policy")
    if user_env:  # named as the user gave it, as ERPO's result is
        result["env"], result["registered_id"] = args.env_id, env_id
    return save_and_print(args, env_id, result)


# the commands that run on torch and gymnasium alone (value iteration, the levels' table):
# TorchRL's import (about 2.5 s of a 4.5 s start) is left out of them
WITHOUT_TORCHRL = ("solve", "envs")


def load_torchrl(args: argparse.Namespace) -> None:
    """Imports TorchRL quietly, applies the compatibility patches, registers the levels in
    gymnasium and sets the torch threads (``--num-threads``): before anything of TorchRL runs.
    The commands of :data:`WITHOUT_TORCHRL` get the levels and the threads only."""
    from erpo_torchrl.envs import register_levels

    if getattr(args, "command", None) not in WITHOUT_TORCHRL:
        # TorchRL logs every storage allocation at INFO, on stdout, with a logger it sets up
        # when imported: import it first, then keep the command's output to its results
        import torchrl  # noqa: F401

        logging.getLogger("torchrl").setLevel(logging.WARNING)
        from erpo_torchrl.compat import apply_patches

        apply_patches()
    register_levels()
    if getattr(args, "num_threads", None) is not None:
        import torch

        torch.set_num_threads(args.num_threads)


def what_was_saved(args: argparse.Namespace) -> str:
    """What an interrupted or failed command left, in words, true to the files there."""
    checkpoint = getattr(args, "checkpoint", None)
    if args.command != "train" or checkpoint is None:
        return "no checkpoint was kept (erpo train --checkpoint DIR keeps one)" if (
            args.command == "train") else "files are written atomically: none is half-written"
    from erpo_torchrl.trainers.checkpoint import CheckpointError, checkpoint_frames

    try:
        frames = checkpoint_frames(checkpoint)
    except CheckpointError as err:
        return f"the checkpoint cannot be read: {err}"
    if frames is None:
        return f"no checkpoint was saved in {checkpoint} yet"
    return (f"the last checkpoint ({frames} frames) in {checkpoint} is intact: run the same "
            "command with --resume to continue it")


def _stuck_line(args: argparse.Namespace, made, dead: str) -> str:
    """The line of a run ended where its worker's death could not reach it
    (:func:`~erpo_torchrl.watchdog.exit_when_stuck`), its empty run directory removed."""
    return (f"erpo train: collector {dead} died while the run waited inside TorchRL's "
            f"weight-sync setup, which cannot be interrupted; the process ended{drop_run_dir(made)}"
            f"; {what_was_saved(args)}.")
