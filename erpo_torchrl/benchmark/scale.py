"""``erpo bench scale``: the exact model, value iteration, exact evaluation, the batched env and
ERPO on lakes of 10^2 to 10^6 states, each size in a process of its own (its peak memory its own).

The lake of side ``n`` is open, its start in the top left corner and its goal in the bottom right
one; the base policy (value iteration on it) walks down the first column, then along the bottom
row. The changed lake has a hole in the first column, 5 rows down: the base policy falls into it
at its sixth step, and the optimum steps round it (one state's action differs; ``V*`` is the
same path length). Discount 0.999, episode cap ``4 n``.

Per size: the changed level's model (seconds, MiB of its tensors), value iteration on it
(seconds, backups), the exact return of the base policy (a deterministic policy: evaluated on
the states it reaches) and of the uniform policy (every state), the batched env's steps per
second (30 copies, random actions, the steps ERPO's collector fuses), and ERPO's default (or
``--preset``'s) run to ``V*`` (``stop_at_optimum``; its training policy evaluated at the start
and the end only, its greedy policy at every change): frames, seconds, seconds per 1,000 frames
without the exact evaluations, and the process's peak resident memory.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from erpo_torchrl.options import PRESETS

__all__ = ["lake_pair", "main", "measure"]

#: the sides of the lakes: 10^2, 10^3, 10^4, 10^5 and 10^6 states
DEFAULT_SIDES = (10, 32, 100, 316, 1000)
_GAMMA = 0.999
_HOLE_ROW = 5


def lake_pair(n: int) -> tuple[list[str], list[str]]:
    """The base and the changed ``n x n`` lake (see the module)."""
    if not isinstance(n, int) or isinstance(n, bool) or n < _HOLE_ROW + 2:
        raise ValueError(f"a side must be an integer of at least {_HOLE_ROW + 2}, got {n!r}.")
    base = ["S" + "F" * (n - 1)] + ["F" * n] * (n - 2) + ["F" * (n - 1) + "G"]
    changed = list(base)
    changed[_HOLE_ROW] = "H" + changed[_HOLE_ROW][1:]
    return base, changed


def measure(n: int, *, frames: int, seed: int = 0, preset: str | None = None) -> dict:
    """The measurements of the side-``n`` lake, in this process (see the module); ERPO with
    the options of ``preset`` (:data:`~erpo_torchrl.options.PRESETS`) where one is given."""
    import torch

    import erpo_torchrl  # noqa: F401  (registers the families)
    from erpo_torchrl.builders import EnvMaker
    from erpo_torchrl.envs import base_policy, register_layout, tabular_model
    from erpo_torchrl.envs.tabular_env import TabularEnv
    from erpo_torchrl.options import default_config
    from erpo_torchrl.options import preset as preset_options
    from erpo_torchrl.run import build_run
    from erpo_torchrl.tabular import evaluate_policy, value_iteration

    torch.set_num_threads(1)
    row: dict = {"side": n, "states": n * n, "preset": preset or "default"}
    with tempfile.TemporaryDirectory() as folder:
        paths = []
        for name, desc in zip(("old", "new"), lake_pair(n)):
            paths.append(Path(folder) / f"{name}.txt")
            paths[-1].write_text("\n".join(desc) + "\n")
        env_id = register_layout("erpo/FrozenLake-L0-v0", paths[1], base_layout=paths[0],
                                 gamma=_GAMMA, max_steps=4 * n)
        start = time.perf_counter()
        model = tabular_model(env_id)
        row["model_s"] = time.perf_counter() - start
        row["model_mib"] = sum(t.nbytes for t in (model.next_states, model.next_probs,
                                                   model.next_rewards, model.next_terminated,
                                                   model.start)) / 2**20
        row["rss_after_model_mib"] = _peak_rss_mib()
        start = time.perf_counter()
        vi = value_iteration(model)
        row["vi_s"], row["vi_backups"] = time.perf_counter() - start, vi.iterations
        row["optimal_return"] = vi.optimal_return
        base = base_policy(env_id)  # value iteration on the old lake (cached from here on)
        for name, policy in (("base", base), ("uniform", torch.ones_like(base))):
            start = time.perf_counter()
            row[f"{name}_return"] = evaluate_policy(model, policy)
            row[f"eval_{name}_s"] = time.perf_counter() - start
        row["rss_after_evaluation_mib"] = _peak_rss_mib()
        row["env_steps_per_s"] = _env_steps_per_s(TabularEnv(model, num_envs=30,
                                                             categorical_encoding=True))
        config = default_config("FrozenLake").replace(**{
            **(preset_options(preset) if preset else {}), "total_frames": frames,
            "stop_at_optimum": True, "eval_interval": 10**6})
        run = build_run(EnvMaker.for_level(env_id, num_envs=config.num_envs), seed=seed,
                        config=config)
        spent = _time_evaluations(run.evaluation)
        start = time.perf_counter()
        result = run.train()
        wall = time.perf_counter() - start
    row.update(erpo_frames=result["frames"], erpo_converged=result["converged"],
               erpo_frames_to_converge=result["frames_to_converge"], erpo_s=wall,
               erpo_eval_s=spent[0],
               erpo_s_per_1000_frames=1000 * (wall - spent[0]) / max(result["frames"], 1),
               peak_rss_mib=_peak_rss_mib())
    return row


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _env_steps_per_s(env, steps: int = 2_000) -> float:
    """Copy-steps per second of ``env``'s fused step under uniformly random actions."""
    import torch

    generator = torch.Generator().manual_seed(0)
    actions = torch.randint(env.n_actions, (steps, env.num_envs), generator=generator)
    env.reset()
    start = time.perf_counter()
    for action in actions:
        env._advance(action)
    return steps * env.num_envs / (time.perf_counter() - start)


def _time_evaluations(evaluation) -> list[float]:
    """Wraps ``evaluation.evaluate`` so that the seconds it takes add up in the list returned."""
    spent = [0.0]
    evaluate = evaluation.evaluate

    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return evaluate(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - start
    evaluation.evaluate = timed
    return spent


_COLUMNS = (("states", "states", "{:,}"), ("model_s", "model s", "{:.2f}"),
            ("model_mib", "model MiB", "{:.1f}"), ("vi_s", "VI s", "{:.2f}"),
            ("vi_backups", "VI backups", "{}"), ("eval_base_s", "eval base s", "{:.3f}"),
            ("eval_uniform_s", "eval uniform s", "{:.2f}"),
            ("env_steps_per_s", "env steps/s", "{:,.0f}"),
            ("erpo_frames_to_converge", "ERPO frames to V*", "{}"), ("erpo_s", "ERPO s", "{:.1f}"),
            ("erpo_s_per_1000_frames", "ERPO s / 1k frames", "{:.3f}"),
            ("peak_rss_mib", "peak RSS MiB", "{:,.0f}"))


def _table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(title for _, title, _ in _COLUMNS) + " |",
             "|" + "---|" * len(_COLUMNS)]
    for row in rows:
        cells = []
        for key, _, form in _COLUMNS:
            value = row.get(key)
            cells.append("-" if value is None else form.format(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _figure(rows: list[dict], path: Path) -> None:
    """Each measured time against the number of states, log-log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    states = [row["states"] for row in rows]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for key, label in (("model_s", "model build"), ("vi_s", "value iteration"),
                       ("eval_uniform_s", "exact evaluation (uniform policy)"),
                       ("erpo_s_per_1000_frames", "ERPO, per 1,000 frames")):
        ax.loglog(states, [max(row[key], 1e-4) for row in rows], marker="o", label=label)
    ax.loglog(states, [1e6 / row["env_steps_per_s"] for row in rows], marker="o",
              label="batched env, per 10^6 copy-steps")
    ax.set_xlabel("states")
    ax.set_ylabel("seconds")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Runs :func:`measure` for every size, each in a fresh process, and prints the table
    (``--json``: one JSON line of the rows); ``--figure`` writes the log-log figure."""
    parser = argparse.ArgumentParser(prog="erpo bench scale", description=__doc__.split("\n\n")[0])
    parser.add_argument("--sides", type=int, nargs="+", default=list(DEFAULT_SIDES),
                        help="the lakes' sides (default 10 32 100 316 1000: 10^2 to 10^6 states)")
    parser.add_argument("--frames", type=int, default=300_000,
                        help="ERPO's frame budget on each lake (default 300,000)")
    parser.add_argument("--preset", choices=sorted(PRESETS),
                        help="run ERPO with this preset's options (default: the defaults)")
    parser.add_argument("--figure", type=Path, help="write the log-log figure to this PNG")
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON line")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)  # a child: one side
    args = parser.parse_args(argv)
    for side in args.sides if args.one is None else [args.one]:
        try:
            lake_pair(side)
        except ValueError as err:
            parser.error(str(err))
    if args.frames < 300:
        parser.error(f"--frames must be at least one batch (300), got {args.frames}.")
    if args.one is not None:
        print(json.dumps(measure(args.one, frames=args.frames, preset=args.preset)))
        return 0
    rows = []
    for side in args.sides:
        start = time.perf_counter()
        preset = ["--preset", args.preset] if args.preset else []
        done = subprocess.run([sys.executable, "-m", "erpo_torchrl.benchmark.scale", "--one",
                               str(side), "--frames", str(args.frames), *preset],
                              capture_output=True, text=True)
        if done.returncode != 0:
            print(f"erpo bench scale: the side-{side} lake failed: "
                  f"{done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
            return 1
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(f"erpo bench scale: {side * side:,} states measured in "
              f"{time.perf_counter() - start:.0f} s", file=sys.stderr)
    if args.figure is not None:
        _figure(rows, args.figure)
    print(json.dumps(rows) if args.json else _table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
