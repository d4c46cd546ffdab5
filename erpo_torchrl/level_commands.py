"""``erpo sweep`` and ``erpo envs``: the commands that run over many levels."""

from __future__ import annotations

import argparse
import json
import sys
from functools import partial

__all__ = ["envs_command", "sweep_command"]


def sweep_command(args: argparse.Namespace) -> int:
    """``erpo sweep``: runs the variants and baselines over levels and seeds, prints the
    summaries."""
    from erpo_torchrl.envs import get_level
    from erpo_torchrl.run import adapt
    from erpo_torchrl.sweep import label, parse_seeds, parse_variant, summarise, sweep

    try:
        seeds = parse_seeds(args.seeds)
        if args.no_erpo and (args.variant or not args.algo):
            raise ValueError("--no-erpo runs only the --algo baselines: give at least one "
                             "--algo, and no --variant.")
        variants = [] if args.no_erpo else [parse_variant(v) for v in (args.variant or [""])]
        base = parse_variant(args.set or "")
        env_ids = list(args.env_ids)
        if args.generated:  # N instances of a generator (erpo_torchrl/envs/generated/)
            from erpo_torchrl.envs.generated import generated_ids

            instances = parse_seeds(args.instances)
            env_ids += [i for spec in args.generated for i in generated_ids(spec, instances)]
        if not env_ids:
            raise ValueError("give the levels to sweep (e.g. erpo/FrozenLake-L1-v0), or "
                             "--generated SPEC (e.g. 'RandomLake:size=8,detour=10').")
        for env_id in env_ids:
            get_level(env_id)
    except (KeyError, ValueError) as err:
        print(f"erpo sweep: {err.args[0]}", file=sys.stderr)
        return 2

    def show(result: dict) -> None:
        if args.json:
            return
        ftc = result["frames_to_converge"]
        print(
            f"{result['env']} seed {result['seed']} [{label(result['variant'])}]: "
            f"{'converged' if result['converged'] else 'not converged'} at "
            f"{ftc if ftc is not None else '-'} frames, greedy {result['greedy_return']:.4f} "
            f"/ V* {result['optimal_return']:.4f}, {result['wall_s']:.1f} s",
            flush=True,
        )

    try:
        results = sweep(
            env_ids, seeds, variants, run=partial(adapt, backend=args.backend), base=base,
            on_result=show, algos=args.algo or (), jobs=args.jobs,
            stop_when_stable=args.stop_when_stable,
        )
    except ValueError as err:
        print(f"erpo sweep: {err}", file=sys.stderr)
        return 2
    rows = summarise(results)
    levels = summarise(results, by_level=True)
    if args.json:
        print(json.dumps({"runs": results, "summary": rows, "levels": levels}))
        return 0
    header = ("converged (1%)/runs | within 2% | below base at some evaluation | "
              "median frames to converge | max | median wall s")
    for title, table in (("level | variant", levels), ("variant", rows)):
        print(f"\n{title} | {header}")
        for row in table:
            print(
                (f"{row['env']} | " if "env" in row else "")
                + f"{row['variant']} | {row['converged']}/{row['runs']} | {row['within_2pct']} | "
                f"{row['below_base']} | {row['median_frames_to_converge']} | "
                f"{row['max_frames_to_converge']} | {row['median_wall_s']}"
            )
    return 0


def envs_command(args: argparse.Namespace) -> int:
    """``erpo envs``: every numbered level with its sizes, ``V*``, base and uniform returns
    (and its picture with ``--draw``)."""
    import torch

    from erpo_torchrl.envs import base_policy, get_level, level_ids, tabular_model
    from erpo_torchrl.tabular import evaluate_policy, value_iteration

    rows = []
    # the families' numbered levels (not the layouts and envs registered in this process)
    numbered = [i for i in level_ids() if get_level(i).level >= 0]
    for env_id in numbered:
        spec, model = get_level(env_id), tabular_model(env_id)
        uniform = torch.full((model.n_states, model.n_actions), 1.0 / model.n_actions)
        rows.append(
            {
                "id": env_id,
                "family": spec.family,
                "level": spec.level,
                "n_states": model.n_states,
                "n_actions": model.n_actions,
                "gamma": spec.gamma,
                "max_steps": spec.max_steps,
                "optimal_return": value_iteration(model).optimal_return,
                "base_return": evaluate_policy(model, base_policy(env_id)),
                "random_return": evaluate_policy(model, uniform),
            }
        )
    if args.draw is not None:
        from erpo_torchrl.envs.pictures import draw_levels

        for path in draw_levels(numbered, args.draw):
            print(f"wrote {path}", file=sys.stderr)
    if args.json:
        print(json.dumps(rows))
        return 0
    print("id | states | actions | gamma | cap | V* | base policy | uniform random")
    for row in rows:
        print(
            f"{row['id']} | {row['n_states']} | {row['n_actions']} | {row['gamma']} | "
            f"{row['max_steps']} | {row['optimal_return']:.4f} | {row['base_return']:.4f} | "
            f"{row['random_return']:.4f}"
        )
    return 0
