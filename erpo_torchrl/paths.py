"""The paths a command writes, checked before any work, and the one line that names a file
system fault met later (disk full, a directory removed mid-run).

Torch-free: the command line checks its paths before it imports anything heavy.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from erpo_torchrl.paths import check_writable
    >>> folder = Path(tempfile.mkdtemp())
    >>> (folder / "a_file").write_text("x")
    1
    >>> check_writable(folder / "runs" / "new", "--log-dir", kind="dir")  # made later: fine
    >>> try:
    ...     check_writable(folder / "a_file", "--log-dir", kind="dir")
    ... except ValueError as err:
    ...     print(str(err).removeprefix(f"--log-dir {folder}/"))
    a_file: is a file, not a directory.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["check_writable", "os_error_line"]


def check_writable(path: str | Path, option: str, *, kind: str) -> None:
    """Refuses a path that ``option`` gives and the command could not write: ``kind`` is
    ``"dir"`` (a directory written into, made if missing) or ``"file"`` (a file written,
    its folder made if missing).

    Raises:
        ValueError: one line naming the option, the path and the cause: a file where a directory
            is wanted or the reverse, a missing parent below a file, a read-only or forbidden
            folder.
    """
    if kind not in ("dir", "file"):
        raise ValueError(f"kind must be 'dir' or 'file', got {kind!r}.")
    if kind == "file" and str(path).endswith(("/", os.sep)):  # Path() would drop the slash
        raise ValueError(f"{option} {path}: names a directory (it ends in /); give the file to "
                         "write in it.")
    path = Path(path)
    where = f"{option} {path}"
    if path.exists():
        if kind == "dir" and not path.is_dir():
            raise ValueError(f"{where}: is a file, not a directory.")
        if kind == "file" and path.is_dir():
            raise ValueError(f"{where}: is a directory, not a file.")
    folder = path if kind == "dir" and path.is_dir() else path.parent
    existing = folder
    while not existing.exists() and existing != existing.parent:  # what mkdir starts from
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{where}: cannot be made: {existing} is a file, not a directory.")
    if not os.access(existing, os.W_OK | os.X_OK):
        cause = ("is on a read-only file system" if _read_only(existing)
                 else "is not writable (permission denied)")
        raise ValueError(f"{where}: cannot be written: {existing} {cause}.")


def os_error_line(err: OSError) -> str:
    """``err`` in one line: the path and the cause in words (``"cannot write runs/x: No space
    left on device (errno 28)"``)."""
    path = err.filename if err.filename is not None else "a file"
    cause = err.strerror or type(err).__name__
    return f"cannot write or read {path}: {cause} (errno {err.errno})"


def _read_only(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):  # no statvfs (Windows): the permission is the cause
        return False
