"""The policy commands of ``erpo``: ``erpo solve``, ``erpo eval`` and ``erpo export``, and the arguments of a
user's env and base policy that they share with ``erpo train``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_model_check", "add_user_env_options", "base_policy_source", "eval_command",
           "export_command", "resolve_env", "solve_command"]


def add_user_env_options(parser: argparse.ArgumentParser) -> None:
    """The options of a user's gymnasium env: its make kwargs, cap and discount."""
    parser.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE",
                        help="a keyword argument of gymnasium.make for a gymnasium id; "
                        "repeatable. VALUE is JSON or a Python literal (false, False, null, "
                        "None, 8, 0.5, [\"SFF\", \"FHG\"], '8x8'); a bare word is a string "
                        "only where the env's constructor parameter takes a string (map_name=8x8, "
                        "render_mode=ansi), else it is refused (is_slippery=flase)")
    parser.add_argument("--max-steps", type=int,
                        help="episode cap of a gymnasium id (default: the id's own TimeLimit)")
    parser.add_argument("--model-check", action=argparse.BooleanOptionalAction, default=True,
                        help="for a gymnasium id with a model (a toy-text P table), compare the "
                        "model with 10,000 seeded steps of its step() first (about 0.15 s): a "
                        "model that is not exact is not used, and the env is evaluated by Monte "
                        "Carlo (default: on; --no-model-check trusts P as it is)")
    parser.add_argument("--gamma", type=float,
                        help="discount of a gymnasium id's returns (default 0.99; a level has "
                        "its family's)")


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
    from erpo_torchrl.export import table_of_actor
    from erpo_torchrl.modules.sb3_file import is_sb3_file, sb3_table
    from erpo_torchrl.modules.torchrl_file import is_torchrl_policy_file, torchrl_policy_table

    actor = table_of_actor(source)
    if actor is not None:
        return actor
    if is_torchrl_policy_file(source):
        return torchrl_policy_table(source, **_sizes(env_id))
    if is_sb3_file(source):
        return sb3_table(source, **_sizes(env_id))
    return source


def export_command(args: argparse.Namespace) -> int:
    from erpo_torchrl.export import export_actor, export_sb3
    from erpo_torchrl.modules import policy_table
    from erpo_torchrl.modules.sb3_file import sb3_table
    from erpo_torchrl.tabular import greedy_policy

    found = _env_and_table(args, "export")
    if found is None:
        return 2
    env_id, sizes, table = found
    out = args.out or ("actor.pt" if args.to == "torchrl" else "model.zip")
    if args.to == "torchrl":
        actor, loss = export_actor(table, out, env_id=env_id)
        distilled = policy_table(actor, **sizes)
    else:  # read back as --base-policy reads it: no pickle
        _, loss = export_sb3(table, out, env_id=env_id)
        distilled = sb3_table(out, **sizes)
    returns = _returns(env_id, {"actor": distilled, "table_greedy": greedy_policy(table.double())},
                       gamma=args.gamma)
    result = {"env": args.env_id, "to": args.to, "actor_path": str(out), "cross_entropy": loss,
              **returns}
    kind = "TorchRL MLP actor" if args.to == "torchrl" else "stable-baselines3 PPO model"
    return _emit(result, as_json=args.json, text=(
        f"{out}: a {kind} fitted to {args.policy}'s greedy policy: {_how(result)} return "
        f"{result['actor_return']:.4f} (the table's greedy policy "
        f"{result['table_greedy_return']:.4f}, V* {_number(result['optimal_return'])})"))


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
                                    base_layout=getattr(args, "base_layout", None))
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
    env_id, _, table = found
    result = {
        "env": args.env_id if env_id.startswith("erpo-user/") else env_id,
        "policy_path": str(args.policy),
        **_returns(env_id, {"": table, "greedy": greedy_policy(table.double())},
                   gamma=args.gamma),
        "table_sha256": table_sha256(table),
    }
    return _emit(result, as_json=args.json, text=(
        f"{result['env']}: policy {result['policy_path']}: return {result['return']:.4f}, greedy "
        f"{result['greedy_return']:.4f}, optimal V* {_number(result['optimal_return'])} "
        f"({_how(result)}; gamma {result['gamma']}, cap {result['max_steps']})"))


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
    result = {"env": args.env_id if env_id.startswith("erpo-user/") else env_id,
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
    """``(env id, its sizes, the --policy table)``, or ``None`` once the reason is printed."""
    from erpo_torchrl.tabular import load_table

    try:
        env_id = resolve_env(args)
        sizes = _sizes(env_id)
        table = load_table(args.policy, **sizes)
    except (KeyError, FileNotFoundError, ValueError) as err:
        print(f"erpo {command}: {err.args[0]}", file=sys.stderr)
        return None
    return env_id, sizes, table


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
