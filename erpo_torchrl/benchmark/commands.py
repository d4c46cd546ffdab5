"""``erpo bench run`` and ``erpo bench report``: the benchmark's command lines."""

from __future__ import annotations

import argparse
import json
import sys

from erpo_torchrl.benchmark.cells import (
    ALGOS,
    EXECUTORS,
    FAMILIES,
    load_profiles,
    make_cells,
    run_cells,
)
from erpo_torchrl.benchmark.report import (
    DOC_END, DOC_START, README_END, README_START, update_doc, update_readme, write_report)
from erpo_torchrl.options import check_seed
from erpo_torchrl.paths import check_writable

__all__ = ["report_main", "run_main"]


def run_main(argv: list[str] | None = None) -> int:
    """Runs the cells of a profile not yet in ``--out``'s ``results.jsonl``."""
    parser = argparse.ArgumentParser(
        prog="erpo bench run",
        description="Runs every cell (family x level x algorithm x seed) of a profile with erpo "
        "train's code path, evaluated exactly, and appends one JSON line per finished cell to "
        "OUT/results.jsonl. Cells already there are skipped; failed ones run again.",
    )
    profiles = load_profiles()
    parser.add_argument("--profile", default="quick", choices=sorted(profiles),
                        help="; ".join(f"{k}: {v['description']}" for k, v in profiles.items()))
    parser.add_argument("--families", nargs="+", choices=FAMILIES, help="default: all five")
    parser.add_argument("--levels", nargs="+", type=int, choices=(1, 2, 3), default=[1, 2, 3])
    parser.add_argument("--algos", nargs="+", choices=ALGOS, help="default: all")
    parser.add_argument("--seeds", nargs="+", type=int,
                        help="default: the profile's number for each kind of algorithm")
    parser.add_argument("--jobs", type=int, help="cells at a time: worker processes (default "
                        "1), or with --executor ray the CPUs of the local Ray cluster it starts "
                        "(default: the machine's cores)")
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="local: this process or --jobs worker processes (default); ray: "
                        "each cell a Ray task of one CPU (the ray extra; docs/distributed.md)")
    parser.add_argument("--ray-address", metavar="ADDR",
                        help="with --executor ray: the cluster to run the cells on (auto, or "
                        "HOST:PORT of `ray start --head`); default: a local cluster")
    parser.add_argument("--out", help="the benchmark's directory (required but with --list)")
    parser.add_argument("--list", action="store_true", help="list the cells and stop")
    args = parser.parse_args(argv)
    try:
        if args.seeds is not None:
            for seed in args.seeds:
                try:
                    check_seed(seed)
                except ValueError as err:
                    raise ValueError(f"--seeds: {err}") from None
        if args.jobs is not None and args.jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {args.jobs}.")
        if args.out is not None:
            check_writable(args.out, "--out", kind="dir")
        cells = make_cells(args.profile, families=args.families, levels=args.levels,
                           algos=args.algos, seeds=args.seeds)
    except ValueError as err:
        print(f"erpo bench run: {err}", file=sys.stderr)
        return 2
    if args.list:
        for cell in cells:
            print(f"{cell.key}  {cell.budget} frames")
        return 0
    if args.out is None:
        parser.error("the following arguments are required: --out")
    try:
        counts = run_cells(cells, args.out, jobs=args.jobs, executor=args.executor,
                           ray_address=args.ray_address, progress=sys.stderr.isatty() or "lines")
    except (ValueError, ImportError) as err:
        print(f"erpo bench run: {err}", file=sys.stderr)
        return 2
    print(json.dumps(counts))
    return 0 if counts["errors"] == 0 else 1


def report_main(argv: list[str] | None = None) -> int:
    """Writes the report of a benchmark directory."""
    parser = argparse.ArgumentParser(
        prog="erpo bench report",
        description="Writes the tables (the paper's Table 1 beside ours, the ratios to ERPO) "
        "and the figures of DIR/results.jsonl to OUT (default DIR/report).",
    )
    parser.add_argument("dir", help="the benchmark's directory (of erpo bench run --out)")
    parser.add_argument("--out", help="where the report goes (default DIR/report)")
    parser.add_argument("--readme", metavar="README",
                        help="also put the summary table in this file, between its "
                        f"'{README_START}' and '{README_END}' lines")
    parser.add_argument("--doc", metavar="DOC",
                        help="also put the whole report (tables and figures) in this file, "
                        f"between its '{DOC_START}' and '{DOC_END}' lines")
    args = parser.parse_args(argv)
    try:
        written = write_report(f"{args.dir}/results.jsonl", args.out or f"{args.dir}/report")
        if args.readme is not None:
            update_readme(args.readme, written["summary"])
        if args.doc is not None:
            update_doc(args.doc, written["report"])
    except (ValueError, OSError) as err:
        print(f"erpo bench report: {err}", file=sys.stderr)
        return 2
    print(written["report"])
    return 0
