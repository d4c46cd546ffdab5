"""Sweeps of ERPO runs over levels, seeds and option variants, summarised against V*."""

from __future__ import annotations

import dataclasses
import statistics
from collections.abc import Callable, Iterable

from erpo_torchrl.configs import ERPOConfig, default_config
from erpo_torchrl.envs import get_level

__all__ = ["parse_seeds", "parse_variant", "summarise", "sweep"]


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> ``[0, 1, 2, 3, 4]``; ``"0,3,7"`` -> ``[0, 3, 7]``."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = part.split("-")
                seeds.extend(range(int(lo), int(hi) + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise ValueError(f"seeds must look like '0-4' or '0,3,7', got {text!r}.") from None
    return seeds


def parse_variant(text: str) -> dict:
    """``"counting=occurrence,alpha=1"`` -> ``{"counting": "occurrence", "alpha": 1.0}``, typed by
    the fields of :class:`~erpo_torchrl.configs.ERPOConfig`. The empty string is the defaults."""
    fields = {f.name: f.type for f in dataclasses.fields(ERPOConfig)}
    casts = {"int": int, "float": float, "str": str, "bool": _boolean}
    variant = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise ValueError(
                f"a variant is key=value pairs of {', '.join(fields)}; got {item!r}."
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
) -> list[dict]:
    """Runs ``run(env_id, seed=..., config=...)`` for every variant, level and seed.

    Each variant's overrides apply over the family's default configuration and ``base``.
    Returns the results, each with its ``variant`` added (and without the policy object).
    """
    results = []
    for variant in variants:
        for env_id in env_ids:
            config: ERPOConfig = default_config(get_level(env_id).family).replace(
                **(base or {})
            ).replace(**variant)
            for seed in seeds:
                result = run(env_id, seed=seed, config=config)
                result.pop("policy", None)
                result["variant"] = dict(variant)
                results.append(result)
                if on_result is not None:
                    on_result(result)
    return results


def summarise(results: list[dict]) -> list[dict]:
    """One row per variant: runs, converged runs, median and max frames to converge (over the
    converged runs), median wall time."""
    rows = []
    keys = []
    for result in results:
        key = tuple(sorted(result["variant"].items()))
        if key not in keys:
            keys.append(key)
    for key in keys:
        group = [r for r in results if tuple(sorted(r["variant"].items())) == key]
        frames = [r["frames_to_converge"] for r in group if r["converged"]]
        rows.append(
            {
                "variant": ", ".join(f"{k}={v}" for k, v in key) or "defaults",
                "runs": len(group),
                "converged": len(frames),
                "median_frames_to_converge": statistics.median(frames) if frames else None,
                "max_frames_to_converge": max(frames) if frames else None,
                "median_wall_s": round(statistics.median(r["wall_s"] for r in group), 3),
            }
        )
    return rows
