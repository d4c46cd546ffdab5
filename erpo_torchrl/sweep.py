"""Sweeps of ERPO runs over levels, seeds and option variants, summarised against V*."""

from __future__ import annotations

import dataclasses
import multiprocessing
import statistics
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor

from erpo_torchrl.options import ERPOConfig, default_config, preset
from erpo_torchrl.envs import get_level

__all__ = ["label", "parse_seeds", "parse_variant", "summarise", "sweep"]


# the most seeds (or instances) one sweep takes: each is at least one run
MAX_SEEDS = 100_000


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> ``[0, 1, 2, 3, 4]``; ``"0,3,7"`` -> ``[0, 3, 7]``.

    Raises:
        ValueError: text of another form, an empty range (``"5-1"``), a seed outside
            [0, 2**63), or more than :data:`MAX_SEEDS` seeds; the text named.
    """
    seeds: list[int] = []
    for part in text.split(","):
        low, dash, high = part.partition("-")
        try:
            first, last = int(low), int(high if dash else low)
        except ValueError:
            raise ValueError(f"seeds must look like '0-4' or '0,3,7', got {text!r}.") from None
        if last < first:
            raise ValueError(f"the range {part!r} of seeds {text!r} is empty: give it low "
                             f"first, e.g. '{last}-{first}'.")
        if last - first >= MAX_SEEDS:
            raise ValueError(f"seeds {text!r} are more than {MAX_SEEDS:,}.")
        seeds.extend(range(first, last + 1))
    if len(seeds) > MAX_SEEDS or not all(0 <= seed < 2**63 for seed in seeds):
        raise ValueError(f"seeds {text!r} must be at most {MAX_SEEDS:,} integers in "
                         "[0, 2**63).")
    return seeds


def parse_variant(text: str) -> dict:
    """``"counting=occurrence,alpha=1"`` -> ``{"counting": "occurrence", "alpha": 1.0}``, typed by
    the fields of :class:`~erpo_torchrl.options.ERPOConfig`. The empty string is the defaults."""
    fields = {f.name: f.type for f in dataclasses.fields(ERPOConfig)}
    casts = {"int": int, "float": float, "str": str, "bool": _boolean}
    variant = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        if sep and key == "preset":
            variant.update(preset(value))
            continue
        if not sep or key not in fields:
            raise ValueError(
                f"a variant is key=value pairs of preset, {', '.join(fields)}; got {item!r}."
            )
        variant[key] = casts[fields[key]](value)
    return variant


def _boolean(text: str) -> bool:
    if text.lower() in ("true", "1", "yes"):
        return True
    if text.lower() in ("false", "0", "no"):
        return False
    raise ValueError(f"a yes/no value must be true or false, got {text!r}.")


def sweep(
    env_ids: Iterable[str],
    seeds: Iterable[int],
    variants: Iterable[dict],
    *,
    run: Callable[..., dict],
    base: dict | None = None,
    on_result: Callable[[dict], None] | None = None,
    algos: Iterable[str] = (),
    jobs: int = 1,
    stop_when_stable: int | None = None,
) -> list[dict]:
    """Runs ``run(env_id, seed=..., config=...)`` for every variant, level and seed, and each
    baseline of ``algos`` (:func:`erpo_torchrl.baselines.train_baseline`) on the same levels and
    seeds with the family's ERPO frame budget.

    Each variant's overrides apply over the family's default configuration and ``base``. With
    ``jobs > 1`` the runs go to that many worker processes (one torch thread each); results
    come back in the order of the runs. Returns the results, each with its ``variant`` added
    (``{"algo": name}`` for a baseline) and without the policy objects. ``stop_when_stable``
    ends every run, ERPO's and the baselines', once its greedy policy has stayed within 1% of
    ``V*`` for that many frames (``frames_to_converge`` is known by then).
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}.")
    cells = []
    for variant in list(variants) + [{"algo": algo} for algo in algos]:
        for env_id in env_ids:
            config: ERPOConfig = default_config(get_level(env_id).family).replace(
                **(base or {})
            )
            if "algo" not in variant:
                config = config.replace(**variant)
            for seed in seeds:
                cells.append((run, env_id, seed, config, dict(variant), stop_when_stable))
    results = []
    if jobs == 1:
        outcomes = map(_run_cell, cells)
    else:
        from erpo_torchrl.compat import setup_worker_process  # imports torch

        pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=setup_worker_process)
        outcomes = pool.map(_run_cell, cells)
    try:
        for result in outcomes:
            results.append(result)
            if on_result is not None:
                on_result(result)
    finally:
        if jobs > 1:
            pool.shutdown(cancel_futures=True)
    return results


# the env of the last cell run in this process (see _run_cell)
_LAST_ENV: list = [None]


def _run_cell(cell) -> dict:
    run, env_id, seed, config, variant, stop_when_stable = cell
    from erpo_torchrl.envs.generated import is_generated, release_models

    if _LAST_ENV[0] != env_id and _LAST_ENV[0] is not None and is_generated(_LAST_ENV[0]):
        # done with a generated instance: drop the cached models (sweeps run through many)
        release_models()
    _LAST_ENV[0] = env_id
    if "algo" in variant:
        from erpo_torchrl.baselines import train_baseline

        result = train_baseline(env_id, variant["algo"], seed=seed,
                                hparams={"total_frames": config.total_frames},
                                stop_when_stable=stop_when_stable)
        result.pop("initial_policy", None)
    else:
        stable = {} if stop_when_stable is None else {"stop_when_stable": stop_when_stable}
        result = run(env_id, seed=seed, config=config, **stable)
    result.pop("policy", None)
    result.pop("curve", None)
    result["variant"] = variant
    return result


def summarise(results: list[dict], *, by_level: bool = False) -> list[dict]:
    """One row per variant (per variant and level with ``by_level``): runs, converged runs
    (greedy return within 1% of ``|V*|``), runs within 2%, runs whose greedy return fell below
    the base policy's at some evaluation, median and max frames to converge (over the converged
    runs), median wall time."""
    rows = []
    keys = []
    for result in results:
        key = (label(result["variant"]), result["env"] if by_level else None)
        if key not in keys:
            keys.append(key)
    for name, env in keys:
        group = [r for r in results
                 if label(r["variant"]) == name and (env is None or r["env"] == env)]
        frames = [r["frames_to_converge"] for r in group if r["converged"]]
        row = {"variant": name}
        if env is not None:
            row["env"] = env
        rows.append(
            row
            | {
                "runs": len(group),
                "converged": len(frames),
                "within_2pct": sum(
                    abs(r["greedy_return"] - r["optimal_return"]) <= 0.02 * abs(r["optimal_return"])
                    for r in group
                ),
                "below_base": sum(
                    r.get("min_greedy_return") is not None
                    and r["min_greedy_return"] < r["base_return"] - 1e-9
                    for r in group
                ),
                "median_frames_to_converge": statistics.median(frames) if frames else None,
                "max_frames_to_converge": max(frames) if frames else None,
                "median_wall_s": round(statistics.median(r["wall_s"] for r in group), 3),
            }
        )
    return rows


def label(variant: dict) -> str:
    """The name of a variant in a summary: its overrides, ``algo=<name>`` for a baseline."""
    return ", ".join(f"{k}={v}" for k, v in sorted(variant.items())) or "defaults"
