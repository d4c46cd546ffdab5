"""``erpo bench baselines``: frames per second of each TorchRL deep baseline beside the
stable-baselines3 implementation of the same algorithm with the same hyperparameters (the
baselines' files), measured in one run, alternating, on one torch thread.

Both are timed through :func:`~erpo_torchrl.baselines.train_baseline`, exact evaluations
included (the same interval for both), so the ratio is the cost of the implementations.
"""

from __future__ import annotations

import argparse
import json

import torch

from erpo_torchrl.baselines import train_baseline

__all__ = ["baseline_speeds", "main"]

# each row: the TorchRL baseline, its hyperparameter overrides, and the frames per timed run
# (two PPO batches of 8 x 2048, as many for the others; compiled PPO runs longer, since its
# time includes compiling the loss, which a short run would not pay back)
_ROWS = {
    "ppo": ("ppo", {}, 32_768),
    "ppo-compiled": ("ppo", {"compile": True}, 131_072),
    "a2c": ("a2c", {}, 32_768),
    "dqn": ("dqn", {}, 32_768),
}


def baseline_speeds(env_id: str, *, algos=("ppo", "ppo-compiled", "a2c", "dqn"),
                    repeats: int = 1, scale: float = 1.0, seed: int = 0) -> list[dict]:
    """For each row (``ppo``, ``ppo-compiled``: PPO with ``compile: true``, ``a2c``, ``dqn``),
    the best frames per second of ``repeats`` runs of the TorchRL baseline and of its
    stable-baselines3 twin (``sb3-<algo>``), alternating. A compiled run's time includes
    compiling (on the first run of a machine the longest: later ones read the compile cache).

    Returns:
        One dict per row: ``algo``, ``frames``, ``torchrl_fps``, ``sb3_fps`` and ``ratio``
        (TorchRL over stable-baselines3: above 1, TorchRL's is faster).
    """
    rows = []
    for algo in algos:
        base, overrides, row_frames = _ROWS[algo]
        frames = max(1, int(row_frames * scale))
        best = {"torchrl": 0.0, "sb3": 0.0}
        for _ in range(repeats):
            for kind, name, extra in (("torchrl", base, overrides), ("sb3", f"sb3-{base}", {})):
                result = train_baseline(env_id, name, seed=seed,
                                        hparams={"total_frames": frames, **extra})
                best[kind] = max(best[kind], result["frames"] / result["wall_s"])
        rows.append({"algo": algo, "env": env_id, "frames": frames,
                     "torchrl_fps": best["torchrl"], "sb3_fps": best["sb3"],
                     "ratio": best["torchrl"] / best["sb3"]})
    return rows


def main(argv: list[str] | None = None) -> int:
    """Prints the table of :func:`baseline_speeds` (``--json``: one JSON line)."""
    parser = argparse.ArgumentParser(prog="erpo bench baselines",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="erpo/FrozenLake-L1-v0", help="a registered level id")
    parser.add_argument("--algos", nargs="+", choices=list(_ROWS), default=list(_ROWS))
    parser.add_argument("--repeats", type=int, default=1, help="runs of each (default 1)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="a factor on the frames of each run (default 1: 32,768, and "
                        "131,072 for ppo-compiled)")
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON line")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.scale <= 0:
        parser.error("--repeats and --scale must be positive.")
    torch.set_num_threads(1)
    rows = baseline_speeds(args.env, algos=args.algos, repeats=args.repeats, scale=args.scale)
    if args.json:
        print(json.dumps(rows))
        return 0
    print("algo | frames | TorchRL frames/s | stable-baselines3 frames/s | TorchRL / SB3")
    for row in rows:
        print(f"{row['algo']} | {row['frames']} | {row['torchrl_fps']:.0f} | "
              f"{row['sb3_fps']:.0f} | {row['ratio']:.2f}")
    return 0
