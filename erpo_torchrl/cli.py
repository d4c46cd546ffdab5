"""The ``erpo`` command line."""

from __future__ import annotations

import argparse
import signal
import sys

# building the parser reads these two tables only: no torch, no TorchRL
from erpo_torchrl.baselines import REGISTRY
from erpo_torchrl.baselines.hparams import hparam_file
from erpo_torchrl.collector_options import add_collector_options
from erpo_torchrl.options import FAMILY_DEFAULTS, PRESETS, Option, options
from erpo_torchrl.paths import check_writable, os_error_line
from erpo_torchrl.policy_commands import (
    add_user_env_options,
    eval_command,
    export_command,
    solve_command,
)
from erpo_torchrl.train_command import SHARED_OPTIONS, load_torchrl, train_command, what_was_saved
from erpo_torchrl.train_output import add_run_dir_options, add_save_options

__all__ = ["build_parser", "main"]


def _sweep(args: argparse.Namespace) -> int:
    from erpo_torchrl.level_commands import sweep_command

    return sweep_command(args)


def _envs(args: argparse.Namespace) -> int:
    from erpo_torchrl.level_commands import envs_command

    return envs_command(args)


def _show(args: argparse.Namespace) -> int:
    from erpo_torchrl.show import show_command

    return show_command(args)


def _bench(args: argparse.Namespace) -> int:
    if args.which == "checkpoint":
        from erpo_torchrl.benchmark import checkpoint

        return checkpoint.main(args.rest)
    if args.which in ("run", "report"):
        from erpo_torchrl.benchmark import commands

        return (commands.run_main if args.which == "run" else commands.report_main)(args.rest)
    if args.which == "baselines":
        from erpo_torchrl.benchmark import speed

        return speed.main(args.rest)
    if args.which == "ray":
        from erpo_torchrl.benchmark import ray_scaling

        return ray_scaling.main(args.rest)
    if args.which == "scale":
        from erpo_torchrl.benchmark import scale

        return scale.main(args.rest)
    from erpo_torchrl.benchmark import throughput

    return throughput.main(args.rest, prog="erpo bench throughput")


def build_parser() -> argparse.ArgumentParser:
    """The parser of the ``erpo`` command, a subparser per command (train, sweep, solve, eval,
    export, show, envs, bench); building it imports no torch."""
    parser = argparse.ArgumentParser(
        prog="erpo", description="Evolutionary Robust Policy Optimization on TorchRL."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_train_command(sub)
    _add_sweep_command(sub)
    _add_policy_commands(sub)
    _add_envs_command(sub)
    _add_bench_command(sub)
    return parser


def _add_train_command(sub) -> None:
    """``erpo train``: ERPO or a baseline on one env."""
    train = sub.add_parser(
        "train",
        help="adapt the family's base policy to ENV_ID with ERPO",
        description="Adapts the base policy of ENV_ID's family (value iteration on level 0) to "
        "ENV_ID with ERPO; every return printed is exact, computed on the level's tabular model.",
    )
    train.add_argument("env_id", help="a level (e.g. erpo/FrozenLake-L2-v0; erpo envs lists them), "
                       "or any gymnasium id with discrete spaces and a model (a toy-text P "
                       "table), e.g. FrozenLake8x8-v1 or my_module:MyEnv-v0")
    add_user_env_options(train)
    train.add_argument(
        "--base-policy", default="base",
        help="the policy that was optimal before the change: base (value iteration on the "
        "family's level 0; the default, levels only), uniform, or a file of a [n_states, "
        "n_actions] table (.npy, or a torch.save'd tensor or dict with a 'policy' entry, such as "
        "a run's policy.pt), an actor file of erpo export, or a stable-baselines3 model .zip "
        "(PPO, A2C, DQN with their MlpPolicy; tabulated); no pickle is read")
    train.add_argument(
        "--layout",
        help="a layout file of ENV_ID's family (the format of envs/<family>/L0.txt): adapt the "
        "base policy to it instead of to ENV_ID's own layout; of L0's size, or of --base-layout's",
    )
    train.add_argument(
        "--base-layout",
        help="with --layout: the old map, a layout file of the family of any size it allows; the "
        "base policy is value iteration on it instead of on the family's level 0",
    )
    train.add_argument(
        "--algo",
        choices=("erpo", *REGISTRY),
        default="erpo",
        help="erpo (default), or a baseline measured the same way: "
        + "; ".join(f"{b.name} ({b.summary})" for b in REGISTRY.values())
        + ". Their hyperparameters: erpo_torchrl/baselines/hparams/*.yaml; --total-frames and "
        "--num-envs override them",
    )
    train.add_argument("--seed", type=_seed, default=0, help="seeds torch, the env and the "
                       "trainer: an integer in [0, 2**63) (default 0)")
    train.add_argument("--json", action="store_true", help="print the result as one JSON line")
    train.add_argument(
        "--backend",
        choices=("tabular", "gym"),
        default="tabular",
        help="tabular: the batched env over the exact model (default); gym: GymEnv",
    )
    _add_schema_options(train)
    train.add_argument("--preset", choices=tuple(PRESETS),
                       help="named setting of the objective, applied over the family's "
                       "defaults: model (the default), episode (the paper's rule with "
                       "whole-episode returns), paper (its literal reading), planner (one "
                       "copy, acting on the optimistic planner, updates when the model changed)")
    add_collector_options(train)
    _add_threads_option(train)
    _add_train_output_options(train)
    train.set_defaults(func=train_command)


def _add_train_output_options(train: argparse.ArgumentParser) -> None:
    """What ``erpo train`` writes and shows: its logger, run directory, checkpoint, progress
    bar and exports."""
    train.add_argument(
        "--logger",
        choices=("csv", "tensorboard", "none"),
        default="csv",
        help="TorchRL logger of the training metrics (default csv, under --log-dir)",
    )
    add_run_dir_options(train)
    train.add_argument("--checkpoint", metavar="DIR",
                       help="the run's directory, with its checkpoint (saved every 10,000 "
                       "frames, at the end, and on SIGINT/SIGTERM; read with no pickle): the "
                       "logs, policy.pt and curve.png go there too. A DIR that holds a "
                       "checkpoint is refused unless --resume")
    train.add_argument("--resume", action="store_true",
                       help="continue the run of the checkpoint in --checkpoint DIR (the same "
                       "command; --total-frames may be raised): on the tabular backend it ends "
                       "with exactly the table of an uninterrupted run")
    train.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show a progress bar (default: when stderr is a terminal)",
    )
    add_save_options(train)


def _add_sweep_command(sub) -> None:
    """``erpo sweep``: runs over levels, seeds and variants, summarised against ``V*``."""
    sweep = sub.add_parser(
        "sweep",
        help="run ERPO over levels, seeds and option variants; summarise against V*",
    )
    sweep.add_argument("env_ids", nargs="*", help="levels, e.g. erpo/FrozenLake-L1-v0 (or "
                       "generated ids, e.g. erpo/RandomLake-n8-wall-d10-h0.1-p0-s3-v0)")
    sweep.add_argument("--generated", action="append", metavar="SPEC",
                       help="also sweep instances of a generator of changed envs: "
                       "'RandomLake:size=8,detour=10' (keys size, kind, detour, holes, slip) or "
                       "'Garnet:states=100,gap=1-5' (keys states, actions, branching, changes, "
                       "kind, gap); see docs/environments.md; repeatable")
    sweep.add_argument("--instances", default="0-9",
                       help="with --generated: the instance seeds, e.g. 0-99 (default 0-9)")
    sweep.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,3,7 (default 0-4)")
    sweep.add_argument(
        "--variant",
        action="append",
        help="config overrides compared side by side, e.g. 'counting=occurrence'; repeatable; "
        "'' is the defaults (the one variant when none is given, unless --no-erpo)",
    )
    sweep.add_argument("--no-erpo", action="store_true",
                       help="run no ERPO variant: only the --algo baselines")
    sweep.add_argument("--set", help="overrides applied to every variant, e.g. 'total_frames=1e5'")
    sweep.add_argument("--algo", action="append", choices=tuple(REGISTRY),
                       help="a baseline run on the same levels and seeds with the family's frame "
                       "budget, e.g. qlearning, qlearning-b; repeatable")
    sweep.add_argument("--jobs", type=int, default=1,
                       help="worker processes, one torch thread each (default 1)")
    sweep.add_argument("--stop-when-stable", type=int, metavar="FRAMES",
                       help="end each run once its greedy policy has stayed within 1%% of V* "
                       "for FRAMES frames (default: run the whole budget)")
    sweep.add_argument("--backend", choices=("tabular", "gym"), default="tabular",
                       help="as erpo train --backend (default tabular)")
    sweep.add_argument("--json", action="store_true",
                       help="print the runs, the summary and the per-level summary as one JSON object")
    _add_threads_option(sweep)
    sweep.set_defaults(func=_sweep)


def _add_policy_commands(sub) -> None:
    """``erpo solve``, ``eval``, ``export`` and ``show``: the commands on one env and a policy."""
    solve = _policy_command(
        sub, "solve", solve_command, env="a level or a gymnasium id with a model",
        help="write the optimal policy of an env's model: a base policy for erpo train",
        description="Runs value iteration on ENV_ID's tabular model and writes its optimal "
        "policy as a table (.npy, else torch.save'd plain tensors): the policy that was optimal "
        "before a change, for erpo train --base-policy.",
    )
    solve.add_argument("--out", required=True, help="the table file written (.npy or .pt)")

    evaluate = _policy_command(
        sub, "eval", eval_command,
        help="evaluate a policy (a table, a TorchRL file, an SB3 model): exactly on an env's "
        "model, else by Monte Carlo",
        description="Evaluates a policy exactly on ENV_ID's tabular model: its return, its "
        "greedy policy's return, and V*, and for both stable-baselines3's figures: the mean and "
        "standard deviation of the episode reward, the success rate (episodes that end in a "
        "terminal state on a positive reward) and the mean episode length, exact too. An env "
        "with no model is evaluated by Monte Carlo (1,000 seeded episodes, with standard "
        "errors; no V*).",
    )
    evaluate.add_argument("--policy", required=True,
                          help="the policy file, any that erpo train --base-policy takes: a "
                          "table (.npy, or a torch.save'd tensor or dict with a 'policy' entry, "
                          "such as a run's policy.pt), an actor file of erpo export, a TorchRL "
                          "policy file, or a stable-baselines3 model .zip (PPO, A2C, DQN with "
                          "their MlpPolicy, on Discrete spaces); no pickle is read")

    export = _policy_command(
        sub, "export", export_command,
        help="write a policy table exactly as a deep policy: a TorchRL actor or an SB3 model",
        description="Writes a table exactly as a deep policy over the one-hot observation: one "
        "linear layer whose logits are the table's log-probabilities, as a TorchRL "
        "ProbabilisticActor (the actor of this project's PPO; plain tensors, no pickle) or a "
        "stable-baselines3 PPO model (MlpPolicy, net_arch []). The file is read back and checked "
        "state by state (the greedy action, and every probability to 1e-6) before it replaces "
        "--out; it is also a --base-policy of erpo train and a --policy of erpo eval.",
    )
    export.add_argument("--policy", required=True, help="the table file, e.g. a run's policy.pt")
    export.add_argument("--table", choices=("greedy", "policy"),
                        help="which table of the file: greedy, its 'greedy' entry (a run's "
                        "policy.pt has one: the policy to deploy; the default where the file "
                        "has one), or policy, its 'policy' entry or only table (the default "
                        "otherwise); greedy of a file with no 'greedy' entry is its table's "
                        "greedy policy")
    export.add_argument("--to", choices=("torchrl", "sb3"), default="torchrl",
                        help="torchrl: a TorchRL actor file (plain tensors); sb3: a "
                        "stable-baselines3 PPO model (.zip) (default torchrl)")
    export.add_argument("--out", help="the file written (default actor.pt, or model.zip with "
                        "--to sb3, which must end in .zip)")

    show = _policy_command(
        sub, "show", _show,
        help="draw a policy's greedy path on the map of a grid level (text; a PNG with --png)",
        description="Traces a policy's greedy path from the start: every step takes its most "
        "probable action and lands on the most likely next state (on the env's exact model), up "
        "to the episode cap. On a grid (FrozenLake, CliffWalking, the minigrid families, a "
        "generated lake) the path is marked on the map; any other env (Taxi, a Garnet, a user's "
        "env) is shown as its sequence of state and action indices, and an env with no model "
        "as one greedy episode sampled with seed 0.",
    )
    show.add_argument("--policy", required=True,
                      help="the policy file, any that erpo eval --policy takes (a table, such "
                      "as a run's policy.pt or erpo solve's, an actor file of erpo export, a "
                      "TorchRL policy file, a stable-baselines3 model .zip)")
    show.add_argument("--png", metavar="OUT.png",
                      help="also draw the path on the level's picture, as a PNG (grids only)")


def _add_envs_command(sub) -> None:
    """``erpo envs``: every family and level."""
    envs = sub.add_parser(
        "envs", help="list every family and level with its exact V*, base and random returns"
    )
    envs.add_argument("--json", action="store_true", help="print one JSON list")
    envs.add_argument(
        "--draw",
        metavar="DIR",
        help="also draw every level as DIR/<family>-L<k>.png (layout, base policy's and an "
        "optimal path)",
    )
    envs.set_defaults(func=_envs)


def _add_bench_command(sub) -> None:
    """``erpo bench``: the benchmarks, each with its own arguments."""
    bench = sub.add_parser("bench", help="benchmarks: run, report, throughput, checkpoint, "
                           "baselines, ray, scale")
    bench.add_argument("which", choices=("run", "report", "throughput", "checkpoint",
                                         "baselines", "ray", "scale"),
                       help="run: the cells of the paper's Table 1 (resumable); report: its "
                       "tables and figures; throughput: the envs' and ERPO's frames per second; "
                       "checkpoint: a run with and without one; baselines: TorchRL's deep "
                       "baselines against stable-baselines3's; ray: ERPO and the cells on Ray "
                       "workers beside local ones; scale: the model, value iteration, exact "
                       "evaluation, the env and ERPO on lakes of 10^2 to 10^6 states")
    bench.add_argument("rest", nargs=argparse.REMAINDER,
                       help="see erpo bench <which> --help")
    bench.set_defaults(func=_bench)


# the paths each command writes (attribute, option, "dir" or "file"), checked before any work
_WRITES = {
    # (the export files, --save-sb3, --save-torchrl and erpo export --out, are checked by
    # policy_commands.check_export_path, with what each kind of file needs besides)
    "train": (("checkpoint", "--checkpoint", "dir"), ("log_dir", "--log-dir", "dir"),
              ("out", "--out", "dir")),
    "solve": (("out", "--out", "file"),),
    "show": (("png", "--png", "file"),),
    "envs": (("draw", "--draw", "dir"),),
}


def main(argv: list[str] | None = None) -> int:
    # parsed (and --help answered, a wrong argument refused) before torch, TorchRL and gymnasium
    # are imported: the commands import them
    args = build_parser().parse_args(argv)
    if getattr(args, "num_threads", None) is not None and args.num_threads < 1:
        print(f"erpo: --num-threads must be at least 1, got {args.num_threads}.", file=sys.stderr)
        return 2
    try:
        for attr, option, kind in _WRITES.get(args.command, ()):
            if getattr(args, attr, None) is not None:
                check_writable(getattr(args, attr), option, kind=kind)
    except ValueError as err:
        print(f"erpo {args.command}: {err}", file=sys.stderr)
        return 2
    try:
        if args.func is not train_command:  # it checks its arguments first
            load_torchrl(args)
        return args.func(args)
    except KeyboardInterrupt as err:  # before a run's own handling of signals, or a second one
        # (erpo_torchrl.entry turns SIGTERM into a KeyboardInterrupt too, naming it)
        signum = getattr(err, "signum", signal.SIGINT)
        print(f"erpo {args.command}: interrupted ({signal.Signals(signum).name}); "
              f"{what_was_saved(args)}.", file=sys.stderr)
        return 128 + signum
    except OSError as err:  # a file system fault met mid-way: disk full, a folder removed
        print(f"erpo {args.command}: {os_error_line(err)}; {what_was_saved(args)}.",
              file=sys.stderr)
        return 1


def _seed(text: str) -> int:
    """``--seed``: an integer torch can seed with."""
    from erpo_torchrl.options import check_seed

    try:
        return check_seed(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be an integer in [0, 2**63), got {text!r}") from None


def _add_schema_options(parser: argparse.ArgumentParser) -> None:
    """An option per field of the schema (:class:`~erpo_torchrl.options.ERPOConfig`), its help
    and its real default (per family, and per baseline for the shared ones) from there."""
    for option in options():
        flag = "--" + option.name.replace("_", "-")
        # argparse lists the choices itself
        allowed = "" if option.choices or option.type is bool else f"; {option.allowed()}"
        text = f"{option.help}{allowed}; default: {_default_text(option)}"
        text = text.replace("%", "%%")  # argparse formats help with %
        if option.type is bool:
            parser.add_argument(flag, action="store_const", const=True, help=text)
        else:
            parser.add_argument(flag, type=option.type, choices=option.choices, help=text)


def _default_text(option: Option) -> str:
    """The default of an option in words: ERPO's, then each family's that differs, then (for
    the options every algorithm takes) each baseline's."""
    text = _with_families(option.default, {f: v.get(option.name, option.default)
                                           for f, v in FAMILY_DEFAULTS.items()})
    if option.name in SHARED_OPTIONS:
        per_algo: dict[str, list[str]] = {}
        # each file read once: several baselines share one
        files = {name: hparam_file(name) for name in {b.hparams for b in REGISTRY.values()}}
        for baseline in REGISTRY.values():
            content = files[baseline.hparams]
            families = {f: v.get(option.name, content["defaults"][option.name])
                        for f, v in (content.get("families") or {}).items()}
            value = _with_families(content["defaults"][option.name], families)
            per_algo.setdefault(value, []).append(baseline.name)
        text = "erpo " + text + "; " + "; ".join(
            f"{', '.join(names)} {value}" for value, names in per_algo.items()
        )
    return text


def _with_families(default, per_family: dict) -> str:
    """``"default (Family value, ...)"`` for the families whose value differs."""
    differ = [f"{family} {value}" for family, value in per_family.items() if value != default]
    return f"{default}" + (f" ({', '.join(differ)})" if differ else "")


def _policy_command(sub, name: str, func, *, env: str = "a level or any gymnasium id",
                    **texts: str) -> argparse.ArgumentParser:
    """A subcommand on one env and a policy table: its env id, the user's env options and
    ``--json``; the caller adds the rest."""
    parser = sub.add_parser(name, **texts)
    parser.add_argument("env_id", help=f"{env}, as erpo train's")
    add_user_env_options(parser)
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line")
    parser.set_defaults(func=func)
    return parser


def _add_threads_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--num-threads",
        type=int,
        default=1,
        help="torch threads (default 1: a tabular run's tensors are small, and a second thread "
        "costs more than it brings, many times more on a busy machine)",
    )


if __name__ == "__main__":
    sys.exit(main())
