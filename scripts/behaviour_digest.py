"""Digests of what ERPO and every baseline compute, to check that a refactoring changed nothing.

    python scripts/behaviour_digest.py --out before.json            # on the old tree
    python scripts/behaviour_digest.py --check before.json          # on the new one: exit 1 if any differs

Each run is short and seeded: ERPO's presets ``model`` (the default), ``episode``, ``paper`` and
``planner`` on every registered changed level (levels 1-3), and every baseline on level 1 of each
family. A run's digest is the sha256 of its result without the wall time: the final table's
digest, the frames, the exact returns of the training and greedy policies, the stopping reason
and the whole exact-evaluation curve. ``--part K --parts N`` runs every N-th run from the K-th
(N processes share the work; ``--check`` then compares only the runs it ran); ``--kind erpo``
or ``--kind baseline`` runs only those.

Where digests differ, the results say how: ``--results FILE`` writes each run's whole result
(without its wall time), and on the new tree ``--against FILE`` (the old tree's results) prints,
for every run, the fields that differ and the largest absolute difference of a number::

    python scripts/behaviour_digest.py --kind erpo --results old.json        # on the old tree
    python scripts/behaviour_digest.py --kind erpo --against old.json        # on the new one
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import warnings

import torch

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.baselines import BASELINES, train_baseline
from erpo_torchrl.envs import get_level, level_ids
from erpo_torchrl.options import default_config, preset
from erpo_torchrl.run import adapt

ERPO_FRAMES = {"model": 3_000, "episode": 3_000, "paper": 3_000, "planner": 300}
BASELINE_FRAMES = 2_048
UNTIMED = {"wall_s", "policy", "initial_policy", "policy_path", "curve_path"}


def digest(result: dict, *, settings: bool = True) -> str:
    """The sha256 of the result without its wall time (and, with ``settings=False``, without
    its ``config``: a change that adds an option adds a key there and nothing else)."""
    left_out = UNTIMED if settings else UNTIMED | {"config"}
    kept = {k: v for k, v in result.items() if k not in left_out}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()


def differences(old, new, path: str = "") -> list[tuple[str, object]]:
    """``(field, difference)`` of every entry of two results that differs: the absolute
    difference of two numbers, else both values (list positions left out of the field)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for key in sorted(old.keys() | new.keys())
                for d in differences(old.get(key), new.get(key), f"{path}.{key}".lstrip("."))]
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [d for u, v in zip(old, new) for d in differences(u, v, path)]
    if old == new:
        return []
    numbers = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (old, new))
    return [(path, abs(old - new) if numbers else (old, new))]


def report_differences(old: dict, new: dict) -> None:
    """Prints, per run of both, ``same`` or the fields that differ and the largest number's."""
    for key in sorted(old.keys() & new.keys()):
        found = differences(old[key], new[key])
        numbers = [d for _, d in found if isinstance(d, (int, float))]
        others = [f"{field}: {d[0]!r} -> {d[1]!r}"[:120] for field, d in found
                  if not isinstance(d, (int, float))]
        fields = sorted({field for field, _ in found})
        print(f"{key}: " + ("same" if not found else
                            f"max |difference| {max(numbers, default=0):.3g} in {fields}"
                            + (f"; {'; '.join(others[:3])}" if others else "")))


def runs() -> list[tuple[str, str, str]]:
    """(kind, name, env id) of every run, in a fixed order."""
    changed = [e for e in level_ids() if not e.endswith("-L0-v0")]
    found = [("erpo", name, env) for name in ERPO_FRAMES for env in changed]
    firsts = [e for e in changed if e.endswith("-L1-v0")]
    found += [("baseline", algo, env) for algo in BASELINES for env in firsts]
    return found


def run_one(kind: str, name: str, env_id: str) -> dict:
    """The run's result, or its error (a refusal is behaviour too)."""
    try:
        return _run(kind, name, env_id)
    except Exception as error:  # noqa: BLE001
        return {"error": f"{type(error).__name__}: {error}"}


def _run(kind: str, name: str, env_id: str) -> dict:
    if kind == "erpo":
        config = default_config(get_level(env_id).family)
        config = config.replace(**preset(name), total_frames=ERPO_FRAMES[name])
        return adapt(env_id, seed=0, config=config)
    return train_baseline(env_id, name, seed=0, hparams={"total_frames": BASELINE_FRAMES})


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write the digests to this JSON file")
    parser.add_argument("--check", help="compare with the digests of this JSON file")
    parser.add_argument("--kind", choices=("erpo", "baseline"), help="only the runs of this kind")
    parser.add_argument("--without-config", action="store_true",
                        help="leave each run's settings out of its digest (for a change that "
                        "adds an option: its new key is the only difference there)")
    parser.add_argument("--results", help="write each run's result (no wall time) to this file")
    parser.add_argument("--against", help="print how each run's result differs from this "
                        "file's (of --results on the old tree)")
    parser.add_argument("--part", type=int, default=0)
    parser.add_argument("--parts", type=int, default=1)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.getLogger("torchrl").setLevel(logging.ERROR)
    torch.set_num_threads(1)
    expected = json.loads(open(args.check).read()) if args.check else {}
    found, differ, results = {}, [], {}
    chosen = [run for run in runs() if args.kind in (None, run[0])]
    for kind, name, env_id in chosen[args.part :: args.parts]:
        key = f"{kind} {name} {env_id}"
        result = run_one(kind, name, env_id)
        results[key] = json.loads(json.dumps({k: v for k, v in result.items()
                                              if k not in UNTIMED}, default=str))
        found[key] = digest(result, settings=not args.without_config)
        same = "" if not args.check else (" same" if expected.get(key) == found[key] else " DIFFERS")
        if same == " DIFFERS":
            differ.append(key)
        print(f"{key}: {found[key][:16]}{same}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(found, f, indent=1, sort_keys=True)
    if args.results:
        with open(args.results, "w") as f:
            json.dump(results, f, sort_keys=True)
    if args.against:
        report_differences(json.loads(open(args.against).read()), results)
    if args.check:
        print(f"{len(found) - len(differ)} of {len(found)} runs identical")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
