"""What a run of ``erpo train`` writes and prints: its directory (``--log-dir``, ``--run-name``,
``--out``, ``--checkpoint``), made before the run and removed again when a refused or failed run
leaves it empty, and the summary of its result."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_run_dir_options", "add_save_options", "check_save_paths", "drop_run_dir",
           "print_result", "run_dir_of", "save_and_print"]


def add_run_dir_options(parser: argparse.ArgumentParser) -> None:
    """``--log-dir``, ``--run-name`` and ``--out`` of ``erpo train``."""
    parser.add_argument("--log-dir", metavar="DIR",
                        help="the folder the run's directory is made in (default runs): "
                        "DIR/<run name>/ holds the logs, policy.pt and curve.png, and the path "
                        "printed (policy_path, curve_path) is the one written")
    parser.add_argument("--run-name", metavar="NAME",
                        help="the name of the run's directory under --log-dir (default: "
                        "<algo>_<env>_seed<seed>, a user's env named by its id and make kwargs, "
                        "e.g. erpo_FrozenLake8x8-v1-is_slippery-False_seed0); NAME-2, NAME-3, "
                        "... where NAME is taken")
    parser.add_argument("--out", metavar="DIR",
                        help="the run's directory itself (new or empty), instead of --log-dir "
                        "and --run-name")


def add_save_options(parser: argparse.ArgumentParser) -> None:
    """``--save-sb3`` and ``--save-torchrl`` of ``erpo train``."""
    parser.add_argument("--save-sb3", metavar="FILE.zip",
                        help="after the run, write its deployable policy (entry \"greedy\" of "
                        "its policy.pt) as a stable-baselines3 PPO model, as erpo export --to "
                        "sb3 does (checked state by state as it reads back); its path is the "
                        "result's sb3_path")
    parser.add_argument("--save-torchrl", metavar="FILE.pt",
                        help="after the run, write its deployable policy as a TorchRL actor "
                        "file, as erpo export --to torchrl does; its path is the result's "
                        "torchrl_path")


def check_save_paths(args: argparse.Namespace) -> None:
    """Refuses, before the run, a ``--save-sb3``/``--save-torchrl`` path that cannot be written
    (:func:`~erpo_torchrl.policy_commands.check_export_path`; ValueError, the path named)."""
    from erpo_torchrl.policy_commands import check_export_path

    sb3, torchrl = getattr(args, "save_sb3", None), getattr(args, "save_torchrl", None)
    if sb3 is not None:
        check_export_path("sb3", sb3, "--save-sb3")
    if torchrl is not None:
        check_export_path("torchrl", torchrl, "--save-torchrl")
    if sb3 is not None and torchrl is not None and Path(sb3).resolve() == Path(torchrl).resolve():
        raise ValueError(f"--save-sb3 and --save-torchrl are the same file ({sb3}): give two.")


def save_and_print(args: argparse.Namespace, env_id: str, result: dict) -> int:
    """Writes ``--save-sb3``/``--save-torchrl`` (the run's greedy table, as ``erpo export``
    does: :func:`~erpo_torchrl.policy_commands.save_train_exports`), adds their paths to the
    result, and prints it; the exit status."""
    from erpo_torchrl.export import ExportCheckError
    from erpo_torchrl.policy_commands import save_train_exports

    try:
        result.update(save_train_exports(args, env_id, result["policy_path"]))
    except ExportCheckError as err:
        print(f"erpo train: the export was not written: {err}; the run's table is in "
              f"{result['policy_path']}.", file=sys.stderr)
        return 1
    except (ValueError, OSError) as err:
        why = err.args[0] if isinstance(err, ValueError) else (err.strerror or err)
        print(f"erpo train: the export cannot be written: {why}; the run's table is in "
              f"{result['policy_path']}.", file=sys.stderr)
        return 2
    print_result(result, as_json=args.json)
    return 0


def run_dir_of(args: argparse.Namespace, name: str) -> tuple[Path, list[Path]]:
    """A run's directory, and the directories made for it here (removed again, where still
    empty, if the run fails: :func:`drop_run_dir`): ``--checkpoint DIR`` where given (the
    run's checkpoint, logs and table together, so that ``--resume`` continues all of them),
    ``--out DIR`` where given (that directory itself, new or empty), else a new one under
    ``--log-dir`` named ``--run-name`` or :func:`~erpo_torchrl.envs.run_name`'s name
    (:func:`~erpo_torchrl.run_logs.new_run_dir`: ``NAME-2`` where ``NAME`` is taken).

    Raises:
        ValueError: ``--out`` or ``--run-name`` with ``--checkpoint``, ``--out`` with
            ``--run-name`` or ``--log-dir``, a ``--run-name`` that is not a plain name, or an
            ``--out`` that holds files.
    """
    from erpo_torchrl.run_logs import new_run_dir

    out, given_name = getattr(args, "out", None), getattr(args, "run_name", None)
    if args.checkpoint is not None and (out is not None or given_name is not None):
        raise ValueError(f"--checkpoint {args.checkpoint} is the run's directory already: give "
                         "it alone, without --out or --run-name.")
    if out is not None and (given_name is not None or args.log_dir is not None):
        raise ValueError(f"--out {out} is the run's directory itself: give it, or --log-dir "
                         "(where the run's directory goes) and --run-name (its name), not both.")
    if given_name is not None and (given_name in ("", ".", "..") or "/" in given_name
                                   or "\\" in given_name):
        raise ValueError(f"--run-name must be a plain directory name (no '/'), got "
                         f"{given_name!r}; --log-dir is where it goes (default runs).")
    fixed = args.checkpoint if args.checkpoint is not None else out
    if fixed is not None:
        path = Path(fixed)
        made = [p for p in (path, *path.parents) if not p.exists()]
        if out is not None:
            if path.exists() and (not path.is_dir() or any(path.iterdir())):
                raise ValueError(f"--out {out} holds files already (a run's?): give a new or "
                                 "empty directory, or --log-dir DIR for a new run directory "
                                 "under DIR.")
            path.mkdir(parents=True, exist_ok=True)
        return path, made
    log_dir = Path(args.log_dir if args.log_dir is not None else "runs")
    made = [p for p in (log_dir, *log_dir.parents) if not p.exists()]
    run_dir = new_run_dir(log_dir, given_name if given_name is not None else name)
    return run_dir, [run_dir, *made]


def drop_run_dir(made: list[Path] | None) -> str:
    """Removes the directories of ``made`` (:func:`run_dir_of`'s, deepest first) that hold
    nothing (no file at any depth), so that a failed run leaves no empty run directory
    behind; the words to add to the error where one is kept (it holds files)."""
    import shutil

    for path in made or []:
        if not path.is_dir():
            continue
        if any(p.is_file() or p.is_symlink() for p in path.rglob("*")):
            return f" (what the run wrote is in {path})"
        shutil.rmtree(path, ignore_errors=True)
    return ""


def print_result(result: dict, *, as_json: bool) -> None:
    """The result of a run of `erpo train`, as one JSON line or as two lines for a reader (its
    learning curve is drawn in curve.png, not printed)."""
    result = {k: v for k, v in result.items() if k != "curve"}
    if as_json:
        print(json.dumps(result))
        return
    ftc = result["frames_to_converge"]
    algo = f"  {result['algo']}" if result["algo"] != "erpo" else ""
    pretrain = result.get("pretrain_frames")
    stopped_by = result.get("stopped_by")
    if result.get("evaluation") == "monte-carlo":
        why = ("model not exact (its P is not what step() does)"
               if str(result.get("model_check", "")).startswith("failed") else "no model")
        judged = (f"{why}, returns estimated from {result['mc_episodes']} episodes each "
                  f"(greedy return {result['greedy_return']:.4f} +- "
                  f"{result['greedy_return_stderr']:.4f}, base policy {result['base_return']:.4f}, "
                  f"training policy {result['final_return']:.4f})\n")
    else:
        judged = (f"{'converged' if result['converged'] else 'NOT converged'} (greedy return "
                  f"{result['greedy_return']:.4f}, optimal V* {result['optimal_return']:.4f}, base "
                  f"policy {result['base_return']:.4f}, training policy "
                  f"{result['final_return']:.4f})\n")
    print(
        f"{result['env']}{algo}  seed {result['seed']}: " + judged
        + f"  frames {result['frames']}, frames to converge {ftc if ftc is not None else 'never'}"
        + (f", frames before the new level {pretrain}" if pretrain is not None else "")
        + f", {result['updates']} updates"
        + (f", stopped by the {stopped_by}" if stopped_by is not None else "")
        + f", {result['wall_s']:.1f} s"
        + (f"\n  adapted policy: {result['policy_path']}" if result.get("policy_path") else "")
        + (f", learning curve: {result['curve_path']}" if result.get("curve_path") else "")
        + (f"\n  to deploy: the greedy policy, entry \"greedy\" of {result['policy_path']} "
           "(a one-hot [states, actions] table; \"policy\" is the stochastic training table)"
           if result.get("policy_path") else "")
        + (f"\n  written (that greedy policy, checked state by state): "
           + ", ".join(f"{what} {result[key]}" for key, what in (
               ("sb3_path", "stable-baselines3 model"), ("torchrl_path", "TorchRL actor"))
               if result.get(key))
           if result.get("sb3_path") or result.get("torchrl_path") else "")
    )
