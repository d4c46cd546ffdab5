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
  (``None`` otherwise: the env copies then start again on resume);
- ``"digest"`` (version 2): the sha256 of every tensor's dtype, shape and bytes and of every
  other entry's values, checked at load, so that a file changed on disk (a flipped byte) is
  refused rather than loaded. A version-1 file (before the digest) is still read, unchecked.

It is written atomically: a temporary file in the same directory, flushed to disk, then renamed
over the previous one; a crash while saving leaves the previous checkpoint as it was, and the
temporary file it left is removed by the next run that takes the directory (or the next save).
"""

from __future__ import annotations

import fcntl
import hashlib
import math
import os
import random
import signal
import threading
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from erpo_torchrl import compat
from erpo_torchrl.tabular.tables import remove_stale_temps, save_atomically
from erpo_torchrl.watchdog import pid_alive

__all__ = [
    "CHECKPOINT_FILE",
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "DirectoryLock",
    "StopOnSignals",
    "checked_checkpoint_dir",
    "checkpoint_frames",
    "holds_lock",
    "load_checkpoint",
    "run_finished",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "erpo-torchrl-checkpoint"
CHECKPOINT_FILE = "checkpoint.pt"
_VERSION = 2  # 2: with a digest of its contents
_READ_VERSIONS = (1, 2)  # 1: before the digest, read unchecked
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
    content["digest"] = _digest(content)
    path = save_atomically(content, Path(directory) / CHECKPOINT_FILE)
    if holds_lock(directory):  # a killed save's temporary files: never those of a live run
        remove_stale_temps(directory)
    return path


def checkpoint_frames(directory: str | Path) -> int | None:
    """The frames of the checkpoint in ``directory``; ``None`` if it holds none.

    Raises:
        CheckpointError: a checkpoint file that cannot be read (named, with the reason).
    """
    path = Path(directory) / CHECKPOINT_FILE
    if not path.is_file():
        return None
    return int(_read(path)["trainer"]["collected_frames"])


def checked_checkpoint_dir(directory: str | Path | None, resume: bool) -> int | None:
    """The frames of the checkpoint in ``directory`` to resume from (``None``: a fresh run),
    once the temporary files of a save killed there are removed (the caller holds the
    directory's :class:`DirectoryLock`, so none is a live run's).

    Raises:
        CheckpointError: a checkpoint there without ``resume``, none there with it, or one
            that cannot be read; before anything of the run is built.
    """
    if directory is None:
        if resume:
            raise CheckpointError("resume needs the checkpoint directory of the run to resume "
                                  "(--checkpoint DIR).")
        return None
    remove_stale_temps(directory)
    frames = checkpoint_frames(directory)
    if frames is not None and not resume:
        raise CheckpointError(
            f"{directory} holds the checkpoint of a run at {frames} frames: continue it with "
            "--resume (resume=True), or give another checkpoint directory."
        )
    if frames is None and resume:
        raise CheckpointError(f"no checkpoint in {directory} to resume (no {CHECKPOINT_FILE}).")
    return frames


def run_finished(trainer: Any) -> bool:
    """Whether ``trainer``'s run is over already (resumed from the checkpoint of a finished
    run): it has its frame budget, or its objective's stopping rule is met. Training it would
    collect one more batch."""
    return (trainer.collected_frames >= trainer.total_frames
            or bool(getattr(trainer.loss_module, "should_stop", False)))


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
    # checked after the structural checks above, which name a foreign or misshapen file more
    # precisely; a corrupted file is never left applied
    bad = _corrupted_entry(content) if content["version"] >= 2 else None
    if bad is not None:
        _apply(trainer, before)
        raise CheckpointError(f"{path} is corrupted: the digest of entry {bad} does not match "
                              "(the file changed on disk after it was saved).")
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
    version = content.get("version")
    if type(version) is not int or version not in _READ_VERSIONS:
        raise CheckpointError(f"{path} is a checkpoint of version {version!r}; this version of "
                              "erpo-torchrl reads version 1 (unchecked, before the digest) and "
                              "version 2.")
    missing = ({"run", "trainer", "loss", "hooks", "rng", "collector"}
               | ({"digest"} if version >= 2 else set())) - set(content)
    if missing:
        raise CheckpointError(f"{path} lacks the entries {sorted(missing)}.")
    run, trainer = content["run"], content["trainer"]
    if not (isinstance(run, dict) and isinstance(run.get("config", {}), dict)
            and isinstance(trainer, dict) and type(trainer.get("collected_frames")) is int):
        raise CheckpointError(f"{path} is corrupted: its 'run' or 'trainer' entry is not of a "
                              "checkpoint.")
    return content


def _digest(content: dict) -> dict:
    """The digest of a checkpoint's ``content`` (its ``"digest"`` entry left out): the sha256
    of each tensor's dtype, shape and bytes, in order, and of each entry's other values."""
    tensors: list[list[str]] = []
    entries = {str(key): hashlib.sha256(_canonical(value, str(key), tensors).encode()
                                        ).hexdigest()
               for key, value in content.items() if key != "digest"}
    return {"algorithm": "sha256", "tensors": tensors, "entries": entries}


def _canonical(value: Any, where: str, tensors: list[list[str]]) -> str:
    """``value`` as text, exactly (floats by ``repr``); each tensor stands as its dtype and
    shape there, its bytes' digest appended to ``tensors`` with its place ``where``."""
    if isinstance(value, torch.Tensor):
        data = value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()
        head = f"tensor({value.dtype}, {list(value.shape)})"
        tensors.append([where, hashlib.sha256(head.encode() + data.tobytes()).hexdigest()])
        return head
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k!r}: {_canonical(v, f'{where}/{k}', tensors)}"
                               for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        inner = ", ".join(_canonical(v, f"{where}/{i}", tensors) for i, v in enumerate(value))
        return f"{type(value).__name__}[{inner}]"
    return f"{type(value).__name__}:{value!r}"


def _corrupted_entry(content: dict) -> str | None:
    """The first entry (a tensor's place, such as ``loss/actor_network.pi_new``, or a top-level
    entry) whose digest differs from the saved one; ``None`` when all match."""
    saved = content["digest"]
    try:
        now = _digest(content)
        if saved["algorithm"] != now["algorithm"]:
            return "digest"
        if len(saved["tensors"]) != len(now["tensors"]):
            return "digest"
        for (place, digest), kept in zip(now["tensors"], saved["tensors"]):
            if list(kept) != [place, digest]:
                return place
        for key, digest in now["entries"].items():
            if saved["entries"].get(key) != digest:
                return key
        return "digest" if set(saved["entries"]) != set(now["entries"]) else None
    except Exception:  # noqa: BLE001  a digest entry that is itself damaged
        return "digest"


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
    """A run's claim on a directory: an exclusive ``flock`` on the file ``.lock`` in it, held
    for the run's life, the file holding the owner's pid (named when another run is refused).

    Two processes never both hold it: the kernel grants the flock to one. It is released when
    the owner ends, however it ends (SIGKILL too), so a lock left by a killed run is taken over
    with no pid check. A ``.lock`` that names another live process but is not flocked (written
    by an erpo-torchrl before this lock) still refuses the directory. :meth:`release` (also
    ``with DirectoryLock(...)``) removes the file; a process forked from the owner (a collector
    worker) does not hold it.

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
        self._fd: int | None = None
        fd = self._flocked()
        owner = _pid_in(fd)
        if owner is not None and owner != os.getpid() and pid_alive(owner):
            os.close(fd)  # an older erpo-torchrl's lock, of a run still alive
            raise CheckpointError(self._in_use(owner))
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd
        _HELD[self._key] = self

    def _flocked(self) -> int:
        """A descriptor of ``.lock`` with this process's flock on it."""
        for _ in range(1_000):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise CheckpointError(self._in_use(self._holder())) from None
            except OSError as err:  # a file system with no locks
                os.close(fd)
                raise CheckpointError(f"cannot lock {self.path}: {err.strerror}.") from None
            if _same_file(fd, self.path):
                return fd
            os.close(fd)  # the file of a lock released (removed) meanwhile: open the new one
        raise CheckpointError(f"cannot take the lock {self.path}: it is removed and made again "
                              "without end.")

    def _holder(self) -> int | None:
        """The pid in the file of a lock held by another process; it writes it just after
        taking the flock, so an empty file is read again for a moment."""
        for _ in range(50):
            try:
                text = self.path.read_text().strip()
            except OSError:
                text = ""
            if text.isdigit():
                return int(text)
            time.sleep(0.005)
        return None

    def _in_use(self, owner: int | None) -> str:
        return (f"{self.path.parent} is in use by a live run (pid "
                f"{owner if owner is not None else 'unknown'}): wait for it, or give another "
                "directory.")

    @property
    def _key(self) -> str:
        return os.path.realpath(self.path.parent)

    @property
    def held(self) -> bool:
        """Whether this lock holds its directory."""
        return self._fd is not None

    def release(self) -> None:
        """Removes the lock if this object holds it (again: nothing)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if _HELD.get(self._key) is self:
            _HELD.pop(self._key, None)
        try:
            if _same_file(fd, self.path):  # removed while held: no other can have it
                self.path.unlink()
        except FileNotFoundError:
            pass
        finally:
            os.close(fd)

    def __enter__(self) -> DirectoryLock:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __del__(self) -> None:
        # dropped unreleased (a run built, never trained): the flock goes, the file stays; its
        # pid is this process's, so this process may take it again
        fd, self._fd = getattr(self, "_fd", None), None
        if fd is not None:
            try:
                os.close(fd)
            except Exception:  # noqa: BLE001  at interpreter exit
                pass


# the directories this process holds (real paths), for the cleaning of temporary files; weak,
# so that a lock dropped unreleased is closed by its __del__
_HELD: weakref.WeakValueDictionary[str, DirectoryLock] = weakref.WeakValueDictionary()


def holds_lock(directory: str | Path) -> bool:
    """Whether this process holds the :class:`DirectoryLock` of ``directory``."""
    return os.path.realpath(directory) in _HELD


def _forget_locks_in_child() -> None:
    """In a forked child: its copies of the parent's locks hold nothing (closing them leaves
    the parent's flock), so that the child never releases or keeps the parent's claim."""
    for lock in list(_HELD.values()):
        fd, lock._fd = lock._fd, None
        if fd is not None:
            os.close(fd)
    _HELD.clear()


os.register_at_fork(after_in_child=_forget_locks_in_child)


def _same_file(fd: int, path: Path) -> bool:
    try:
        now = os.stat(path)
    except FileNotFoundError:
        return False
    held = os.fstat(fd)
    return (held.st_dev, held.st_ino) == (now.st_dev, now.st_ino)


def _pid_in(fd: int) -> int | None:
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return int(text) if text.isdigit() else None

