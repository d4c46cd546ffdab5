"""The ids of the generated instances: their parameters, their grammar, and parsing.

An id carries every parameter of its instance (:mod:`erpo_torchrl.envs.generated` gives the
grammar): :class:`LakeParams` and :class:`GarnetParams` hold and check them, ``_lake_name`` and
``_garnet_name`` write them, ``_parse_id`` reads an id back (``None`` for another id) and
:func:`parse_generator` reads the ``--generated SPEC`` of ``erpo sweep``. ``_rng`` seeds each
draw from its id, the same in every process. The constants of both families live here too.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import asdict, dataclass, replace

import numpy as np

from erpo_torchrl.memory_budget import check_model_size

LAKE_GAMMA = 0.99
GARNET_GAMMA = 0.9
# 0.9^100 < 3e-5: the cap hardly changes the values, and episodes (which only the cap ends)
# stay short
GARNET_MAX_STEPS = 100
LAKE_KINDS = ("wall", "serpentine", "holes")
GARNET_KINDS = ("both", "trans", "reward")
# draws tried before an instance is given up (a parameter set the generator cannot satisfy)
MAX_ATTEMPTS = {"RandomLake": 40, "Garnet": 500}


def lake_max_steps(size: int) -> int:
    """The episode cap of a ``size x size`` random lake: ``max(100, 2 size^2)`` (200 on 10x10,
    the shipped lake's)."""
    return max(100, 2 * size * size)


@dataclass(frozen=True)
class LakeParams:
    """The parameters of a random lake (see :mod:`erpo_torchrl.envs.generated`)."""

    size: int
    kind: str = "wall"
    detour: int = 10
    holes: float = 0.1
    slip: float = 0.0
    seed: int = 0

    def check(self) -> LakeParams:
        _check_int("size", self.size, 4, 50)
        if self.kind not in LAKE_KINDS:
            raise ValueError(f"kind must be one of {', '.join(LAKE_KINDS)}, got {self.kind!r}.")
        _check_int("detour", self.detour, 2, None)
        _check_float("holes", self.holes, 0.0, 0.5)
        _check_float("slip", self.slip, 0.0, 1.0, high_open=True)
        _check_int("seed", self.seed, 0, None)
        return self


@dataclass(frozen=True)
class GarnetParams:
    """The parameters of a Garnet MDP and its change (see :mod:`erpo_torchrl.envs.generated`); ``gap`` is
    ``(lo, hi)`` in percent, ``hi`` ``None`` for no upper bound."""

    states: int
    actions: int = 4
    branching: int = 3
    changes: int | None = None  # None: max(1, states // 10)
    kind: str = "both"
    gap: tuple = (1.0, None)
    seed: int = 0

    def check(self) -> GarnetParams:
        _check_int("states", self.states, 2, None)
        _check_int("actions", self.actions, 2, 64)
        _check_int("branching", self.branching, 1, self.states)
        check_model_size(self.states, self.actions, self.branching,
                         what=f"a Garnet MDP of {self.states} states")
        changes = max(1, self.states // 10) if self.changes is None else self.changes
        _check_int("changes", changes, 1, self.states)
        if self.kind not in GARNET_KINDS:
            raise ValueError(f"kind must be one of {', '.join(GARNET_KINDS)}, got {self.kind!r}.")
        lo, hi = self.gap
        _check_float("gap (low end, %)", lo, 0.0, 100.0, high_open=True)
        if hi is not None:
            _check_float("gap (high end, %)", hi, lo, 100.0, low_open=True)
        _check_int("seed", self.seed, 0, None)
        return replace(self, changes=changes, gap=(float(lo), None if hi is None else float(hi)))


def _check_int(name, value, low, high) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (
            high is not None and value > high):
        where = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ValueError(f"{name} must be an integer {where}, got {value!r}.")


def _check_float(name, value, low, high, *, low_open=False, high_open=False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and (
        value < high if high_open else value <= high)
    if not ok:
        raise ValueError(f"{name} must be a number in {'(' if low_open else '['}{low}, {high}"
                         f"{')' if high_open else ']'}, got {value!r}.")


def _number(x: float) -> str:
    """A float as an id writes it: ``0``, ``0.1``, ``0.6666666666666666`` (exact, so that the
    id reads back the same float)."""
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def _lake_name(p: LakeParams) -> str:
    return (f"n{p.size}-{p.kind}-d{p.detour}-h{_number(p.holes)}-p{_number(p.slip)}"
            f"-s{p.seed}")


def _garnet_name(p: GarnetParams) -> str:
    lo, hi = p.gap
    gap = _number(lo) + ("" if hi is None else f"_{_number(hi)}")
    return f"S{p.states}-A{p.actions}-b{p.branching}-c{p.changes}-{p.kind}-g{gap}-s{p.seed}"


_NUM = r"(\d+(?:\.\d+)?(?:e-?\d+)?)"
_LAKE_TOKENS = {"size": r"n(\d+)", "detour": r"d(\d+)", "holes": f"h{_NUM}",
                "slip": f"p{_NUM}", "seed": r"s(\d+)"}
_GARNET_TOKENS = {"states": r"S(\d+)", "actions": r"A(\d+)", "branching": r"b(\d+)",
                  "changes": r"c(\d+)", "gap": f"g{_NUM}(?:_{_NUM})?", "seed": r"s(\d+)"}
# the parts of an id in words, for the messages
_WORDS = {"size": "n<size>", "detour": "d<detour>", "holes": "h<holes>", "slip": "p<slip>",
          "seed": "s<seed>", "states": "S<states>", "actions": "A<actions>",
          "branching": "b<branching>", "changes": "c<changes>", "gap": "g<lo>[_<hi>]"}


def _parse_name(name: str, tokens: dict, kinds: tuple, family: str) -> tuple[dict, bool]:
    """The parameters written in the middle of an id (``n8-wall-d10-s3``), and whether it is
    a base instance (``-base``)."""
    values: dict = {}
    base = False
    for token in name.split("-"):
        if token == "base":
            base = True
            continue
        if token in kinds:
            values["kind"] = token
            continue
        for key, pattern in tokens.items():
            match = re.fullmatch(pattern, token)
            if match:
                if key == "gap":
                    lo, hi = match.groups()
                    values[key] = (float(lo), None if hi is None else float(hi))
                elif key in ("holes", "slip"):
                    values[key] = float(match.group(1))
                else:
                    values[key] = int(match.group(1))
                break
        else:
            raise ValueError(f"unknown part {token!r} (a {family} id is made of "
                             f"{', '.join(_WORDS[key] for key in tokens)}, a kind "
                             f"({', '.join(kinds)}) and optionally 'base')")
    return values, base


@dataclass(frozen=True)
class _Generator:
    family: str
    params: type
    name: callable
    tokens: dict
    kinds: tuple
    required: str
    # the long names of the sweep's --generated SPEC
    keys: dict


GENERATORS: dict[str, _Generator] = {
    "RandomLake": _Generator(
        "RandomLake", LakeParams, _lake_name, _LAKE_TOKENS, LAKE_KINDS, "size",
        {"size": int, "kind": str, "detour": int, "holes": float, "slip": float}),
    "Garnet": _Generator(
        "Garnet", GarnetParams, _garnet_name, _GARNET_TOKENS, GARNET_KINDS, "states",
        {"states": int, "actions": int, "branching": int, "changes": int, "kind": str,
         "gap": "gap"}),
}


def _generator(name: str) -> _Generator:
    if name not in GENERATORS:
        raise ValueError(f"unknown generator {name!r}: one of {', '.join(GENERATORS)}.")
    return GENERATORS[name]


def parse_generator(spec: str) -> tuple[str, dict]:
    """``"RandomLake:size=8,detour=10"`` -> ``("RandomLake", {"size": 8, "detour": 10})``: the
    generator and its parameters as ``erpo sweep --generated`` writes them (Garnet's gap as
    ``gap=1-5`` or ``gap=1``, in percent).

    Raises:
        ValueError: an unknown generator or parameter, or a value of the wrong type.
    """
    name, _, text = spec.partition(":")
    gen = _generator(name.strip())
    params: dict = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in gen.keys:
            raise ValueError(f"a {gen.family} generator takes key=value pairs of "
                             f"{', '.join(gen.keys)}; got {item!r}.")
        cast = gen.keys[key]
        try:
            if cast == "gap":
                lo, _, hi = value.partition("-")
                params[key] = (float(lo), float(hi) if hi else None)
            else:
                params[key] = cast(value)
        except ValueError:
            raise ValueError(f"{key} of {gen.family} must be "
                             f"{'a range like 1-5' if cast == 'gap' else cast.__name__}, "
                             f"got {value!r}.") from None
    gen.params(seed=0, **params).check()
    return gen.family, params


def _parse_id(env_id: str):
    """``(generator, params, base)`` of a generated id, ``None`` for another id.

    Raises:
        KeyError: an id of a generator whose parameters are malformed or out of range.
    """
    for gen in GENERATORS.values():
        prefix = f"erpo/{gen.family}-"
        if not (env_id.startswith(prefix) and env_id.endswith("-v0")):
            continue
        try:
            values, base = _parse_name(env_id[len(prefix):-3], gen.tokens, gen.kinds, gen.family)
            if gen.required not in values:
                raise ValueError(f"it needs {_WORDS[gen.required]}")
            params = gen.params(**values).check()
        except (ValueError, TypeError) as err:
            example = ("erpo/RandomLake-n8-wall-d10-h0.1-p0-s3-v0" if gen.family == "RandomLake"
                       else "erpo/Garnet-S100-A4-b3-c10-both-g1_5-s0-v0")
            raise KeyError(f"{env_id!r} is not a {gen.family} instance: {err} (e.g. "
                           f"{example}; erpo_torchrl/envs/generated/)") from None
        return gen, params, base
    return None


def is_generated(env_id: str) -> bool:
    """Whether ``env_id`` names a generated instance (registered or not)."""
    try:
        return _parse_id(env_id) is not None
    except KeyError:
        return False


def _kwargs(params) -> dict:
    out = asdict(params)
    if "gap" in out:
        out["gap"] = list(out["gap"])  # gymnasium copies kwargs; a list reads back as the gap
    return out


def _rng(*key) -> np.random.Generator:
    """A generator seeded from ``key`` through SHA-256 (the same in every process)."""
    digest = hashlib.sha256(repr(key).encode()).digest()
    return np.random.default_rng(np.random.SeedSequence(int.from_bytes(digest[:16], "little")))
