"""The checkpoint of a table trainer's run: everything it needs to go on exactly, in one file
that is read with no pickle.

A checkpoint directory holds ``checkpoint.pt``, written by ``torch.save`` and read with
``weights_only=True`` (plain tensors, numbers, strings, lists and dicts: no code runs):

- ``"format"`` (``"erpo-torchrl-checkpoint"``) and ``"version"``;
- ``"run"``: what the run is (env id, table shape, seed, backend, settings), checked on resume;
- ``"trainer"``: the frame, log, save and update counters;
- ``"loss"``: the objective's ``state_dict`` (the policy's tables and ``w``, its model of the
  env, the steps it carries over, its stopping rule);
- ``"hooks"``: the ``state_dict`` of every hook the trainer registered (the exact
  evaluation's history, ...);
- ``"rng"``: the states of the global generators of torch, numpy and Python;
- ``"collector"``: for a collector in this process over a batched tabular env, its position,
  the root its next batch starts from and the env copies' states, step counts and generator
  (``None`` otherwise: the env copies then start again on resume).

It is written atomically: a temporary file in the same directory, flushed to disk, then renamed
over the previous one; a crash while saving leaves the previous checkpoint as it was.
"""

from __future__ import annotations

import math
import os
import random
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from erpo_torchrl import compat
from erpo_torchrl.tabular.tables import save_atomically

__all__ = [
    "CHECKPOINT_FILE",
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "DirectoryLock",
    "StopOnSignals",
    "checkpoint_frames",
    "load_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "erpo-torchrl-checkpoint"
CHECKPOINT_FILE = "checkpoint.pt"
_VERSION = 1
# the settings a resumed run may change: its frame budget
_FREE_SETTINGS = {"total_frames"}


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not belong to the run, named with the reason."""


def save_checkpoint(trainer: Any, directory: str | Path, *, run: dict) -> Path:
    """Writes the whole state of ``trainer``'s run to ``directory/checkpoint.pt``, atomically.

    Args:
        trainer: a :class:`~erpo_torchrl.trainers.erpo.TableTrainer`.
        directory: the checkpoint directory (made if missing).
        run: what the run is (plain values), checked when the checkpoint is loaded.
    """
    content = {"format": CHECKPOINT_FORMAT, "version": _VERSION, "run": dict(run),
               **_state(trainer)}
    return save_atomically(content, Path(directory) / CHECKPOINT_FILE)


def checkpoint_frames(directory: str | Path) -> int | None:
    """The frames of the checkpoint in ``directory``; ``None`` if it holds none.

    Raises:
        CheckpointError: a checkpoint file that cannot be read (named, with the reason).
    """
    path = Path(directory) / CHECKPOINT_FILE
    if not path.is_file():
        return None
    return int(_read(path)["trainer"]["collected_frames"])


def load_checkpoint(trainer: Any, directory: str | Path, *, run: dict) -> dict:
    """Restores ``trainer``'s run from ``directory/checkpoint.pt``; returns the saved ``run``.

    Nothing is half-loaded: on any error the trainer is left as it was.

    Raises:
        CheckpointError: no checkpoint there, a file that is truncated, corrupted, of another
            format or version, or of another run (env, table shape, backend or settings other
            than ``total_frames``); the message names the file and what was wrong.
    """
    path = Path(directory) / CHECKPOINT_FILE
    if not path.is_file():
        raise CheckpointError(f"no checkpoint in {directory} (no {CHECKPOINT_FILE}).")
    content = _read(path)
    saved, now = _flat(content["run"]), _flat(run)
    differ = sorted(k for k in saved.keys() | now.keys()
                    if k.removeprefix("config.") not in _FREE_SETTINGS
                    and not _same(saved.get(k), now.get(k)))
    if differ:
        shown = ", ".join(f"{k}: saved {saved.get(k)!r}, now {now.get(k)!r}" for k in differ)
        raise CheckpointError(f"{path} is the checkpoint of another run ({shown}).")
    before = _state(trainer)
    try:
        _apply(trainer, content)
    except Exception as err:  # noqa: BLE001  restore, then name what did not fit
        _apply(trainer, before)
        raise CheckpointError(f"{path} does not fit this run: {type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''}") from None
    return content["run"]


def _read(path: Path) -> dict:
    try:
        content = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001  truncated, corrupted, or needing pickle: named
        first = str(err).splitlines()[0] if str(err) else ""
        raise CheckpointError(f"{path} is not a readable checkpoint (truncated, corrupted, or "
                              f"not a checkpoint; no pickle is read): {type(err).__name__}"
                              + (f": {first}" if first else "")) from None
    if not isinstance(content, dict) or content.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a checkpoint of format {CHECKPOINT_FORMAT!r}.")
    if content.get("version") != _VERSION:
        raise CheckpointError(f"{path} is a checkpoint of version {content.get('version')!r}; "
                              f"this version of erpo-torchrl reads version {_VERSION}.")
    missing = {"run", "trainer", "loss", "hooks", "rng", "collector"} - set(content)
    if missing:
        raise CheckpointError(f"{path} lacks the entries {sorted(missing)}.")
    return content


def _state(trainer: Any) -> dict:
    collector = trainer.collector
    env = getattr(collector, "env", None)
    in_process = hasattr(env, "copies_state") and _has_carrier(collector)
    return {
        # the counters of TorchRL's Trainer (its _last_log: the frames of each metric's last
        # write)
        "trainer": {"collected_frames": int(trainer.collected_frames),
                    "_last_log": dict(trainer._last_log), "_last_save": int(trainer._last_save),
                    "_optim_count": int(trainer._optim_count)},
        "loss": {k: v.detach().clone() if isinstance(v, torch.Tensor) else v
                 for k, v in trainer.loss_module.state_dict().items()},
        "hooks": {name: module.state_dict() for name, module in trainer._modules.items()},
        "rng": _rng_states(),
        "collector": {
            "position": compat.collector_position(collector),
            "carrier": compat.carrier(collector).to_dict(),
            "env": env.copies_state(),
        } if in_process else None,
    }


def _apply(trainer: Any, content: dict) -> None:
    hooks = content["hooks"]
    if set(hooks) != set(trainer._modules):
        raise ValueError(f"the checkpoint has the hooks {sorted(hooks)}, this run "
                         f"{sorted(trainer._modules)}")
    trainer.loss_module.load_state_dict(content["loss"])
    for name, state in hooks.items():
        trainer._modules[name].load_state_dict(state)
    collector = content["collector"]
    if collector is not None:
        if not hasattr(getattr(trainer.collector, "env", None), "copies_state"):
            raise ValueError("the checkpoint holds a batched tabular env's copies; this run "
                             "collects otherwise")
        current = compat.carrier(trainer.collector)
        saved = TensorDict(collector["carrier"], batch_size=current.batch_size,
                           device=current.device)
        if set(saved.keys(True, True)) != set(current.keys(True, True)):
            raise ValueError("the saved collector state has other entries than this run's")
        trainer.collector.env.load_copies_state(collector["env"])
        compat.set_carrier(trainer.collector, saved)
        compat.set_collector_position(trainer.collector, collector["position"])
    _set_rng_states(content["rng"])
    for name, value in content["trainer"].items():
        setattr(trainer, name, dict(value) if isinstance(value, dict) else int(value))


def _rng_states() -> dict:
    """The global generators of torch, numpy and Python, as plain tensors and numbers."""
    _, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached": float(cached)},
            "python": {"version": version, "state": torch.tensor(internal, dtype=torch.int64),
                       "gauss_next": gauss_next}}


def _set_rng_states(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    saved = rng["numpy"]
    np.random.set_state(("MT19937", saved["keys"].numpy().astype(np.uint32), saved["pos"],
                         saved["has_gauss"], saved["cached"]))
    saved = rng["python"]
    random.setstate((saved["version"], tuple(saved["state"].tolist()), saved["gauss_next"]))


def _has_carrier(collector: Any) -> bool:
    try:
        return compat.carrier(collector) is not None
    except compat.CompatError:  # a collector with workers in other processes
        return False


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _flat(run: dict) -> dict:
    """A run's description with its settings as ``config.<name>`` keys."""
    return {**{k: v for k, v in run.items() if k != "config"},
            **{f"config.{k}": v for k, v in run.get("config", {}).items()}}


class StopOnSignals:
    """While active, SIGINT and SIGTERM ask ``trainer`` to stop at the end of the current batch
    (the trainer then saves its final checkpoint, if it has a checkpoint directory) instead of
    raising in the middle of one; a second signal ends the process at once.

    ``signum`` is the signal received, ``None`` if none was. Installed only in the main thread
    (Python delivers signals there); elsewhere it does nothing.

    Examples:
        >>> from erpo_torchrl.trainers.checkpoint import StopOnSignals
        >>> class Trainer:
        ...     def request_stop(self, reason): print("stop:", reason)
        >>> with StopOnSignals(Trainer()) as caught:
        ...     pass
        >>> caught.signum is None
        True
    """

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self, trainer: Any) -> None:
        self.trainer = trainer
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:  # a second signal: no more waiting
            self._restore()
            signal.raise_signal(signum)
            return
        self.signum = signum
        self.trainer.request_stop(signal.Signals(signum).name)  # the reason: "SIGTERM", ...

    def __enter__(self) -> StopOnSignals:
        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                signum = getattr(signal, name)
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def __exit__(self, *exc: Any) -> None:
        self._restore()


class DirectoryLock:
    """A run's claim on a directory: the file ``.lock`` in it, holding the owner's pid.

    Taking it fails while another live process holds it; a lock left by a process that is gone
    (killed) is taken over. :meth:`release` removes it.

    Raises:
        CheckpointError: the directory is in use by a live run, named with its pid.

    Examples:
        >>> import tempfile
        >>> from erpo_torchrl.trainers.checkpoint import DirectoryLock
        >>> lock = DirectoryLock(tempfile.mkdtemp())
        >>> lock.path.read_text() == str(os.getpid())
        True
        >>> lock.release(); lock.path.exists()
        False
    """

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / ".lock"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):  # a second try after clearing a stale lock
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                if owner is not None and owner != os.getpid() and _alive(owner):
                    raise CheckpointError(f"{self.path.parent} is in use by a live run (pid "
                                          f"{owner}): wait for it, or give another directory."
                                          ) from None
                self.path.unlink(missing_ok=True)  # left by a run that is gone
                continue
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return
        raise CheckpointError(f"cannot take the lock {self.path}: another run took it first.")

    def _owner(self) -> int | None:
        try:
            return int(self.path.read_text().strip())
        except (OSError, ValueError):
            return None

    def release(self) -> None:
        """Removes the lock if this process holds it."""
        if self._owner() == os.getpid():
            self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True
