"""Writes a base and a changed FrozenLake layout: an ``n x n`` open lake with a wall of holes
down its middle column, gaps every ``every`` rows, and in the changed lake the gap the base
policy crosses (the lowest: value iteration's policy goes down first on ties) closed, so the
optimum climbs back to the next gap.

    python scripts/wall_lake_pair.py 200 20 DIR     # DIR/old.txt, DIR/new.txt
    erpo train erpo/FrozenLake --base-layout DIR/old.txt --layout DIR/new.txt --gamma 0.999 \\
        --max-steps 1200 --stop-at-optimum --preset detours
"""

from __future__ import annotations

import argparse
from pathlib import Path


def wall_lake_pair(n: int, every: int) -> tuple[list[str], list[str]]:
    """The base and the changed layout (see the module)."""
    if n < 4 or not 1 <= every < n:
        raise ValueError(f"need n >= 4 and 1 <= every < n, got n={n}, every={every}.")
    gaps = set(range(every // 2, n, every))
    rows = [["F"] * n for _ in range(n)]
    rows[0][0], rows[n - 1][n - 1] = "S", "G"
    for r in range(n):
        if r not in gaps:
            rows[r][n // 2] = "H"
    base = ["".join(r) for r in rows]
    rows[max(gaps)][n // 2] = "H"
    return base, ["".join(r) for r in rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("n", type=int, help="the side of the lake")
    parser.add_argument("every", type=int, help="rows between two gaps of the wall")
    parser.add_argument("out", type=Path, help="the folder of old.txt and new.txt")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name, layout in zip(("old", "new"), wall_lake_pair(args.n, args.every)):
        (args.out / f"{name}.txt").write_text("\n".join(layout) + "\n")


if __name__ == "__main__":
    main()
