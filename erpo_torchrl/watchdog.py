"""A watchdog over the worker processes of a multi-process collector: a dead worker stops the
run within a second, wherever the run's own thread is waiting.

TorchRL's multi-process collectors notice a dead worker only in some of their waits: the wait
for a batch checks the workers every second, but the acknowledgement of a weight push
(``SharedMemWeightSyncScheme._wait_for_ack``) reads its queue with no timeout, and a worker
that dies there leaves the run blocked forever. :class:`WorkerWatch` bounds every one of them
from outside: a daemon thread of the run's process looks at the worker processes (and the
multiprocessing resource tracker they share) every :data:`POLL_S` seconds; on a death it
records which process died and with what exit code, kills the other workers (a worker left
alive would keep the run's exit waiting for it), and raises :class:`WorkerDied` in the run's
main thread. The exception comes from a signal (``signal.pthread_kill``) whose handler raises
it, so that it interrupts a blocking read too; it is a ``BaseException`` so that TorchRL's
``except Exception`` around its waits does not swallow it. The caller turns it into a one-line
:class:`~erpo_torchrl.builders.WorkerError`.

Nothing changes while the workers live: the thread only reads their state (without reaping the
resource tracker), so a run's batches and tables are those of a run without it.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from torchrl.collectors.distributed import RayCollector

from erpo_torchrl import compat
from erpo_torchrl.distributed import ray_errors, ray_failure

__all__ = ["POLL_S", "STUCK_S", "Death", "WorkerDied", "WorkerWatch", "dead_workers", "exit_code",
           "exit_when_stuck", "kill", "pid_alive", "stop_collector", "watch_collector"]

POLL_S = 0.1  # how often the workers are looked at (a few system calls each time)
_SIGNAL = signal.SIGUSR2  # the signal that carries WorkerDied to the main thread


class WorkerDied(BaseException):
    """Raised in the run's main thread by :class:`WorkerWatch`: a watched process died."""


@dataclass(frozen=True)
class Death:
    """A watched process that died: worker ``index``, or the resource tracker (``index``
    ``None``), with its exit code (``"?"``: reaped by another before it was read)."""

    index: int | None
    code: int | str
    pid: int | None = None
    kind: str = "worker"

    def __str__(self) -> str:
        if self.index is None:
            return f"resource tracker (pid {self.pid}, exit code {self.code})"
        if self.code == "?" and self.kind != "worker":  # not our child: no exit code to read
            return f"{self.kind} {self.index} (" + (
                f"pid {self.pid}, " if self.pid is not None else "") + "gone)"
        return f"{self.kind} {self.index} (exit code {self.code})"

    def while_starting(self) -> str:
        """The death as said of a collector that was starting (TorchRL's own words for a
        worker's)."""
        if self.index is None:
            return f"the multiprocessing {self}, which the workers share, died"
        return f"Worker {self.index} failed to initialize (exit code {self.code})"


def _tracker_pid() -> int | None:
    """The pid of this process's multiprocessing resource tracker, if it started one (the
    private ``resource_tracker._resource_tracker._pid``: the standard library has no public
    accessor)."""
    from multiprocessing import resource_tracker

    return getattr(getattr(resource_tracker, "_resource_tracker", None), "_pid", None)


def _retire_tracker() -> None:
    """Points this process's resource tracker at ``/dev/null`` once it died, and stops one
    relaunched in its place: the run is stopping, and a relaunched tracker, which never saw the
    run's resources, prints a traceback for each one the run's teardown unregisters. (The
    private ``_fd``, ``_pid`` and ``_lock`` of ``resource_tracker._resource_tracker``: the
    standard library has no public way to retire it.)"""
    from multiprocessing import resource_tracker

    tracker = resource_tracker._resource_tracker
    if not tracker._lock.acquire(timeout=1):
        return
    try:
        if tracker._fd is not None and tracker._pid is not None and _exit_of(tracker._pid) is None:
            os.kill(tracker._pid, signal.SIGKILL)  # the relaunched one
        old, tracker._fd = tracker._fd, os.open(os.devnull, os.O_WRONLY)
        if old is not None:
            os.close(old)
    finally:
        tracker._lock.release()


def _exit_of(pid: int) -> int | None | str:
    """The exit code of the child ``pid`` if it has exited (without reaping it: the resource
    tracker's owner reaps it itself), ``None`` if it runs, ``"?"`` if it is gone already."""
    try:
        info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:
        return "?"
    if info is None:
        return None
    return info.si_status if info.si_code == os.CLD_EXITED else -info.si_status


def _children() -> list[Any]:
    """This process's multiprocessing children, those that have exited but are not yet reaped
    too (the private ``multiprocessing.process._children``: ``active_children()`` reaps and
    forgets the dead ones, and the standard library has no other list)."""
    return list(multiprocessing.process._children)


def pid_alive(pid: int) -> bool:
    """Whether the process ``pid`` of this machine runs: a zombie (killed, not yet reaped by its
    parent) is gone; another user's live process runs."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):  # no /proc: kill(pid, 0) is all there is to know
        return True


def exit_code(proc: Any) -> int | None:
    """``proc.exitcode``, or ``None`` for a process object already closed (by a shutdown)."""
    try:
        return proc.exitcode
    except ValueError:
        return None


class WorkerWatch:
    """Watches worker processes while the block runs; a death raises :class:`WorkerDied` in the
    main thread (see the module's docstring).

    Args:
        procs (callable): the worker processes, in worker order, at each look (``None``: the
            multiprocessing children started since the watch began, in the order they
            appeared: the workers of a collector being built).
        closed (callable, optional): whether the collector has begun its shutdown; from then
            on, workers that exit are not deaths.
        grace_s (float): seconds between the first death seen and the interrupt, so that the
            deaths of that moment are all named, and TorchRL's own report of a death while the
            workers start (it names the worker as it found it) comes first where it is due.
        active (bool): ``False``: the watch does nothing (a collector without processes).
        kind (str): what a watched process is called in a death's words (``"worker"``,
            ``"Ray worker"``).

    Examples:
        >>> from erpo_torchrl.watchdog import WorkerWatch
        >>> with WorkerWatch(lambda: []) as watch:
        ...     pass
        >>> watch.deaths
        []
    """

    def __init__(self, procs: Callable[[], Sequence[Any]] | None = None, *,
                 closed: Callable[[], bool] = lambda: False, grace_s: float = 0.2,
                 active: bool = True, kind: str = "worker"):
        self._procs, self._closed, self._grace_s, self._active = procs, closed, grace_s, active
        self._kind = kind
        self._before = set(_children()) if procs is None else set()
        self._seen: list[Any] = []
        self._tracker = _tracker_pid()
        self.deaths: list[Death] = []  # what died, in worker order
        self.ray_actor_ids: list[str | None] = []  # for a Ray collector: see watch_collector
        self._lock = threading.Lock()
        self._armed = self._fired = self._delivered = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="erpo-worker-watch", daemon=True)
        self._main = threading.main_thread().ident
        self._previous = None

    # ---- the run's side ----------------------------------------------------------------------

    def __enter__(self) -> WorkerWatch:
        if not self._active:
            return self
        # a dead resource tracker is the watch's to report: the warning multiprocessing gives
        # when it relaunches one would be a second line
        warnings.filterwarnings("ignore", message="resource_tracker: process died unexpectedly")
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(_SIGNAL, self._handler)
        else:  # a signal can only be handled by the main thread: the run is elsewhere
            self._main = None
        self._armed = True
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if not self._active:
            return
        with self._lock:
            self._armed = False
        self._stop.set()
        self._thread.join(timeout=2 * POLL_S + 1)
        deadline = time.monotonic() + 1.0
        while self._fired and self._main and not self._delivered and time.monotonic() < deadline:
            time.sleep(0.01)  # a signal on its way is handled here, before the handler goes
        if self._previous is not None:
            signal.signal(_SIGNAL, self._previous)

    def _handler(self, signum, frame) -> None:
        self._delivered = True
        if self._armed and self._fired:  # not a SIGUSR2 from elsewhere
            self._armed = False
            raise WorkerDied(", ".join(map(str, self.deaths)))

    # ---- the watchdog thread ---------------------------------------------------------------

    def _loop(self) -> None:
        # new children are looked for often: one that dies at once must be seen before the
        # next start reaps it from multiprocessing's records
        while not self._stop.wait(POLL_S if self._procs is not None else 0.02):
            dead = self._look()
            if not dead:
                continue
            time.sleep(self._grace_s)
            if self._kind == "worker":  # the deaths of that moment, all named
                dead = self._look() or dead
            # (a Ray worker's death takes the others with it within moments, their gloo
            # connection to it aborting them: the first look is the nearest to the one that
            # died; where it already saw both, both are named)
            with self._lock:
                if not self._armed:
                    return
                self.deaths = dead
                self._kill_the_rest()
                if any(death.index is None for death in dead):
                    _retire_tracker()
                self._fired = True
                if self._main is not None:
                    signal.pthread_kill(self._main, _SIGNAL)
            self._exit_if_stuck()
            return

    def _exit_if_stuck(self) -> None:
        """The last resort where the run's thread waits inside native code that no signal
        interrupts (gloo's connection setup of a Ray weight push): after :data:`STUCK_S` with
        the exception undelivered, the process ends with the line of :func:`exit_when_stuck`
        (only where a command set one: a library user's process is never ended)."""
        deadline = time.monotonic() + STUCK_S
        while time.monotonic() < deadline:
            if self._delivered or not self._armed:
                return
            time.sleep(0.05)
        if _STUCK_EXIT is None or self._delivered:
            return
        try:
            line = _STUCK_EXIT(", ".join(map(str, self.deaths)))
        except Exception as err:  # noqa: BLE001  the process ends either way
            line = f"a collector worker died ({', '.join(map(str, self.deaths))}): {err}"
        print(line, file=sys.stderr, flush=True)
        os._exit(1)  # no Python code runs on the stuck thread: nothing else can end it

    def _workers(self) -> list[Any]:
        if self._procs is not None:
            return list(self._procs())
        new = [p for p in _children() if p not in self._before and p not in self._seen]
        self._seen += sorted(new, key=lambda p: p.pid or 0)
        return self._seen

    def started(self) -> list[Any]:
        """The processes started since the watch began, dead ones too, in the order they
        started (for a watch without ``procs``)."""
        return list(self._workers())

    def _look(self) -> list[Death]:
        """What has died: the workers, then the resource tracker."""
        workers = self._workers()
        codes = [exit_code(proc) for proc in workers]
        tracker = _exit_of(self._tracker) if self._tracker is not None else None
        if self._tracker is None:
            self._tracker = _tracker_pid()
        elif tracker is None and _tracker_pid() != self._tracker:
            tracker = "?"  # it died, and the run's thread relaunched it already
        if self._closed():  # read after the codes: a shutdown begun before is no death
            return []
        dead = [Death(i, code, getattr(workers[i], "pid", None), self._kind)
                for i, code in enumerate(codes) if code is not None]
        if tracker is not None:
            dead.append(Death(None, tracker, self._tracker))
        return dead

    def _kill_the_rest(self) -> None:
        kill(self._workers(), wait_s=0)


def kill(procs: Sequence[Any], *, wait_s: float = 5.0) -> None:
    """Kills those of ``procs`` that still run, then waits up to ``wait_s`` for each."""
    for proc in procs:
        try:
            if proc.exitcode is None:
                proc.kill()
        except (ValueError, OSError):  # closed or gone already
            pass
    for proc in procs if wait_s else ():
        try:
            proc.join(timeout=wait_s)
        except (ValueError, AssertionError):  # closed, or not a child of this process
            pass


# seconds a death's exception may take to reach the run's thread before the process is ended
STUCK_S = 3.0
_STUCK_EXIT: Callable[[str], str] | None = None


def exit_when_stuck(line: Callable[[str], str] | None) -> None:
    """Lets a watch end the process where the run's thread cannot be interrupted (see
    :meth:`WorkerWatch._exit_if_stuck`): ``line`` makes the one line printed from what died
    (``"Ray worker 1 (pid 4711, gone)"``); ``None`` (the default) never ends the process.
    Set by the ``erpo`` command, which owns its process."""
    global _STUCK_EXIT
    _STUCK_EXIT = line


class _LocalProcess:
    """A process of this machine that is not this process's child (a Ray worker), seen as a
    ``multiprocessing.Process`` is: ``exitcode`` ``None`` while it runs, ``"?"`` once gone (its
    parent, Ray's raylet, reaps it and keeps the code)."""

    def __init__(self, pid: int | None) -> None:
        self.pid = pid  # None: a worker that did not answer, dead already

    @property
    def exitcode(self) -> int | str | None:
        return None if self.pid is not None and pid_alive(self.pid) else "?"

    def kill(self) -> None:
        try:
            os.kill(self.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def join(self, timeout: float | None = None) -> None:
        """Nothing to wait for: the process is not this one's child."""


def _where(_actor: Any) -> tuple[str, int]:
    # run inside each Ray worker (actor.__ray_call__): its machine and its pid
    import socket

    return socket.gethostname(), os.getpid()


def _ray_worker_processes(collector: Any) -> list[_LocalProcess]:
    """The processes of a Ray collector's workers where all of them run on this machine (a
    local cluster); empty otherwise, or where Ray does not answer within seconds."""
    import socket

    import ray

    actors = getattr(collector, "remote_collectors", None) or []
    procs = []
    for actor in actors:
        try:
            host, pid = ray.get(actor.__ray_call__.remote(_where), timeout=10)
        except ray_errors():  # dead already: the watch reports it at once
            procs.append(_LocalProcess(None))
            continue
        except AttributeError:  # a Ray without __ray_call__: nothing to watch
            return []
        if host != socket.gethostname():  # a worker on another machine: not watched here
            return []
        procs.append(_LocalProcess(pid))
    return procs


def watch_collector(collector: Any) -> WorkerWatch:
    """A :class:`WorkerWatch` over the worker processes of a built multi-process collector, or
    of a Ray collector whose workers run on this machine; one that watches nothing for any
    other collector."""
    if isinstance(collector, RayCollector):
        ray_procs = _ray_worker_processes(collector)
        watch = WorkerWatch(lambda: ray_procs, active=bool(ray_procs),
                            closed=lambda: compat.collector_closed(collector), kind="Ray worker")
    else:
        procs = compat.worker_processes(collector)
        watch = WorkerWatch(lambda: compat.worker_processes(collector), active=bool(procs),
                            closed=lambda: compat.collector_closed(collector))
    # a Ray worker's actor id, by worker: a death is named by it after the collector let go
    watch.ray_actor_ids = [_actor_id(actor) for actor in
                           getattr(collector, "remote_collectors", None) or ()]
    return watch


def _actor_id(actor: Any) -> str | None:
    """The hex id of a Ray actor handle (Ray's private ``_actor_id``: handles have no public
    one)."""
    return getattr(getattr(actor, "_actor_id", None), "hex", lambda: None)()


# what a worker's death surfaces as in the run's thread: TorchRL's RuntimeError, the
# ValueError of a process object it closed, a broken pipe, a WorkerDied, or Ray's errors
def _death_errors() -> tuple[type[BaseException], ...]:
    return (RuntimeError, ValueError, OSError, EOFError, WorkerDied, *ray_errors())


def dead_workers(collector: Any, error: BaseException, watch: WorkerWatch) -> list[str]:
    """What died of ``collector``'s workers, as the run's error names it: what ``watch`` saw
    (``worker i (exit code c)``, ``resource tracker (...)``), or else, where ``error`` is one
    a death raises, the workers found dead: those TorchRL's error names, the processes that
    have exited, or the Ray workers that no longer answer (``Ray worker i (why)``). Empty:
    no worker died."""
    if watch.deaths:
        return [str(death) for death in watch.deaths]
    if not isinstance(error, _death_errors()):
        return []
    if isinstance(collector, RayCollector):
        return _dead_ray_workers(collector, error, getattr(watch, "ray_actor_ids", []))
    # TorchRL names the worker it found dead, then terminates and closes the others
    named = re.findall(r"worker \d+ \(exit code -?\d+\)", str(error))
    return named or [f"worker {i} (exit code {code})" for i, proc in
                     enumerate(compat.worker_processes(collector))
                     if (code := exit_code(proc)) not in (None, 0)]


def _dead_ray_workers(collector: Any, error: BaseException, actor_ids: list) -> list[str]:
    # a death shows first either as Ray's error or as the weight push's closed connection
    # (gloo's RuntimeError); the workers that answer within the timeout are alive (a bounded
    # wait, not a hang)
    try:
        stats = collector.stats("per_worker", timeout=5.0)
    except ray_errors():
        stats = {"workers": 0}
    dead = [f"Ray worker {i}" for i in range(stats["workers"])
            if not any(key.startswith(f"worker_{i}/") for key in stats)]
    if not dead and isinstance(error, ray_errors()):  # Ray named it before the others knew
        named = re.search(r"actor_id: (\w+)", str(error))
        index = actor_ids.index(named.group(1)) if named and named.group(1) in actor_ids else "?"
        dead = [f"Ray worker {index}"]
    why = (ray_failure(error) if isinstance(error, ray_errors())
           else "the table's push to it lost its connection")
    return [*dead[:-1], f"{dead[-1]} ({why})"] if dead else []


def stop_collector(collector: Any) -> None:
    """Stops what is left of a collector one of whose workers died: its other workers (and,
    for Ray, the Ray runtime the run started), each wait bounded."""
    if isinstance(collector, RayCollector):
        try:
            collector.shutdown()
        except ray_errors():  # a dead worker's part of it is gone already
            pass
        return
    kill(compat.worker_processes(collector), wait_s=2)
    try:
        collector.shutdown(timeout=2)
    except Exception:  # noqa: BLE001  (the run stops with the worker's death either way)
        pass
