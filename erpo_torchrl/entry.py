"""The ``erpo`` command's entry point: SIGINT and SIGTERM are handled from its first line.

Until a run installs its own handling (a signal then stops it at the end of its batch, see
:class:`~erpo_torchrl.trainers.checkpoint.StopOnSignals`), either signal ends the command with
one line and exit status ``128 + signal``, never a traceback. A signal that arrives while a
module is being imported is delivered again 50 ms later: an exception raised inside torch's
import leaves its modules half-initialised, and the errors that follow are not the signal's.

This module imports only the standard library, so the handler is in place before any of the
project's modules (or torch) is imported.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from types import FrameType

__all__ = ["Interrupted", "main"]

# re-delivery delay of a signal that came during an import
_RETRY_S = 0.05


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM received: ``signum`` says which. A ``KeyboardInterrupt``, so every
    handler of Ctrl-C in the commands treats both alike."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum: int, frame: FrameType | None) -> None:
    if _importing(frame):
        retry = threading.Timer(_RETRY_S, os.kill, (os.getpid(), signum))
        retry.daemon = True
        retry.start()
        return
    raise Interrupted(signum)


def _importing(frame: FrameType | None) -> bool:
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def main(argv: list[str] | None = None) -> int:
    """``erpo``: the signals handled, then :func:`erpo_torchrl.cli.main`; the exit status."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _interrupt)
    try:
        from erpo_torchrl.cli import main as command_line

        return command_line(argv)
    except KeyboardInterrupt as err:  # before the command's own handling began
        signum = getattr(err, "signum", signal.SIGINT)
        print(f"erpo: interrupted ({signal.Signals(signum).name}) before any work; nothing was "
              "written.", file=sys.stderr)
        return 128 + signum
    finally:  # a signal while the interpreter shuts down ends it as the OS does, silently
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, signal.SIG_DFL)


if __name__ == "__main__":
    sys.exit(main())
