"""``--env-kwarg KEY=VALUE``, read strictly against the env's constructor.

The value is JSON (``false``, ``8``, ``null``, ``["SFFF", "FHFH"]``) or a Python literal
(``False``, ``None``, ``(1, 0, 0)``, ``'8x8'``). A bare word that is neither is a string only
where the constructor's parameter takes one (annotated ``str``, or a string default): a typo
such as ``is_slippery=flase`` is refused, naming the value and what the parameter takes, rather
than passed on as a string that the env reads as true.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import json
import os
import sys
import types
import typing
from typing import Any

import gymnasium as gym

__all__ = ["parse_env_kwarg", "parse_env_kwargs"]

_OPTION = "--env-kwarg"


def parse_env_kwargs(gym_id: str, texts: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """The make kwargs of ``gym_id`` from ``KEY=VALUE`` texts (:func:`parse_env_kwarg`), each
    key once.

    Raises:
        ValueError: a text that is not ``KEY=VALUE``, a key given twice, a key the env does not
            take, a value that is neither JSON nor a Python literal where the parameter takes no
            string, a string where it takes a bool or a number; or an id gymnasium cannot find.

    Examples:
        >>> from erpo_torchrl.envs.user_kwargs import parse_env_kwargs
        >>> parse_env_kwargs("FrozenLake-v1", ["is_slippery=False", "map_name=8x8"])
        {'is_slippery': False, 'map_name': '8x8'}
    """
    if not texts:
        return {}
    params = _parameters(gym_id)
    kwargs: dict[str, Any] = {}
    for text in texts:
        key, value = parse_env_kwarg(gym_id, text, params=params)
        if key in kwargs:
            raise ValueError(f"{_OPTION} {key}=...: {key!r} is given twice ({key}={kwargs[key]!r} "
                             f"and {text!r}); give each key once.")
        kwargs[key] = value
    _check_map(gym_id, kwargs)
    return kwargs


# gymnasium's maps given as kwargs, by entry point: (the kwarg, the cells its env knows, the
# cells there must be exactly one of, the cells there must be at least one of). The env itself
# reads an unknown cell as frozen ice, so a typo would change the problem silently.
_MAPS = {
    "gymnasium.envs.toy_text.frozen_lake:FrozenLakeEnv": ("desc", "SFHG", "S", "G"),
}


def _check_map(gym_id: str, kwargs: dict[str, Any]) -> None:
    """Refuses a map kwarg of a known gymnasium env (:data:`_MAPS`) with an unknown cell,
    rows of unequal length, or without its start or goal; the cell named by row and column."""
    spec = gym.spec(gym_id.rpartition(":")[2])
    known = _MAPS.get(spec.entry_point) if isinstance(spec.entry_point, str) else None
    if known is None or kwargs.get(known[0]) is None:
        return
    key, cells, one, some = known
    rows = kwargs[key]
    if not isinstance(rows, (list, tuple)) or not rows or not all(
            isinstance(row, (str, list, tuple)) for row in rows):
        raise ValueError(f"{_OPTION} {key}=...: {gym_id}'s {key} is a list of rows (strings "
                         f"of the cells {cells}), got {rows!r}.")
    rows = ["".join(map(str, row)) for row in rows]
    if len({len(row) for row in rows}) != 1:
        raise ValueError(f"{_OPTION} {key}=...: the rows of {gym_id}'s map have unequal lengths "
                         f"{[len(row) for row in rows]}.")
    for r, row in enumerate(rows):
        for c, cell in enumerate(row):
            if cell not in cells:
                raise ValueError(f"{_OPTION} {key}=...: row {r}, column {c} of {gym_id}'s map is "
                                 f"{cell!r}; its cells are {', '.join(cells)}.")
    text = "".join(rows)
    if text.count(one) != 1 or some not in text:
        raise ValueError(f"{_OPTION} {key}=...: {gym_id}'s map needs exactly one {one!r} and at "
                         f"least one {some!r}; it has {text.count(one)} and {text.count(some)}.")


def parse_env_kwarg(gym_id: str, text: str, *, params: dict | None = None) -> tuple[str, Any]:
    """``(key, value)`` of one ``KEY=VALUE`` text for ``gym_id`` (see the module).

    ``params``: the constructor's parameters (:func:`_parameters`), looked up when not given.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or not key.isidentifier():
        raise ValueError(f"{_OPTION} must be KEY=VALUE with KEY a keyword argument of the env, "
                         f"got {text!r}.")
    params = _parameters(gym_id) if params is None else params
    param = params.get(key)
    if param is None and "**" not in params:
        names = ", ".join(n for n in params if n != "**")
        raise ValueError(f"{_OPTION} {text}: {gym_id} takes no keyword argument {key!r}; it "
                         f"takes {names}.")
    kind = _kind(param)
    try:
        value = json.loads(raw)
    except ValueError:
        try:
            value = ast.literal_eval(raw.strip())
        except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
            value = _bare_word(gym_id, key, raw, kind, param)
    if isinstance(value, str) and kind in ("a bool", "a number"):
        raise ValueError(f"{_OPTION} {key}={raw}: {gym_id}'s {key} takes {kind}"
                         f"{_default_text(param)}, not the string {value!r}: "
                         f"{_how_to_give(kind)}.")
    return key, value


def _bare_word(gym_id: str, key: str, raw: str, kind: str | None, param) -> str:
    """``raw`` as a string where the parameter takes one, else the error that says why not."""
    if kind == "a string":
        return raw
    given = f"{_OPTION} {key}={raw}: {raw!r} is neither JSON nor a Python literal"
    stripped = raw.strip()
    if stripped[:1] in "[({" and stripped[-1:] in "])}":
        items = [item.strip().strip("'\"") for item in stripped[1:-1].split(",")]
        quoted = json.dumps(items) if stripped[0] in "[(" else None
        raise ValueError(
            given + " (a list of unquoted words, as Hydra writes it, is not one on the command "
            "line): quote each string"
            + (f", e.g. {_OPTION} '{key}={quoted}'" if quoted is not None else "") + ".")
    if kind is None:
        raise ValueError(
            f"{given}, and {gym_id}'s {key} is not declared to take a string (no str annotation "
            f"or string default): give JSON or a Python literal (true, false, null, a number, a "
            f"list), or quote a string ({_OPTION} '{key}=\"{raw}\"').")
    raise ValueError(f"{given}; {gym_id}'s {key} {_takes(kind, param)}{_default_text(param)}, "
                     f"not a string: {_how_to_give(kind)}.")


def _takes(kind: str, param) -> str:
    """``takes a bool``, or for another type what the parameter is declared as."""
    if kind != "another type" or param.annotation is inspect.Parameter.empty:
        return f"takes {kind}" if kind != "another type" else "takes no string"
    return f"is declared {inspect.formatannotation(param.annotation)}"


def _how_to_give(kind: str) -> str:
    return {
        "a bool": "give true or false (JSON), or True or False (Python)",
        "a number": "give a number, e.g. 8 or 0.5",
    }.get(kind, "give JSON or a Python literal (true, false, null, a number, a list), or quote a "
               "string")


def _default_text(param) -> str:
    if param is None or param.default is inspect.Parameter.empty:
        return ""
    return f" (its default is {param.default!r})"


def _kind(param) -> str | None:
    """What a constructor parameter takes, as far as its annotation or default says: ``"a
    string"`` (a bare word is one), ``"a bool"``, ``"a number"``, ``"another type"`` (a bare
    word is refused, quoted strings are not), or ``None``: unknown (undeclared)."""
    if param is None:
        return None
    annotation = param.annotation
    if annotation is not inspect.Parameter.empty:
        found = _annotation_kinds(annotation)
        if found is not None:
            if "str" in found:
                return "a string"
            if found == {"bool"}:
                return "a bool"
            if found and found <= {"int", "float"}:
                return "a number"
            return "another type"
    default = param.default
    if isinstance(default, str):
        return "a string"
    if isinstance(default, bool):
        return "a bool"
    if isinstance(default, (int, float)):
        return "a number"
    if default is inspect.Parameter.empty:
        return None
    return "another type"  # None, a tuple, a list, an object: no string by default


def _annotation_kinds(annotation) -> set[str] | None:
    """The top-level types of an annotation (``None`` dropped), as names: ``{"str"}``,
    ``{"bool"}``, ``{"int", "float"}``, ``{"other"}``; ``None`` where it says nothing (``Any``)."""
    if isinstance(annotation, str):  # not resolved: read the words of its top level
        text = annotation.replace(" ", "")
        depth, parts, current = 0, [], ""
        for char in text:
            depth += char == "["
            depth -= char == "]"
            if depth == 0 and char == "|":
                parts.append(current)
                current = ""
            else:
                current += char
        parts.append(current)
        names = set()
        for part in parts:
            head = part.split("[", 1)[0].rsplit(".", 1)[-1]
            if head in ("Optional", "Union"):
                inner = _annotation_kinds(part[len(part.split("[", 1)[0]) + 1:-1]
                                          .replace(",", "|"))
                names |= inner or set()
            elif head == "Literal":
                names.add("str" if ("'" in part or '"' in part) else "other")
            elif head in ("None", "NoneType"):
                continue
            elif head in ("Any", "object"):
                return None
            else:
                names.add(head if head in ("str", "bool", "int", "float") else "other")
        return names
    if annotation is typing.Any or annotation is object:
        return None
    origin = typing.get_origin(annotation)
    if origin is typing.Union or (hasattr(types, "UnionType") and origin is types.UnionType):
        names = set()
        for arg in typing.get_args(annotation):
            inner = _annotation_kinds(arg)
            if inner is None:
                return None
            names |= inner
        return names
    if origin is typing.Literal:
        return {"str" if any(isinstance(a, str) for a in typing.get_args(annotation)) else "other"}
    if annotation is type(None):
        return set()
    if annotation in (str, bool, int, float):
        return {annotation.__name__}
    return {"other"}


def _parameters(gym_id: str) -> dict[str, inspect.Parameter]:
    """The keyword parameters of ``gym_id``'s entry point (its class's ``__init__``) and of
    ``gymnasium.make`` (``max_episode_steps``, ...), by name; ``"**"`` where the entry point
    takes any keyword.

    Raises:
        ValueError: an id gymnasium cannot find (the message names it).
    """
    if ":" in gym_id and os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())  # "module:Id" imports module, as the registry does
    from gymnasium.envs.registration import load_env_creator

    try:
        module, _, name = gym_id.rpartition(":")
        if module:
            importlib.import_module(module)
        spec = gym.spec(name)
        creator = (load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str)
                   else spec.entry_point)
    except (gym.error.Error, ModuleNotFoundError, AttributeError, ValueError) as err:
        raise ValueError(f"cannot make the gymnasium env {gym_id!r}: {err}") from err
    try:
        signature = inspect.signature(creator, eval_str=True)
    except Exception:  # an annotation that does not evaluate: read them as text
        try:
            signature = inspect.signature(creator)
        except (TypeError, ValueError):
            return {"**": None}  # no signature to read: any keyword, none declared
    params: dict = {}
    for name, param in signature.parameters.items():
        if param.kind is inspect.Parameter.VAR_KEYWORD:
            params["**"] = None
        elif param.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD,
                            inspect.Parameter.KEYWORD_ONLY):
            params[name] = param
    for name, param in inspect.signature(gym.make).parameters.items():
        if name != "id" and param.kind is not inspect.Parameter.VAR_KEYWORD:
            params.setdefault(name, param)
    # the spec's own kwargs are keywords the entry point takes
    for name in spec.kwargs:
        params.setdefault(name, inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY,
                                                  default=spec.kwargs[name]))
    return params
