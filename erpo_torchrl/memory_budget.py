"""The memory an exact tabular model may take, and the check that refuses a larger one.

Standard library only, so that a layout or an instance id is refused before torch is imported.
The budget is ``ERPO_MODEL_MEMORY_GIB`` GiB (default 4); a model's size is estimated from its
``S`` states, ``A`` actions and ``K`` successors a pair (its ``[S, A, K]`` tensors).
"""

from __future__ import annotations

import math
import os

__all__ = ["MODEL_MEMORY_VARIABLE", "ModelTooLarge", "check_model_size", "gib", "model_bytes",
           "model_memory_budget"]

#: the environment variable that sets the memory budget of an exact model, in GiB
MODEL_MEMORY_VARIABLE = "ERPO_MODEL_MEMORY_GIB"
_DEFAULT_BUDGET_GIB = 4.0
# bytes per successor entry of a model: its four [S, A, K] tensors (next state, probability,
# reward: 8 bytes each; end flag: 1) and the backups' derived weights and gathers (16)
_BYTES_PER_ENTRY = 41


class ModelTooLarge(ValueError):
    """An exact model whose estimated size exceeds the memory budget (:func:`check_model_size`)."""


def model_memory_budget() -> float:
    """The memory an exact model may take, in bytes: ``ERPO_MODEL_MEMORY_GIB`` GiB (default 4).

    Raises:
        ValueError: the variable is set to something other than a positive number, naming it.
    """
    text = os.environ.get(MODEL_MEMORY_VARIABLE)
    if text is None:
        return _DEFAULT_BUDGET_GIB * 2**30
    try:
        gib = float(text)
    except ValueError:
        gib = math.nan
    if not (math.isfinite(gib) and gib > 0):
        raise ValueError(f"{MODEL_MEMORY_VARIABLE} must be a positive number of GiB, "
                         f"got {text!r}.")
    return gib * 2**30


def model_bytes(n_states: int, n_actions: int, n_successors: int) -> int:
    """The estimated memory of an exact model of ``S`` states, ``A`` actions and at most ``K``
    next states a pair: its ``[S, A, K]`` tensors, the backups' derived ones and its start."""
    return n_states * (n_actions * n_successors * _BYTES_PER_ENTRY + 8)


def check_model_size(n_states: int, n_actions: int, n_successors: int, *, what: str,
                     overhead_per_state: int = 0) -> None:
    """Refuses a model whose estimated size exceeds :func:`model_memory_budget`.

    Args:
        n_states, n_actions, n_successors: ``S``, ``A`` and ``K`` (the most successors of a pair).
        what: what the model is of, for the message.
        overhead_per_state: bytes per state of whatever else building it takes (a toy-text
            env's ``P`` dict of Python lists, say).

    Raises:
        ModelTooLarge: naming the size, the budget and how to raise it.

    Examples:
        >>> check_model_size(10_000, 4, 1, what="a 100x100 lake")  # 1.6 MB: well within
        >>> try:
        ...     check_model_size(10**9, 4, 1, what="a huge lake")
        ... except ModelTooLarge as err:
        ...     print(err)  # doctest: +NORMALIZE_WHITESPACE
        the exact model of a huge lake would take about 160 GiB (1000000000 states x 4 actions
        x 1 successors), over the budget of 4 GiB; set ERPO_MODEL_MEMORY_GIB to raise it.
    """
    size = model_bytes(n_states, n_actions, n_successors) + n_states * overhead_per_state
    budget = model_memory_budget()
    if size > budget:
        raise ModelTooLarge(
            f"the exact model of {what} would take about {gib(size)} ({n_states} states x "
            f"{n_actions} actions x {n_successors} successors), over the budget of "
            f"{gib(budget)}; set {MODEL_MEMORY_VARIABLE} to raise it.")


def gib(size: float) -> str:
    """``size`` bytes in GiB, to three significant digits: ``gib(2**31)`` is ``'2 GiB'``."""
    return f"{size / 2**30:.3g} GiB"
