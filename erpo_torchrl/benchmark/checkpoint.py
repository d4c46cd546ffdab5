"""What checkpoints cost: the same ERPO run with and without a checkpoint directory, side by
side in one process, alternating (``erpo bench checkpoint``).

Every run saves its whole state every ``save_trainer_interval`` frames (10,000) and at the end;
the cost is the wall time of the runs with a checkpoint over those without. Both kinds end with
the same table (checked), so the ratio is the price of the saves alone.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from erpo_torchrl.envs import get_level
from erpo_torchrl.options import default_config
from erpo_torchrl.run import adapt

__all__ = ["checkpoint_cost", "main"]


def checkpoint_cost(env_id: str, *, total_frames: int, repeats: int, seed: int = 0) -> dict:
    """Wall seconds of ``repeats`` runs of ``total_frames`` frames on ``env_id`` with a checkpoint
    directory and ``repeats`` without, alternating; their tables must agree.

    Returns:
        ``{"env", "total_frames", "repeats", "without_s", "with_s", "ratio"}``: the best
        (least) seconds of each kind, the fairest on a shared machine, and their ratio.

    Raises:
        RuntimeError: runs with and without a checkpoint that end with other tables.
    """
    config = default_config(get_level(env_id).family).replace(total_frames=total_frames)
    times: dict[str, list[float]] = {"without": [], "with": []}
    digests = set()
    for _ in range(repeats):
        for kind in ("without", "with"):
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "checkpoint" if kind == "with" else None
                start = time.perf_counter()
                result = adapt(env_id, seed=seed, config=config, checkpoint_path=path)
                times[kind].append(time.perf_counter() - start)
            digests.add(result["table_sha256"])
    if len(digests) != 1:
        raise RuntimeError(f"runs with and without a checkpoint ended with {len(digests)} tables.")
    best = {kind: min(ts) for kind, ts in times.items()}
    return {"env": env_id, "total_frames": total_frames, "repeats": repeats,
            "without_s": best["without"], "with_s": best["with"],
            "ratio": best["with"] / best["without"]}


def main(argv: list[str] | None = None, prog: str = "erpo bench checkpoint") -> int:
    """Prints the checkpoint cost (``--json``: as one JSON line)."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="erpo/FrozenLake-L2-v0", help="a registered level id")
    parser.add_argument("--total-frames", type=int, default=2_000_000)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each kind (default 2)")
    parser.add_argument("--num-threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.total_frames < 1 or args.num_threads < 1:
        parser.error("--repeats, --total-frames and --num-threads must be positive.")
    threads = torch.get_num_threads()
    torch.set_num_threads(args.num_threads)
    try:
        result = checkpoint_cost(args.env, total_frames=args.total_frames, repeats=args.repeats)
    finally:
        torch.set_num_threads(threads)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['env']}, {result['total_frames']} frames, best of {args.repeats}: "
              f"{result['without_s']:.1f} s without a checkpoint, {result['with_s']:.1f} s with "
              f"one (saved every 10,000 frames): x{result['ratio']:.3f}")
    return 0
