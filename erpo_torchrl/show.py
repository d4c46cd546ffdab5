"""``erpo show``: the greedy path of a policy, drawn on the map of a grid level.

From the most likely start, every step takes the policy's most probable action and lands on its
most likely next state (the level's exact model), up to the episode cap; the trace ends at a
terminal transition, or at the first state seen twice (a loop: the rest repeats it). On a grid
(FrozenLake, CliffWalking, the minigrid families, a generated lake, a toy-text FrozenLake of a
user's) the path is marked on the map, as text, and as a PNG with ``--png``
(:mod:`~erpo_torchrl.envs.pictures`' picture of the level). Any other env (Taxi, a Garnet, a user's
env with no known layout) is shown as the sequence of states and greedy actions; an env with no
model as one greedy episode sampled with seed 0.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["greedy_trace", "show_command"]

# the arrow of a move between cells, by (row change, column change)
_ARROWS = {(0, 1): ">", (0, -1): "<", (1, 0): "v", (-1, 0): "^"}


def greedy_trace(model, policy, max_steps: int) -> dict:
    """The most likely path of ``policy``'s greedy actions on ``model`` from its most likely
    start: ``states`` (the start first), ``actions`` (one per step), ``end`` (``"goal"``,
    ``"terminal"``: an end paying less than a goal, ``"loop"`` or ``"cap"``) and
    ``reached_goal``. A goal is a terminal transition paying the most any terminal transition
    pays."""
    terminal_rewards = model.next_rewards[model.next_terminated]
    goal_reward = terminal_rewards.max() if terminal_rewards.numel() else None
    state = int(model.start.argmax())
    states, actions, seen = [state], [], {state}
    for _ in range(max_steps):
        action = int(policy[state].argmax())
        k = model.most_likely_successor(state, action)
        next_state = int(model.next_states[state, action, k])
        actions.append(action)
        states.append(next_state)
        if bool(model.next_terminated[state, action, k]):
            goal = goal_reward is not None and bool(
                model.next_rewards[state, action, k] >= goal_reward)
            return {"states": states, "actions": actions, "end": "goal" if goal else "terminal",
                    "reached_goal": goal}
        if next_state in seen:
            return {"states": states, "actions": actions, "end": "loop", "reached_goal": False}
        seen.add(next_state)
        state = next_state
    return {"states": states, "actions": actions, "end": "cap", "reached_goal": False}


def _sampled_trace(env_id: str, policy, max_steps: int) -> dict:
    """One greedy episode of an env with no model, sampled with seed 0."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        state, _ = env.reset(seed=0)
        states, actions, end = [int(state)], [], "cap"
        for _ in range(max_steps):
            action = int(policy[int(state)].argmax())
            state, reward, terminated, truncated, _ = env.step(action)
            actions.append(action)
            states.append(int(state))
            if terminated:
                end = "terminal"
                break
            if truncated:
                break
    finally:
        env.close()
    return {"states": states, "actions": actions, "end": end, "reached_goal": None}


def _grid(env_id: str):
    """``(map rows, position of a state)`` of a grid env, or ``None``: a toy-text ``desc`` of one
    cell per state (FrozenLake, CliffWalking, a generated lake), or a minigrid level."""
    import gymnasium as gym

    from erpo_torchrl.envs.minigrid_grid import TabularMiniGrid

    env = gym.make(env_id).unwrapped
    try:
        if isinstance(env, TabularMiniGrid):
            layout = env.layout
            rows = [[layout.cell(x, y) for x in range(layout.width)] for y in range(layout.height)]

            def position(state: int) -> tuple[int, int]:
                x, y, _ = env.decode(state)
                return y, x

            return rows, position
        desc = getattr(env, "desc", None)
        if desc is None:
            return None
        rows = [[c.decode() if isinstance(c, bytes) else str(c) for c in row] for row in desc]
        n_cols = len(rows[0])
        if int(env.observation_space.n) != len(rows) * n_cols:
            return None
        return rows, lambda state: divmod(state, n_cols)
    finally:
        env.close()


def _marked_map(rows: list[list[str]], position, trace: dict) -> list[str]:
    """The map with the path: an arrow on each cell the path leaves in that direction, ``*`` on a
    cell it turns or stays on, ``X`` where it ends without reaching a goal."""
    marked = [list(row) for row in rows]
    cells = [position(s) for s in trace["states"]]
    for here, there in zip(cells, cells[1:]):
        move = (there[0] - here[0], there[1] - here[1])
        r, c = here
        if move in _ARROWS:
            marked[r][c] = _ARROWS[move]
        elif marked[r][c] not in _ARROWS.values():
            marked[r][c] = "*"
    if trace["end"] == "terminal" or (trace["end"] in ("loop", "cap") and len(cells) > 1):
        r, c = cells[-1]
        marked[r][c] = "X"
    return ["".join(row) for row in marked]


def _end_text(trace: dict, cap: int) -> str:
    steps = len(trace["actions"])
    return {
        "goal": f"reaches the goal in {steps} steps",
        "terminal": f"ends in a terminal state that is not the goal after {steps} steps",
        "loop": f"comes back to state {trace['states'][-1]} after {steps} steps: a loop, that "
                "the rest of the episode repeats",
        "cap": f"is still going at the episode cap ({cap} steps)",
    }[trace["end"]]


def _draw_png(env_id: str, trace: dict, position, out: str) -> Path:
    """The level's picture (:mod:`~erpo_torchrl.envs.pictures`) with the path on it."""
    import numpy as np

    from erpo_torchrl.envs.pictures import (
        _BASE_COLOUR,
        _CELL_COLOURS,
        _desc_scene,
        _scene,
        plt,
        save_picture,
    )

    try:
        scene = _scene(env_id)
    except ValueError:  # a generated lake, a user's toy-text map: drawn as the family it is like
        import gymnasium as gym

        env = gym.make(env_id).unwrapped
        chars = {c.decode() if isinstance(c, bytes) else str(c) for row in env.desc for c in row}
        like = [f for f, colours in _CELL_COLOURS.items() if chars <= set(colours)]
        if not like:
            raise
        scene = _desc_scene(env, like[0])
    fig, ax = plt.subplots(figsize=(6, 6))
    try:
        scene(ax)
        rows, cols = zip(*(position(s) for s in trace["states"]))
        ax.plot(np.array(cols), np.array(rows), "-", color=_BASE_COLOUR, linewidth=2.5,
                label="greedy path")
        ax.plot(cols[0], rows[0], "o", color=_BASE_COLOUR, markersize=9)
        if not trace["reached_goal"]:
            ax.plot(cols[-1], rows[-1], "x", color=_BASE_COLOUR, markersize=14,
                    markeredgewidth=3)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    except BaseException:
        plt.close(fig)
        raise
    return save_picture(fig, ax, env_id, out)


def show_command(args: argparse.Namespace) -> int:
    import json

    from erpo_torchrl.envs import get_level, level_ids, tabular_model
    from erpo_torchrl.policy_commands import _env_and_table, given_env_name
    from erpo_torchrl.trainers.evaluation import UNCAPPED_LIMIT, episode_cap

    found = _env_and_table(args, "show")
    if found is None:
        return 2
    env_id, kind, table = found
    name = given_env_name(args, env_id)
    if env_id in level_ids():
        model = tabular_model(env_id)
        cap = get_level(env_id).max_steps or model.max_steps or UNCAPPED_LIMIT
        trace = greedy_trace(model, table, cap)
        how = "the most likely path (most probable next state, on the exact model)"
    else:
        cap = episode_cap(env_id) or UNCAPPED_LIMIT
        trace = _sampled_trace(env_id, table, cap)
        how = "one greedy episode sampled with seed 0 (the env has no model)"
    try:
        grid = _grid(env_id) if env_id in level_ids() else None
    except ValueError:
        grid = None
    result = {"env": name, "policy_path": str(args.policy), "policy_kind": kind,
              "grid": grid is not None, **trace, "max_steps": cap}
    lines = [f"{name}: policy {args.policy} ({kind}): {how} of its greedy actions "
             f"{_end_text(trace, cap)}."]
    if grid is not None:
        rows, position = grid
        result["map"] = _marked_map(rows, position, trace)
        lines += ["  " + row for row in result["map"]]
        lines.append("  (> < v ^: the moves of the path; *: a cell where it turns or stays; X: "
                     "where it ends without reaching the goal)")
    else:
        lines.append("  not a grid with a known layout: the states (indices) and the greedy "
                     "action (index) taken in each:")
    sequence = " ".join(f"{s} -a{a}->" for s, a in zip(trace["states"], trace["actions"]))
    lines.append(f"  states: {sequence} {trace['states'][-1]}")
    failed = None
    if args.png is not None and grid is None:
        failed = (f"{name} is not a grid with a known layout, so there is no map to draw the "
                  "path on (the path is printed instead)")
    elif args.png is not None:
        try:
            result["png"] = str(_draw_png(env_id, trace, grid[1], args.png))
            lines.append(f"  wrote {result['png']}")
        except ValueError as err:  # a grid of a family pictures.py cannot draw
            failed = str(err).rstrip(".")
    print(json.dumps(result) if args.json else "\n".join(lines))
    if failed is not None:
        print(f"erpo show: --png {args.png}: {failed}.", file=sys.stderr)
        return 2
    return 0
