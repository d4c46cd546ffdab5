"""The policy commands of ``erpo``: ``erpo eval`` and ``erpo export``, and the arguments of a
user's env and base policy that they share with ``erpo train``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["base_policy_source", "eval_command", "export_command", "resolve_env"]


def base_policy_source(source: str, env_id: str):
    """``--base-policy``: ``base``, ``uniform``, a table file, an actor file of ``erpo export``
    or a stable-baselines3 model file (deep policies: tabulated over ``env_id``'s states)."""
    if source in ("base", "uniform") or not Path(source).is_file():
        return source  # make_base_policy names what is wrong
    from erpo_torchrl.export import table_of_actor
    from erpo_torchrl.modules.sb3_file import is_sb3_file, sb3_table

    actor = table_of_actor(source)
    if actor is not None:
        return actor
    if is_sb3_file(source):
        import gymnasium as gym

        env = gym.make(env_id)
        try:
            sizes = env.observation_space.n, env.action_space.n
        finally:
            env.close()
        return sb3_table(source, n_states=int(sizes[0]), n_actions=int(sizes[1]))
    return source


def export_command(args: argparse.Namespace) -> int:
    from erpo_torchrl.export import export_actor, export_sb3
    from erpo_torchrl.modules import policy_table
    from erpo_torchrl.modules.sb3_file import sb3_table
    from erpo_torchrl.tabular import evaluate_policy, greedy_policy, value_iteration

    found = _env_and_table(args, "export")
    if found is None:
        return 2
    env_id, model, table = found
    sizes = {"n_states": model.n_states, "n_actions": model.n_actions}
    out = args.out or ("actor.pt" if args.to == "torchrl" else "model.zip")
    if args.to == "torchrl":
        actor, loss = export_actor(table, out, env_id=env_id)
        distilled = policy_table(actor, **sizes)
    else:  # read back as --base-policy reads it: no pickle
        _, loss = export_sb3(table, out, env_id=env_id)
        distilled = sb3_table(out, **sizes)
    result = {
        "env": args.env_id, "to": args.to, "actor_path": str(out), "cross_entropy": loss,
        "actor_return": evaluate_policy(model, distilled),
        "table_greedy_return": evaluate_policy(model, greedy_policy(table.double())),
        "optimal_return": value_iteration(model).optimal_return,
    }
    kind = "TorchRL MLP actor" if args.to == "torchrl" else "stable-baselines3 PPO model"
    return _emit(result, as_json=args.json, text=(
        f"{out}: a {kind} fitted to {args.policy}'s greedy policy: exact return "
        f"{result['actor_return']:.4f} (the table's greedy policy "
        f"{result['table_greedy_return']:.4f}, V* {result['optimal_return']:.4f})"))


def resolve_env(args: argparse.Namespace) -> str:
    """The level id of ``erpo train``/``erpo eval``'s env: a registered level (or a layout file
    of its family), else any gymnasium id with a model, registered with its make kwargs."""
    from erpo_torchrl.envs import (
        NoModelError,
        get_level,
        level_ids,
        register_gym_env,
        register_layout,
    )

    kwargs = dict(_env_kwarg(text) for text in args.env_kwarg or [])
    if getattr(args, "base_layout", None) is not None and getattr(args, "layout", None) is None:
        raise ValueError("--base-layout (the old map) needs --layout (the new one).")
    if getattr(args, "layout", None) is not None:
        # a family's name (erpo/FrozenLake) stands for its level 0
        family = {f"erpo/{get_level(i).family}": i for i in reversed(level_ids())
                  if get_level(i).level == 0}
        return register_layout(family.get(args.env_id, args.env_id), args.layout,
                               base_layout=getattr(args, "base_layout", None))
    if args.env_id in level_ids() and not kwargs and args.max_steps is None and args.gamma is None:
        return args.env_id
    if args.env_id.startswith("erpo/"):
        level_ids_text = ", ".join(i for i in level_ids() if not i.startswith("erpo-user/"))
        raise KeyError(f"unknown environment id {args.env_id!r}; known ids: {level_ids_text}.")
    try:
        return register_gym_env(args.env_id, kwargs=kwargs, max_steps=args.max_steps,
                                gamma=0.99 if args.gamma is None else args.gamma)
    except NoModelError:
        given = [f"--{n}" for n, v in (("env-kwarg", kwargs), ("max-steps", args.max_steps),
                                       ("gamma", args.gamma)) if v]
        if given or getattr(args, "policy", None) is not None:  # erpo eval needs a model
            raise ValueError(f"{args.env_id!r} exposes no model: "
                             + (f"{', '.join(given)} need one; " if given else "")
                             + "it can only be trained as gymnasium makes it (erpo train, "
                             "evaluated by Monte Carlo).") from None
        import gymnasium as gym

        if gym.spec(args.env_id).max_episode_steps is None:
            raise ValueError(
                f"{args.env_id!r} has no model and no episode cap (no TimeLimit): an episode "
                "that never ends never counts; register it with max_episode_steps."
            ) from None
        return args.env_id  # no model: trained on GymEnv, evaluated by Monte Carlo


def _env_kwarg(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of ``--env-kwarg``, the value read as JSON where it is JSON (``false``,
    ``8``, ``["SFF", "FHF"]``), else as a string."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"--env-kwarg must be KEY=VALUE, got {text!r}.")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def eval_command(args: argparse.Namespace) -> int:
    from erpo_torchrl.envs import get_level
    from erpo_torchrl.tabular import evaluate_policy, greedy_policy, table_sha256, value_iteration
    from erpo_torchrl.trainers import is_converged

    found = _env_and_table(args, "eval")
    if found is None:
        return 2
    env_id, model, table = found
    greedy_return = evaluate_policy(model, greedy_policy(table.double()))
    optimal = value_iteration(model).optimal_return
    result = {
        "env": args.env_id if env_id.startswith("erpo-user/") else env_id,
        "policy_path": str(args.policy),
        "return": evaluate_policy(model, table),
        "greedy_return": greedy_return,
        "optimal_return": optimal,
        "converged": is_converged(greedy_return, optimal),
        "table_sha256": table_sha256(table),
        "gamma": get_level(env_id).gamma,
        "max_steps": get_level(env_id).max_steps,
    }
    return _emit(result, as_json=args.json, text=(
        f"{result['env']}: policy {result['policy_path']}: return {result['return']:.4f}, greedy "
        f"{result['greedy_return']:.4f}, optimal V* {optimal:.4f} (exact, on the model; gamma "
        f"{result['gamma']}, cap {result['max_steps']})"))


def _env_and_table(args: argparse.Namespace, command: str):
    """``(level id, its model, the --policy table)``, or ``None`` once the reason is printed."""
    from erpo_torchrl.envs import tabular_model
    from erpo_torchrl.tabular import load_table

    try:
        env_id = resolve_env(args)
        model = tabular_model(env_id)
        table = load_table(args.policy, n_states=model.n_states, n_actions=model.n_actions)
    except (KeyError, FileNotFoundError, ValueError) as err:
        print(f"erpo {command}: {err.args[0]}", file=sys.stderr)
        return None
    return env_id, model, table


def _emit(result: dict, *, as_json: bool, text: str) -> int:
    """Prints a command's result, as one JSON line or as ``text``; the exit status."""
    print(json.dumps(result) if as_json else text)
    return 0
