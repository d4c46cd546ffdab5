"""Measures two faults of a run's directory (docs/reliability.md, "Checkpoint integrity and
locks") and prints a short summary:

- **flips**: one byte of a run's ``checkpoint.pt`` (3,000 frames of erpo/FrozenLake-L2-v0)
  changed at N random positions, each file resumed to 6,000 frames: it must be refused
  (``CheckpointError``) or end with the table of the intact file's resume;
- **locks**: T trials of K processes released together by a barrier onto one directory's
  :class:`~erpo_torchrl.trainers.checkpoint.DirectoryLock`, in three cases: no lock file, a
  stale one (the pid of a process that is gone), and the holder releasing it as the others
  take it. Exactly one must win (at most one in the third case).

Usage::

    OMP_NUM_THREADS=1 python scripts/checkpoint_faults.py [--flips 100] [--lock-trials 1000]
"""

from __future__ import annotations

import argparse
import collections
import multiprocessing
import os
import random
import struct
import subprocess
import sys
import tempfile
import time
import warnings
import zipfile
from pathlib import Path

LEVEL = "erpo/FrozenLake-L2-v0"
LOCK_CASES = ("fresh", "stale", "released")


def _regions(path: Path) -> list[tuple[int, int, str]]:
    """The byte ranges of the zip records' data in ``path``: ``(start, end, kind)``, kind
    ``tensor data``, ``pickle`` or ``other record``; bytes outside them are zip headers."""
    regions = []
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            name_len, extra_len = struct.unpack_from("<HH", raw, info.header_offset + 26)
            start = info.header_offset + 30 + name_len + extra_len
            kind = ("tensor data" if "/data/" in info.filename else
                    "pickle" if info.filename.endswith("data.pkl") else "other record")
            regions.append((start, start + info.compress_size, kind))
    return regions


def _where(regions: list[tuple[int, int, str]], position: int) -> str:
    return next((kind for start, end, kind in regions if start <= position < end),
                "zip headers")


def flip_trials(flips: int, seed: int, directory: Path) -> dict:
    """``{(region, outcome): count}`` of ``flips`` one-byte changes of a checkpoint."""
    from erpo_torchrl.builders import EnvMaker
    from erpo_torchrl.options import default_config
    from erpo_torchrl.run import build_run
    from erpo_torchrl.trainers.checkpoint import CHECKPOINT_FILE, CheckpointError

    config = default_config("FrozenLake")
    checkpoint = directory / "ckpt"

    def run(frames: int, **kwargs) -> dict:
        return build_run(EnvMaker.for_level(LEVEL, num_envs=config.num_envs),
                         config=config.replace(total_frames=frames),
                         checkpoint_path=checkpoint, **kwargs).train()

    run(3_000)
    path = checkpoint / CHECKPOINT_FILE
    good, regions = path.read_bytes(), _regions(path)
    reference = run(6_000, resume=True)["table_sha256"]
    rng = random.Random(seed)
    outcomes: collections.Counter = collections.Counter()
    # torch's note on a flipped pickle protocol byte, once per file: the outcome says enough
    warnings.filterwarnings("ignore", message="Detected pickle protocol")
    for _ in range(flips):
        position = rng.randrange(len(good))
        bad = bytearray(good)
        bad[position] ^= rng.randrange(1, 256)
        path.write_bytes(bytes(bad))
        try:
            table = run(6_000, resume=True)["table_sha256"]
        except CheckpointError as err:
            message = str(err)
            outcome = "refused: " + next(
                (why for why in ("is corrupted", "not a readable checkpoint", "of another run",
                                 "does not fit", "of version", "of format", "lacks")
                 if why in message), message)
            outcome += "" if str(path) in message else " (the file NOT named)"
        except Exception as err:  # noqa: BLE001  counted: must not happen
            outcome = f"CRASHED: {type(err).__name__}: {err}"
        else:
            outcome = "same table" if table == reference else "OTHER TABLE"
        outcomes[(_where(regions, position), outcome)] += 1
    path.write_bytes(good)
    return dict(outcomes)


def _taker(index: int, directory: str, barrier, won, case: str, trials: int) -> None:
    """One of the processes of :func:`lock_trials`: each trial, takes the lock when the barrier
    lets it (in the ``released`` case taker 0 holds it then, and releases it at once)."""
    from erpo_torchrl.trainers.checkpoint import CheckpointError, DirectoryLock

    held = None
    for _ in range(trials):
        if case == "released" and index == 0:
            held = DirectoryLock(directory)
        barrier.wait()  # the lock is set up: all go at once
        if case == "released" and index == 0:
            held.release()
            held = None
        else:
            try:
                held = DirectoryLock(directory)
            except CheckpointError:
                held = None
        won[index] = held is not None
        barrier.wait()  # every taker has tried, the winners still holding it
        barrier.wait()  # counted
        if held is not None:
            held.release()
            held = None
        barrier.wait()  # released


def lock_trials(trials: int, takers: int, case: str, directory: Path) -> collections.Counter:
    """``{winners: trials}``: how many of ``takers`` processes took the lock in each trial."""
    import erpo_torchrl.trainers.checkpoint  # noqa: F401  imported once, before the forks

    context = multiprocessing.get_context("fork")  # the takers start in milliseconds
    barrier = context.Barrier(takers + 1)
    won = context.Array("b", takers)
    directory.mkdir(parents=True, exist_ok=True)
    procs = [context.Process(target=_taker, args=(i, str(directory), barrier, won, case, trials))
             for i in range(takers)]
    for proc in procs:
        proc.start()
    counts: collections.Counter = collections.Counter()
    try:
        for _ in range(trials):
            if case == "stale":  # the pid of a process that is gone
                gone = subprocess.Popen(["true"])
                gone.wait()
                (directory / ".lock").write_text(str(gone.pid))
            barrier.wait()
            barrier.wait()
            counts[sum(won[i] for i in range(1 if case == "released" else 0, takers))] += 1
            barrier.wait()
            barrier.wait()
    finally:
        for proc in procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flips", type=int, default=100)
    parser.add_argument("--lock-trials", type=int, default=1_000)
    parser.add_argument("--takers", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        if args.flips:
            start = time.monotonic()
            outcomes = flip_trials(args.flips, args.seed, Path(tmp))
            print(f"flips: {args.flips} one-byte changes of checkpoint.pt "
                  f"({time.monotonic() - start:.0f} s)")
            for (region, outcome), count in sorted(outcomes.items()):
                print(f"  {count:4d}  {region}: {outcome}")
                if outcome.startswith(("OTHER", "CRASHED")) or "NOT named" in outcome:
                    bad += count
        for case in LOCK_CASES if args.lock_trials else ():
            start = time.monotonic()
            counts = lock_trials(args.lock_trials, args.takers, case, Path(tmp) / case)
            wrong = sum(n for winners, n in counts.items()
                        if winners > 1 or (winners == 0 and case != "released"))
            bad += wrong
            print(f"locks ({case}): {args.lock_trials} trials of {args.takers} takers, winners "
                  f"{dict(sorted(counts.items()))}, wrong {wrong} "
                  f"({time.monotonic() - start:.1f} s)")
    print("all held" if bad == 0 else f"{bad} FAILED")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
