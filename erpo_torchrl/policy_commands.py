"""The policy commands of ``erpo``: ``erpo solve``, ``erpo eval`` and ``erpo export``, and the arguments of a
user's env and base policy that they share with ``erpo train``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from erpo_torchrl.paths import check_writable

__all__ = ["add_model_check", "add_user_env_options", "base_policy_source", "deep_policy_table",
           "check_export_path", "eval_command", "export_command", "give_base_policy",
           "given_env_name", "resolve_env",
           "save_train_exports", "solve_command", "write_export"]


def add_user_env_options(parser: argparse.ArgumentParser) -> None:
    """The options of a user's gymnasium env: its make kwargs, cap and discount."""
    parser.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE",
                        help="a keyword argument of gymnasium.make for a gymnasium id; "
                        "repeatable. VALUE is JSON or a Python literal (false, False, null, "
                        "None, 8, 0.5, [\"SFF\", \"FHG\"], '8x8'); a bare word is a string "
                        "only where the env's constructor parameter takes a string (map_name=8x8, "
                        "render_mode=ansi), else it is refused (is_slippery=flase)")
    parser.add_argument("--max-steps", type=int,
                        help="episode cap of a gymnasium id (default: the id's own TimeLimit), "
                        "or of a --layout map with --base-layout (default: its family's)")
    parser.add_argument("--model-check", action=argparse.BooleanOptionalAction, default=True,
                        help="for a gymnasium id with a model (a toy-text P table), compare the "
                        "model with 10,000 seeded steps of its step() first (about 0.15 s): a "
                        "model that is not exact is not used, and the env is evaluated by Monte "
                        "Carlo (default: on; --no-model-check trusts P as it is)")
    parser.add_argument("--gamma", type=float,
                        help="discount of a gymnasium id's returns (default 0.99), or of a "
                        "--layout map's with --base-layout (default: its family's; a shipped "
                        "level has its family's)")


def add_model_check(result: dict, env_id: str) -> None:
    """The result's ``model_check``: what the check of a user's env's model found
    (:func:`~erpo_torchrl.envs.model_check`), for an env that had one."""
    from erpo_torchrl.envs import model_check

    check = model_check(env_id)
    if check is not None:
        result["model_check"] = check


def base_policy_source(source: str, env_id: str):
    """``--base-policy``: ``base``, ``uniform``, a table file, an actor file of ``erpo export``,
    a TorchRL policy file (:mod:`~erpo_torchrl.modules.torchrl_file`) or a stable-baselines3
    model file (deep policies: tabulated over ``env_id``'s states)."""
    if source in ("base", "uniform") or not Path(source).is_file():
        return source  # make_base_policy names what is wrong
    deep = deep_policy_table(source, env_id)
    return source if deep is None else deep[0]


def give_base_policy(env_id: str, source: str) -> None:
    """Reads ``--base-policy`` for a user's env and gives it to the env
    (:func:`~erpo_torchrl.envs.set_base_policy`): what its baselines start from and report."""
    from erpo_torchrl.builders import make_base_policy
    from erpo_torchrl.envs import set_base_policy, tabular_model

    model = tabular_model(env_id)
    table = make_base_policy(base_policy_source(source, env_id), env_id=env_id,
                             n_states=model.n_states, n_actions=model.n_actions)
    set_base_policy(env_id, table)


def deep_policy_table(path: str, env_id: str) -> tuple | None:
    """``(table, what the file is)`` of a deep policy file tabulated over ``env_id``'s states:
    an actor file of ``erpo export``, a TorchRL policy file or a stable-baselines3 model;
    ``None`` for any other file (a table file, or not a policy), nothing of it run.

    Raises:
        ValueError: a deep policy file that does not fit the env, naming both."""
    from erpo_torchrl.export import table_of_actor
    from erpo_torchrl.modules.sb3_file import is_sb3_file, sb3_table
    from erpo_torchrl.modules.torchrl_file import is_torchrl_policy_file, torchrl_policy_table

    actor = table_of_actor(path)
    if actor is not None:
        sizes = _sizes(env_id)
        if tuple(actor.shape) != (sizes["n_states"], sizes["n_actions"]):
            raise ValueError(f"{path} is an actor file of {actor.shape[0]} states and "
                             f"{actor.shape[1]} actions; the env has {sizes['n_states']} states "
                             f"and {sizes['n_actions']} actions.")
        return actor, "actor file of erpo export"
    if is_torchrl_policy_file(path):
        return torchrl_policy_table(path, **_sizes(env_id)), "TorchRL policy file"
    if is_sb3_file(path):
        return sb3_table(path, **_sizes(env_id)), "stable-baselines3 model"
    return None


# what `erpo export --to` and `erpo train --save-sb3/--save-torchrl` write, in words
EXPORT_KINDS = {
    "torchrl": "TorchRL actor file (a ProbabilisticActor, one linear layer on the one-hot state)",
    "sb3": "stable-baselines3 PPO model (MlpPolicy, net_arch [])",
}


def check_export_path(to: str, out: str | Path, option: str) -> None:
    """Refuses, before anything is written or run, a path that ``to`` (``"sb3"`` or
    ``"torchrl"``) cannot be written to: a stable-baselines3 model not ending in ``.zip``, or
    an existing directory. ``option`` names the option that gave it in the message.

    Raises:
        ValueError: the path, named, and why.
    """
    if to == "sb3" and Path(out).suffix != ".zip":
        raise ValueError(f"{option} {out}: a stable-baselines3 model file ends in .zip "
                         f"(stable-baselines3 would add it), e.g. {option} model.zip.")
    if Path(out).is_dir():
        raise ValueError(f"{option} {out} cannot be written: Is a directory (give the file "
                         f"to write, e.g. {option} "
                         f"{Path(out) / ('model.zip' if to == 'sb3' else 'actor.pt')}).")
    check_writable(out, option, kind="file")  # under a file, read-only, ...


def write_export(table, out: str | Path, *, to: str, env_id: str, sizes: dict) -> tuple:
    """Writes ``table`` as ``to`` (``"torchrl"``: an actor file; ``"sb3"``: a stable-baselines3
    PPO model) for ``env_id`` to ``out``, atomically: the file is read back as ``--base-policy``
    and ``erpo eval`` read it (no pickle) and checked state by state against ``table``
    (:func:`~erpo_torchrl.export.check_export`) before it replaces ``out``. Returns ``(the
    table as the file reads back, the check)``; the one writer of ``erpo export`` and of
    ``erpo train --save-torchrl/--save-sb3``.

    Raises:
        ExportCheckError: a file that does not act as ``table`` (not written).
        ValueError, OSError: a file that cannot be written there.
    """
    from erpo_torchrl.export import (
        check_export,
        export_actor,
        export_sb3,
        table_of_actor,
        written_atomically,
    )
    from erpo_torchrl.modules.sb3_file import sb3_table

    if to == "torchrl":
        def write(tmp):
            export_actor(table, tmp, env_id=env_id)
        read = table_of_actor
    else:
        def write(tmp):
            export_sb3(table, tmp, env_id=env_id)

        def read(tmp):  # as --base-policy and erpo eval read it: no pickle
            return sb3_table(tmp, **sizes)

    def checked(tmp):  # the file as it reads back, state by state against the table
        exported = read(tmp)
        return exported, check_export(table, exported)

    return written_atomically(out, write, checked)


def save_train_exports(args: argparse.Namespace, env_id: str, policy_path: str | Path) -> dict:
    """What ``erpo train --save-sb3 FILE.zip`` and ``--save-torchrl FILE.pt`` write after a
    run: the run's deployable policy (entry ``"greedy"`` of its ``policy.pt``), as
    ``erpo export --to sb3/--to torchrl`` writes it (:func:`write_export`). Returns the
    result's entries: ``"sb3_path"`` and ``"torchrl_path"``, those written.

    Raises:
        ExportCheckError, ValueError, OSError: as :func:`write_export`.
    """
    from erpo_torchrl.tabular import load_table

    wanted = [(to, out) for to, out in (("sb3", getattr(args, "save_sb3", None)),
                                        ("torchrl", getattr(args, "save_torchrl", None)))
              if out is not None]
    if not wanted:
        return {}
    sizes = _sizes(env_id)
    table = load_table(policy_path, **sizes, entry="greedy")
    written = {}
    for to, out in wanted:
        write_export(table, out, to=to, env_id=env_id, sizes=sizes)
        written[f"{to}_path"] = str(out)
    return written


def export_command(args: argparse.Namespace) -> int:
    import time

    from erpo_torchrl.export import ExportCheckError

    started = time.perf_counter()
    out = args.out or ("actor.pt" if args.to == "torchrl" else "model.zip")
    try:
        check_export_path(args.to, out, "--out")
        env_id = resolve_env(args)
        sizes = _sizes(env_id)
        table, which, source = _export_table(args.policy, args.table, sizes)
    except (KeyError, FileNotFoundError, ValueError) as err:
        print(f"erpo export: {err.args[0]}", file=sys.stderr)
        return 2
    kind = EXPORT_KINDS[args.to]
    try:
        exported, check = write_export(table, out, to=args.to, env_id=env_id, sizes=sizes)
    except ExportCheckError as err:
        print(f"erpo export: {out} not written: {err}", file=sys.stderr)
        return 1
    except ValueError as err:
        print(f"erpo export: {err.args[0]}", file=sys.stderr)
        return 2
    except OSError as err:  # a folder, or a place that cannot be written
        print(f"erpo export: --out {out} cannot be written: {err.strerror or err}.",
              file=sys.stderr)
        return 2
    seconds = time.perf_counter() - started
    returns = _returns(env_id, {"actor": exported, "table": table}, gamma=args.gamma)
    result = {"env": args.env_id, "to": args.to, "actor_path": str(out),
              "policy_path": str(args.policy), "table": which, "table_from": source,
              "seconds": round(seconds, 3), "check": check, **returns}
    return _emit(result, as_json=args.json, text=(
        f"{out}: the {which} table of {args.policy} ({source}) as a {kind}, written exactly in "
        f"{seconds:.2f} s: greedy action equal in {check['greedy_equal']}/{check['states']} "
        f"states, probabilities within {check['max_prob_error']:.1e}; return "
        f"{result['actor_return']:.4f} (the table's {result['table_return']:.4f}, V* "
        f"{_number(result['optimal_return'])}; {_how(result)})"))


def _export_table(path: str, which: str | None, sizes: dict) -> tuple:
    """``(table, which, where it comes from)``: the table of ``erpo export --table``: a file's
    ``"greedy"`` entry (the default where it has one) or its ``"policy"`` table (or only one);
    ``greedy`` of a file with no such entry is its table's greedy policy."""
    from erpo_torchrl.tabular import greedy_policy, load_table

    has_greedy = _has_tensor_entry(path, "greedy")
    which = which or ("greedy" if has_greedy else "policy")
    if which == "greedy" and has_greedy:
        return load_table(path, **sizes, entry="greedy"), which, "its 'greedy' entry"
    table = load_table(path, **sizes)
    single = not _has_tensor_entry(path, "policy")
    if which == "greedy":
        return greedy_policy(table), which, (
            "the greedy policy of its " + ("table" if single else "'policy' entry")
            + ", as it has no 'greedy' entry")
    return table, which, "its table" if single else "its 'policy' entry"


def _has_tensor_entry(path: str, name: str) -> bool:
    """Whether ``path`` is a ``torch.save``'d dict with a tensor ``name`` entry (read with no
    pickle; any other file: ``False``)."""
    import torch

    if Path(path).suffix == ".npy":
        return False
    try:
        content = torch.load(path, weights_only=True, map_location="cpu")
    except Exception:  # noqa: BLE001  not a torch file: load_table names what it is
        return False
    return isinstance(content, dict) and isinstance(content.get(name), torch.Tensor)


def resolve_env(args: argparse.Namespace) -> str:
    """The id of ``erpo train``/``erpo eval``'s env: a registered level (or a layout file of its
    family), else any gymnasium id with a model, registered as a level with its make kwargs,
    else a gymnasium id with no model (with make kwargs or ``--max-steps``: registered under a
    new id that makes it with them).

    A model is checked against sampled ``step()`` transitions first (unless
    ``--no-model-check``): one that is not exact is not used, a note on stderr says why, and the
    env is evaluated by Monte Carlo as an env with no model (:func:`~erpo_torchrl.envs.model_check`
    gives the outcome, the result's ``model_check``)."""
    from erpo_torchrl import envs
    from erpo_torchrl.envs import get_level, level_ids
    from erpo_torchrl.envs.user_kwargs import parse_env_kwargs

    if getattr(args, "base_layout", None) is not None and getattr(args, "layout", None) is None:
        raise ValueError("--base-layout (the old map) needs --layout (the new one).")
    if getattr(args, "layout", None) is not None:
        if args.env_kwarg:
            raise ValueError(f"--env-kwarg {args.env_kwarg[0]}: make kwargs are for a gymnasium "
                             "id; a --layout level is its family's env on your map (give the "
                             "map in the layout file).")
        # a family's name (erpo/FrozenLake) stands for its level 0
        family = {f"erpo/{get_level(i).family}": i for i in reversed(level_ids())
                  if get_level(i).level == 0}
        return envs.register_layout(family.get(args.env_id, args.env_id), args.layout,
                                    base_layout=getattr(args, "base_layout", None),
                                    gamma=args.gamma, max_steps=args.max_steps)
    if args.env_id.startswith("erpo/") and args.env_id not in level_ids():
        get_level(args.env_id)  # an unknown level: its message names the closest ids
    kwargs = parse_env_kwargs(args.env_id, args.env_kwarg or [])
    if args.env_id in level_ids() and not kwargs and args.max_steps is None and args.gamma is None:
        return args.env_id
    failed = None
    try:
        return envs.register_gym_env(args.env_id, kwargs=kwargs, max_steps=args.max_steps,
                                     gamma=0.99 if args.gamma is None else args.gamma,
                                     check_model=getattr(args, "model_check", True))
    except envs.InexactModelError as err:
        failed = err.reason
        command = getattr(args, "command", "train")
        if command != "solve":  # solve refuses it, saying why
            given = f" with {kwargs}" if kwargs else ""
            print(f"erpo {command}: note: the model (P) of {args.env_id}{given} is not what its "
                  f"step() does, so it is not used: {failed}. Its returns are Monte-Carlo "
                  "estimates (evaluation \"monte-carlo\", no V*); --no-model-check trusts the "
                  "model.", file=sys.stderr)
    except envs.NoModelError:
        pass
    # no model, or not an exact one: trained on GymEnv, evaluated by Monte Carlo
    env_id = envs.register_gym_variant(args.env_id, kwargs=kwargs, max_steps=args.max_steps,
                                       model_failed=failed)
    from erpo_torchrl.trainers.evaluation import episode_cap

    if episode_cap(env_id) is None:
        raise ValueError(
            f"{args.env_id!r} has no model and no episode cap (no TimeLimit): give it one with "
            "--max-steps N, or an episode that never ends never counts."
        )
    return env_id


def eval_command(args: argparse.Namespace) -> int:
    from erpo_torchrl.tabular import greedy_policy, table_sha256

    found = _env_and_table(args, "eval")
    if found is None:
        return 2
    env_id, kind, table = found
    tables = {"": table, "greedy": greedy_policy(table.double())}
    result = {
        "env": given_env_name(args, env_id),
        "policy_path": str(args.policy),
        "policy_kind": kind,
        **_returns(env_id, tables, gamma=args.gamma),
        **_episode_figures(env_id, tables, gamma=args.gamma),
        "table_sha256": table_sha256(table),
    }
    how = ("exact, on the model" if result["episode_figures"] == "exact"
           else f"Monte Carlo, {result['mc_episodes']} seeded episodes")
    return _emit(result, as_json=args.json, text=(
        f"{result['env']}: policy {result['policy_path']} ({kind}): return "
        f"{result['return']:.4f}, greedy {result['greedy_return']:.4f}, optimal V* "
        f"{_number(result['optimal_return'])} ({_how(result)}; gamma {result['gamma']}, cap "
        f"{result['max_steps']})\n" + "\n".join(
            f"  {name}: episode reward {result[f'{p}mean_reward']:.4f} +/- "
            f"{result[f'{p}std_reward']:.4f}, return std {result[f'{p}return_std']:.4f}, "
            f"success rate {result[f'{p}success_rate']:.4f}, episode length "
            f"{result[f'{p}mean_ep_length']:.2f} ({how})"
            for name, p in (("policy", ""), ("greedy", "greedy_")))))


def _episode_figures(env_id: str, tables: dict, *, gamma: float | None) -> dict:
    """The episode figures of ``tables`` (:mod:`~erpo_torchrl.trainers.episode_figures`;
    ``{name: table}``, each written ``<name>_<figure>``, or ``<figure>`` for the name ``""``) and
    ``episode_figures``: ``"exact"`` on the level's model, else ``"monte-carlo"``, from the
    episodes of the Monte-Carlo returns (:data:`MONTE_CARLO_EPISODES`, seeded from
    ``episode_seed``)."""
    from erpo_torchrl.trainers.episode_figures import (
        FIGURES,
        exact_episode_figures,
        monte_carlo_episode_figures,
    )
    from erpo_torchrl.trainers.evaluation import (
        MONTE_CARLO_EPISODES,
        UNCAPPED_LIMIT,
        episode_cap,
    )

    if env_id in _level_ids():
        from erpo_torchrl.envs import tabular_model

        model = tabular_model(env_id)
        cap = model.max_steps or UNCAPPED_LIMIT
        figures = {n: exact_episode_figures(model, t, max_steps=cap) for n, t in tables.items()}
        extra = {"episode_figures": "exact"}
    else:
        import gymnasium as gym

        figures = {n: monte_carlo_episode_figures(
            lambda: gym.make(env_id), t, episodes=MONTE_CARLO_EPISODES,
            gamma=0.99 if gamma is None else gamma, seed=0,
            max_steps=episode_cap(env_id) or UNCAPPED_LIMIT) for n, t in tables.items()}
        extra = {"episode_figures": "monte-carlo", "episode_seed": 0}
    return {**{f"{n}_{f}" if n else f: figures[n][f] for n in tables for f in FIGURES}, **extra}


def solve_command(args: argparse.Namespace) -> int:
    from erpo_torchrl.envs import get_level, level_ids, model_check, tabular_model
    from erpo_torchrl.tabular import save_table, table_sha256, value_iteration

    try:
        env_id = resolve_env(args)
        if env_id not in level_ids():
            failed = model_check(env_id)
            why = ("exposes no model" if failed is None else
                   f"has a model that is not exact ({failed}; --no-model-check solves it anyway)")
            raise ValueError(f"{args.env_id!r} {why}, so it has no value iteration: "
                             "its base policy must come from elsewhere (a table, a TorchRL "
                             "policy file or a stable-baselines3 model).")
    except (KeyError, FileNotFoundError, ValueError) as err:
        print(f"erpo solve: {err.args[0]}", file=sys.stderr)
        return 2
    solution = value_iteration(tabular_model(env_id))
    table = solution.policy.float()
    out = Path(args.out)
    if out.suffix == ".npy":
        import numpy as np

        out.parent.mkdir(parents=True, exist_ok=True)
        np.save(out, table.numpy())
    else:
        save_table(out, table)
    spec = get_level(env_id)
    result = {"env": given_env_name(args, env_id),
              "policy_path": str(out), "optimal_return": solution.optimal_return,
              "table_sha256": table_sha256(table), "gamma": spec.gamma,
              "max_steps": spec.max_steps}
    if model_check(env_id) is not None:
        result["model_check"] = model_check(env_id)
    return _emit(result, as_json=args.json, text=(
        f"{out}: the optimal policy of {result['env']} (value iteration on its model), V* "
        f"{solution.optimal_return:.4f} (gamma {spec.gamma}, cap {spec.max_steps})"))


def _returns(env_id: str, tables: dict, *, gamma: float | None) -> dict:
    """The returns of ``tables`` (``{name: table}``, written ``<name>_return``, or ``return``
    for the name ``""``), ``optimal_return``, ``converged`` (of ``"greedy"``), ``gamma``,
    ``max_steps`` and ``evaluation``: exact on the level's model, else estimated by Monte Carlo
    (``null`` V* and ``converged``, a standard error beside each return)."""
    from erpo_torchrl.envs import get_level, model_check, tabular_model
    from erpo_torchrl.tabular import evaluate_policy, value_iteration
    from erpo_torchrl.trainers import is_converged

    names = {name: f"{name}_return" if name else "return" for name in tables}
    check = {"model_check": model_check(env_id)} if model_check(env_id) is not None else {}
    if env_id in _level_ids():
        model, spec = tabular_model(env_id), get_level(env_id)
        optimal = value_iteration(model).optimal_return
        result = {names[n]: evaluate_policy(model, t) for n, t in tables.items()}
        result.update(optimal_return=optimal, evaluation="exact", gamma=spec.gamma,
                      max_steps=spec.max_steps)
        if "greedy" in tables:
            result["converged"] = is_converged(result["greedy_return"], optimal)
        return {**result, **check}
    from erpo_torchrl.trainers.evaluation import (
        MONTE_CARLO_EPISODES,
        episode_cap,
        monte_carlo_estimates,
    )

    gamma = 0.99 if gamma is None else gamma
    result = {}
    for name, (mean, stderr) in monte_carlo_estimates(env_id, tables, gamma=gamma).items():
        result[names[name]], result[f"{names[name]}_stderr"] = mean, stderr
    result.update(optimal_return=None, evaluation="monte-carlo", mc_episodes=MONTE_CARLO_EPISODES,
                  gamma=gamma, max_steps=episode_cap(env_id))
    if "greedy" in tables:
        result["converged"] = None
    return {**result, **check}


def _how(result: dict) -> str:
    return ("exact, on the model" if result["evaluation"] == "exact"
            else f"Monte Carlo, {result['mc_episodes']} episodes")


def _number(value: float | None) -> str:
    return "unknown (no model)" if value is None else f"{value:.4f}"


def _level_ids() -> list[str]:
    from erpo_torchrl.envs import level_ids

    return level_ids()


def _env_and_table(args: argparse.Namespace, command: str):
    """``(env id, what the --policy file is, its table)`` of ``erpo eval``: a table file or a
    deep policy file (:func:`deep_policy_table`, tabulated), or ``None`` once the reason is
    printed."""
    from erpo_torchrl.tabular import load_table

    try:
        env_id = resolve_env(args)
        sizes = _sizes(env_id)
        if not Path(args.policy).is_file():
            raise ValueError(f"no policy file {str(args.policy)!r}.")
        deep = deep_policy_table(args.policy, env_id)
        kind, table = deep[::-1] if deep is not None else ("table",
                                                            load_table(args.policy, **sizes))
    except (KeyError, FileNotFoundError, ValueError) as err:
        print(f"erpo {command}: {err.args[0]}", file=sys.stderr)
        return None
    return env_id, kind, table


def given_env_name(args: argparse.Namespace, env_id: str) -> str:
    """The env's name in a command's output: as the user gave it for a user's env (registered
    under ``erpo-user/...``), the level's id otherwise."""
    return args.env_id if env_id.startswith("erpo-user/") else env_id


def _sizes(env_id: str) -> dict:
    """``n_states`` and ``n_actions`` of a gymnasium id's ``Discrete`` spaces."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        return {"n_states": int(env.observation_space.n), "n_actions": int(env.action_space.n)}
    finally:
        env.close()


def _emit(result: dict, *, as_json: bool, text: str) -> int:
    """Prints a command's result, as one JSON line or as ``text``; the exit status."""
    print(json.dumps(result) if as_json else text)
    return 0
