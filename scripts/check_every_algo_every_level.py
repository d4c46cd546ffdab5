"""Runs every baseline on every registered level for a short budget and says which fail.

    python scripts/check_every_algo_every_level.py [--frames 2048] [--part 0 --parts 2]

Each run is ``train_baseline(env_id, algo, hparams={"total_frames": frames})``, the function
behind ``erpo train ENV_ID --algo ALGO``; a run passes when it returns every field of the JSON
result for its algo and level. ``--part K --parts N`` runs every N-th algo from the K-th, so
that N processes can share the work. Exits 1 if any run failed.
"""

import argparse
import json
import logging
import sys
import time
import warnings

import torch

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.baselines import BASELINES, train_baseline
from erpo_torchrl.envs import level_ids

FIELDS = {"env", "algo", "seed", "frames", "frames_to_converge", "wall_s", "final_return",
          "greedy_return", "optimal_return", "base_return", "converged"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2048)
    parser.add_argument("--part", type=int, default=0)
    parser.add_argument("--parts", type=int, default=1)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.getLogger("torchrl").setLevel(logging.ERROR)
    torch.set_num_threads(1)
    failed = 0
    for algo in BASELINES[args.part :: args.parts]:
        for env_id in level_ids():
            start = time.perf_counter()
            try:
                result = train_baseline(env_id, algo, hparams={"total_frames": args.frames})
                result.pop("policy", None)
                result.pop("initial_policy", None)
                json.dumps(result)
                ok = FIELDS <= set(result) and (result["algo"], result["env"]) == (algo, env_id)
                verdict = "ok" if ok else f"missing {sorted(FIELDS - set(result))}"
            except Exception as err:  # report every failure, then go on
                ok, verdict = False, f"FAILED {type(err).__name__}: {err}"
            failed += not ok
            print(f"{algo} {env_id} {verdict} ({time.perf_counter() - start:.1f} s)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
