"""``erpo bench ray``: ERPO's collection on Ray workers beside the local collector, and the
benchmark's cells on Ray tasks beside the local process pool, measured in one run.

ERPO: one run of ``--total-frames`` frames with the local collector
(:class:`~erpo_torchrl.collectors.TabularCollector`), then on each number of Ray workers of
``--workers`` (TorchRL's ``RayCollector``, :func:`~erpo_torchrl.builders.make_ray_collector`),
all on one local Ray cluster whose start is timed on its own. Frames per second are the frames
over the training loop's wall time (``wall_s`` of the result); ``setup_s`` is the rest (building
the run: the workers' start on Ray). The cells: the cells given run into a fresh directory with
``--jobs N`` local processes, then on a local Ray cluster of N CPUs (its start counted: a user
pays it); cells per hour over the whole wall time, and whether every executor gave the same
tables (``table_sha256`` per cell).

Examples:
    >>> from erpo_torchrl.benchmark.ray_scaling import build_parser
    >>> build_parser().parse_args(["--workers", "1", "2", "--only", "erpo"]).workers
    [1, 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

__all__ = ["build_parser", "cell_rows", "erpo_rows", "main"]


def erpo_rows(env_id: str, *, workers: list[int], total_frames: int, seed: int = 0,
              num_envs: int | None = None, frames_per_batch: int | None = None,
              backend: str = "tabular") -> list[dict]:
    """The local collector's row, then one per number of Ray workers in ``workers``, all on
    ``backend`` (the batched tabular env, or ``GymEnv`` copies in a ``SerialEnv``)."""
    from torchrl.collectors.distributed import RayCollector

    from erpo_torchrl.distributed import ray_session
    from erpo_torchrl.envs import get_level
    from erpo_torchrl.options import default_config
    from erpo_torchrl.run import adapt

    changes = {k: v for k, v in (("num_envs", num_envs), ("frames_per_batch", frames_per_batch))
               if v is not None}
    config = default_config(get_level(env_id).family).replace(total_frames=total_frames,
                                                              **changes)

    def row(collector: str, n: int, **kwargs) -> dict:
        start = time.perf_counter()
        result = adapt(env_id, seed=seed, config=config, backend=backend, **kwargs)
        total = time.perf_counter() - start
        return {"collector": collector, "workers": n, "backend": backend,
                "frames": result["frames"],
                "frames_per_batch": config.frames_per_batch, "num_envs": config.num_envs,
                "train_s": result["wall_s"], "frames_per_s": round(result["frames"]
                                                                   / result["wall_s"]),
                "setup_s": round(total - result["wall_s"], 2), "converged": result["converged"],
                "frames_to_converge": result["frames_to_converge"]}

    rows = [row("local", 1)]
    start = time.perf_counter()
    with ray_session(num_cpus=max(workers), what="erpo bench ray"):
        ray_start = round(time.perf_counter() - start, 2)
        for n in workers:
            rows.append({**row("ray", n, collector_cls=RayCollector, num_workers=n),
                         "ray_start_s": ray_start})
    return rows


def cell_rows(cells: list, *, jobs: list[int]) -> list[dict]:
    """One row per executor (``local`` and ``ray``) and number of jobs (processes or CPUs)."""
    from erpo_torchrl.benchmark.cells import read_results, run_cells

    rows, tables = [], {}
    for executor in ("local", "ray"):
        for n in jobs:
            with tempfile.TemporaryDirectory() as out:
                start = time.perf_counter()
                counts = run_cells(cells, out, jobs=n, executor=executor, progress=False)
                wall = time.perf_counter() - start
                records = read_results(f"{out}/results.jsonl")
            tables[(executor, n)] = {r["key"]: r.get("table_sha256") for r in records}
            rows.append({"executor": executor, "jobs": n, "cells": len(cells),
                         "errors": counts["errors"], "wall_s": round(wall, 2),
                         "cells_per_hour": round(len(cells) / wall * 3600)})
    first = next(iter(tables.values()))
    for row in rows:
        row["same_tables"] = tables[(row["executor"], row["jobs"])] == first
    return rows


def build_parser() -> argparse.ArgumentParser:
    from erpo_torchrl.benchmark.cells import ALGOS, FAMILIES, load_profiles

    parser = argparse.ArgumentParser(
        prog="erpo bench ray",
        description="ERPO's frames per second with the local collector and with Ray workers, "
        "and the benchmark's cells per hour with local processes and with Ray CPUs, on a local "
        "Ray cluster (docs/distributed.md).",
    )
    parser.add_argument("--env", default="erpo/FrozenLake-L1-v0", help="the level ERPO runs on")
    parser.add_argument("--total-frames", type=int, default=100_000,
                        help="frames of each ERPO run (default 100,000)")
    parser.add_argument("--num-envs", type=int, help="env copies per collector (default: the "
                        "family's)")
    parser.add_argument("--frames-per-batch", type=int,
                        help="frames per batch, all workers together (default: the family's)")
    parser.add_argument("--backend", choices=("tabular", "gym"), default="tabular",
                        help="ERPO's env: the batched tabular env (default) or GymEnv copies")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                        help="numbers of Ray workers (default 1 2)")
    parser.add_argument("--profile", default="quick", choices=sorted(load_profiles()),
                        help="the cells' profile (default quick)")
    parser.add_argument("--families", nargs="+", choices=FAMILIES,
                        default=["FrozenLake", "CliffWalking", "Taxi"])
    parser.add_argument("--levels", nargs="+", type=int, choices=(1, 2, 3), default=[1])
    parser.add_argument("--algos", nargs="+", choices=ALGOS, default=["erpo", "qlearning"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2],
                        help="local processes and Ray CPUs for the cells (default 1 2)")
    parser.add_argument("--only", choices=("erpo", "cells"), help="measure only one of the two")
    parser.add_argument("--json", action="store_true", help="one JSON line per row")
    return parser


def main(argv: list[str] | None = None) -> int:
    import torch

    from erpo_torchrl.benchmark.cells import make_cells

    args = build_parser().parse_args(argv)
    for name in ("workers", "jobs"):
        bad = [n for n in getattr(args, name) if n < 1]
        if bad:
            print(f"erpo bench ray: --{name} must be positive integers, got {bad[0]}.",
                  file=sys.stderr)
            return 2
    torch.set_num_threads(1)  # as erpo train's default; each Ray worker and process has one too
    try:
        if args.only != "cells":
            rows = erpo_rows(args.env, workers=args.workers, total_frames=args.total_frames,
                             num_envs=args.num_envs, frames_per_batch=args.frames_per_batch,
                             backend=args.backend)
            _print("ERPO on " + args.env, rows, args.json,
                   ("collector", "workers", "backend", "num_envs", "frames_per_batch",
                    "frames",
                    "frames_per_s", "train_s", "setup_s", "converged"))
        if args.only != "erpo":
            cells = make_cells(args.profile, families=args.families, levels=args.levels,
                               algos=args.algos, seeds=args.seeds)
            _print(f"{len(cells)} cells of the {args.profile} profile", cell_rows(
                cells, jobs=args.jobs), args.json,
                ("executor", "jobs", "cells", "errors", "wall_s", "cells_per_hour",
                 "same_tables"))
    except (ValueError, ImportError, KeyError) as err:
        print(f"erpo bench ray: {err}", file=sys.stderr)
        return 2
    return 0


def _print(title: str, rows: list[dict], as_json: bool, columns: tuple) -> None:
    if as_json:
        for row in rows:
            print(json.dumps(row))
        return
    print(f"{title}:")
    print("  " + " | ".join(columns))
    for row in rows:
        print("  " + " | ".join(str(row[c]) for c in columns))
    if rows and "ray_start_s" in rows[-1]:
        print(f"  (the local Ray cluster started in {rows[-1]['ray_start_s']} s, not counted)")
