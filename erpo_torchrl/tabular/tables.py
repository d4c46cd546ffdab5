"""Policy tables in and out: a ``[n_states, n_actions]`` table saved as plain tensors, read
back with no pickle, and its digest.

A table file is either a ``.npy`` array (read with ``allow_pickle=False``) or a file of
``torch.save`` holding a tensor or a dict of tensors with a ``"policy"`` entry (read with
``weights_only=True``: no code runs). :func:`save_table` writes the dict form.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

import torch

__all__ = ["DEPLOY_NOTE", "load_table", "remove_stale_temps", "save_atomically", "save_table",
           "table_sha256"]

# the "deploy" entry of a run's policy.pt: which of its tables to deploy
DEPLOY_NOTE = (
    "deploy 'greedy': the one-hot [n_states, n_actions] table of the run's greedy policy (one "
    "action per state), the policy whose return the run reports as greedy_return; 'policy' is "
    "the run's stochastic table (for ERPO the training policy w * pi_star + (1 - w) * pi_new, "
    "which explores), whose digest is table_sha256"
)


def table_sha256(table: torch.Tensor) -> str:
    """SHA-256 of a table's values as float32, row-major: equal tables give equal digests.

    Examples:
        >>> import torch
        >>> from erpo_torchrl.tabular import table_sha256
        >>> table_sha256(torch.eye(2)) == table_sha256(torch.eye(2, dtype=torch.float64))
        True
    """
    values = table.detach().to(device="cpu", dtype=torch.float32).contiguous()
    return hashlib.sha256(values.numpy().tobytes()).hexdigest()


def save_table(path: str | Path, table: torch.Tensor, **extra: torch.Tensor | str) -> Path:
    """Writes ``{"policy": table, **extra}`` (plain tensors, and strings such as a
    ``"deploy"`` note) to ``path`` with ``torch.save``, atomically: a temporary file in the same
    folder, then a rename, so that a reader never sees half a file.

    Examples:
        >>> import tempfile, torch
        >>> from erpo_torchrl.tabular import load_table, save_table
        >>> path = save_table(tempfile.mkdtemp() + "/policy.pt", torch.full((3, 2), 0.5))
        >>> load_table(path, n_states=3, n_actions=2)[0]
        tensor([0.5000, 0.5000])
    """
    tensors = {"policy": table, **extra}
    return save_atomically({k: v.detach().cpu().clone() if isinstance(v, torch.Tensor) else str(v)
                            for k, v in tensors.items()}, path)


def save_atomically(content: object, path: str | Path) -> Path:
    """``torch.save`` of ``content`` to ``path`` through a temporary file in the same folder,
    flushed to disk, then renamed over ``path``: a reader never sees half a file, and a crash
    while saving leaves the previous file as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(content, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # the rename made durable, where a directory can be opened
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
    return path


# the temporary files of save_atomically: mkstemp's ".<name>." + 8 random characters + ".tmp"
_TEMP_NAME = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")


def remove_stale_temps(directory: str | Path) -> list[Path]:
    """Removes the temporary files that :func:`save_atomically` left in ``directory``
    (``.<name>.*.tmp``: a process killed while saving); returns them.

    Only for a directory no other process is saving into (one this process holds the lock
    of): a live save's temporary file would be removed too.
    """
    removed = []
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return removed
    for entry in entries:
        if _TEMP_NAME.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
            try:
                os.unlink(entry.path)
            except FileNotFoundError:
                continue
            removed.append(Path(entry.path))
    return removed


def load_table(path: str | Path, *, n_states: int, n_actions: int, entry: str = "policy"
               ) -> torch.Tensor:
    """The ``[n_states, n_actions]`` float32 table of a file (see the module's formats): of a
    dict, its ``entry`` (``"policy"``, or e.g. ``"greedy"`` of a run's ``policy.pt``).

    Raises:
        ValueError: a missing file, one that is not a table file (nothing of it is run), a
            table of another shape, or rows that are not distributions; the message names the
            file, what was found and what was expected.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no policy file {str(path)!r}.")
    try:
        if path.suffix == ".npy":
            import numpy as np

            table = torch.from_numpy(np.load(path, allow_pickle=False))
        else:
            table = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # any unreadable content: named, never run
        raise ValueError(
            f"{path} is not a policy table (a .npy array, or a torch.save'd tensor or dict of "
            f"tensors with a 'policy' entry; no pickle is read): {type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''}".rstrip(": ")
        ) from None
    if isinstance(table, dict):
        if table and all(str(k).endswith((".weight", ".bias")) for k in table):
            raise ValueError(
                f"{path} holds a network's state dict, not a table: save a TorchRL policy as "
                "{'state_dict': ..., 'kind': 'categorical' or 'q-value'} "
                "(erpo_torchrl.modules.save_torchrl_policy) to give it as a base policy."
            )
        if not isinstance(table.get(entry), torch.Tensor):
            raise ValueError(f"{path} holds a dict with no tensor {entry!r} entry: "
                             f"keys {sorted(map(str, table))}.")
        table = table[entry]
    elif entry != "policy":
        raise ValueError(f"{path} holds one table, not a dict with a {entry!r} entry.")
    if not isinstance(table, torch.Tensor):
        raise ValueError(f"{path} must hold one tensor, got {type(table).__name__}.")
    if tuple(table.shape) != (n_states, n_actions):
        raise ValueError(
            f"{path} holds a table of shape {list(table.shape)}; the env has {n_states} states "
            f"and {n_actions} actions, so it must be [{n_states}, {n_actions}]."
        )
    if table.is_complex() or table.dtype == torch.bool:  # a cast would drop or invent
        raise ValueError(f"{path} holds a table of dtype {table.dtype}: a policy table holds "
                         "real probabilities (a float or integer dtype).")
    table = table.float()
    sums = table.sum(-1)
    if not torch.isfinite(table).all() or (table < 0).any() or not torch.allclose(
        sums, torch.ones_like(sums), atol=1e-4
    ):
        raise ValueError(f"{path}: every row must be a probability distribution (non-negative, "
                         "summing to 1).")
    return table
