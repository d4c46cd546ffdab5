"""The Ray runtime of a run: what ERPO's collection on Ray workers and the benchmark's Ray
tasks share.

Ray is an optional extra (``pip install "erpo-torchrl[ray]"``): nothing here imports it before a
function needs it, and then :func:`require_ray` says how to install it. Ray is held through
TorchRL's own lease on it (:func:`~erpo_torchrl.compat.ray_runtime_lease`, the one its
``RayCollector`` takes): a runtime already initialised in this process is used and left running;
otherwise one is started (or connected to, with an address) and shut down when the last holder
lets go, so a run that started Ray always ends it.

Examples:
    >>> from erpo_torchrl.distributed import ray_init_config
    >>> ray_init_config(num_cpus=2)["num_cpus"], ray_init_config("auto")["address"]
    (2, 'auto')
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from erpo_torchrl import compat

__all__ = ["RAY_EXTRA", "check_ray_address", "check_ray_cpus", "ray_errors", "ray_failure",
           "ray_init_config", "ray_lease", "ray_session", "require_ray", "setup_ray_worker"]

RAY_EXTRA = 'pip install "erpo-torchrl[ray]"'
# what each Ray worker of a run calls first (Ray imports it by this path)
WORKER_SETUP_HOOK = "erpo_torchrl.distributed.setup_ray_worker"


def setup_ray_worker() -> None:
    """What every Ray worker process of a run runs first (Ray's
    ``worker_process_setup_hook``): :func:`erpo_torchrl.compat.apply_patches`, as the run's
    own process does, and the levels' registration in gymnasium (a worker makes its envs by
    their ids)."""
    from erpo_torchrl.envs import register_levels

    compat.apply_patches()
    register_levels()


def require_ray(what: str = "this") -> Any:
    """The ``ray`` module.

    Raises:
        ImportError: Ray is not installed, saying how to install the extra.
    """
    try:
        import ray
    except ImportError as err:
        raise ImportError(f"{what} needs Ray, an optional extra of erpo-torchrl: {RAY_EXTRA}"
                          ) from err
    return ray


def ray_init_config(address: str | None = None, *, num_cpus: int | None = None) -> dict:
    """The arguments of ``ray.init``: connect to the cluster at ``address`` (``"auto"``, or
    ``HOST:PORT`` of ``ray start --head``), or start a local one of ``num_cpus`` logical CPUs
    (default: this machine's cores). Both without the dashboard and with warnings only: the
    workers' logs stay in Ray's session directory. Every worker process of the job starts with
    :func:`setup_ray_worker` (Ray's ``worker_process_setup_hook``): the patches the run's own
    process applies, and the levels' registration.

    Raises:
        ValueError: an empty or non-string ``address``, a ``num_cpus`` that is not a positive
            integer, or ``num_cpus`` with an ``address`` (a cluster has its own CPUs).
    """
    if address is not None and (not isinstance(address, str) or not address.strip()):
        raise ValueError(f"the Ray address must be 'auto' or HOST:PORT, got {address!r}.")
    if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int)
                                 or num_cpus < 1):
        raise ValueError(f"num_cpus must be a positive integer, got {num_cpus!r}.")
    quiet = {"logging_level": logging.WARNING, "log_to_driver": False,
             "runtime_env": {"worker_process_setup_hook": WORKER_SETUP_HOOK}}
    if address is not None:
        if num_cpus is not None:
            raise ValueError(f"num_cpus={num_cpus} sets the CPUs of a local Ray cluster; the "
                             f"cluster at {address} has its own.")
        return {"address": address, **quiet}
    return {"num_cpus": num_cpus or os.cpu_count() or 1, "include_dashboard": False, **quiet}


def ray_lease(address: str | None = None, *, num_cpus: int | None = None, what: str = "this"
              ) -> Any:
    """A hold on Ray (:func:`~erpo_torchrl.compat.ray_runtime_lease`) with
    :func:`ray_init_config`'s settings; ``release()`` it when done."""
    require_ray(what)
    config = ray_init_config(address, num_cpus=num_cpus)
    if address is not None and address != "auto":
        check_ray_address(address)
    # Ray 2.5x notes at every start that its token authentication is on: a line on stderr
    # before each run's own output (and its one line of a worker's death)
    logging.getLogger(_RAY_AUTH_LOGGER).setLevel(logging.ERROR)
    return compat.ray_runtime_lease(config)


_RAY_AUTH_LOGGER = "ray._private.authentication.authentication_token_setup"


# seconds to wait for the head node of a Ray cluster to accept a connection: ray.init itself
# retries an address where nothing listens for a minute and a half
RAY_CONNECT_TIMEOUT_S = 5.0


def check_ray_address(address: str, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Checks that something accepts connections at ``address`` (``HOST:PORT``, the head
    node's GCS), within ``timeout_s`` seconds.

    Raises:
        ValueError: no ``:PORT``, or nothing answers there, in one line.
    """
    host, _, port = address.rpartition(":")
    host = host.removeprefix("ray://").strip("[]")
    if not host or not port.isdigit():
        raise ValueError(f"the Ray address must be 'auto' or HOST:PORT, got {address!r}.")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise ValueError(f"no Ray cluster answers at {address} ({err.strerror or err}): start "
                         "one there (ray start --head) or give its address.") from None


@contextmanager
def ray_session(address: str | None = None, *, num_cpus: int | None = None,
                what: str = "this") -> Iterator[Any]:
    """Ray for the block (:func:`ray_lease`), yielding the ``ray`` module."""
    lease = ray_lease(address, num_cpus=num_cpus, what=what)
    try:
        yield require_ray(what)
    finally:
        lease.release()


def check_ray_cpus(needed: int, what: str) -> None:
    """Checks that the Ray cluster has ``needed`` CPUs: Ray would wait forever to place what
    asks for more.

    Raises:
        ValueError: the cluster has fewer, naming both numbers.
    """
    ray = require_ray(what)
    have = ray.cluster_resources().get("CPU", 0)
    if have < needed:
        raise ValueError(f"{what} needs {needed} CPUs of the Ray cluster, which has {have:g}: "
                         "use fewer workers, or a cluster with more CPUs.")


def ray_errors() -> tuple[type[BaseException], ...]:
    """The class of Ray's errors (a dead actor or worker, a failed task), to catch; none where
    Ray is not installed."""
    try:
        from ray.exceptions import RayError
    except ImportError:
        return ()
    return (RayError,)


def ray_failure(error: BaseException) -> str:
    """What a Ray error says of the failure, in one line: the dead actor's process id and why
    it died, where the error says.

    Examples:
        >>> from erpo_torchrl.distributed import ray_failure
        >>> ray_failure(RuntimeError("The actor died.\\n  pid: 7\\nThe actor is dead because "
        ...                          "it was killed by `ray.kill`. Some common causes: ..."))
        'pid 7: The actor is dead because it was killed by `ray.kill`.'
    """
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    cause = next((line for line in lines if line.startswith("The actor is dead because")), None)
    cause = (cause or (lines[0] if lines else type(error).__name__)).split(" Some common")[0]
    pid = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("pid:")), None)
    return f"pid {pid}: {cause}" if pid else cause
