"""The private TorchRL and tensordict names the project relies on, each wrapped once here.

TorchRL has no public API yet for a few things the project needs: a TensorDict built without
checking its entries, a collector rollout that fills the collector's own batch buffer, an env
that skips EnvBase's generic step paths, a few pieces of trainer and replay-buffer state. Every
one of them goes through a function of this module, whose comment names the public API it waits
for. The names are checked when this module is imported or, for those that only exist on an
instance, on first use: a TorchRL or tensordict release without one fails at once, with a
message naming the name and the installed version, instead of deep inside a run.

Importing this module changes nothing in TorchRL or tensordict. The two changes the project
makes to them (:func:`apply_patches`) are made only by an explicit call, which the entry points
(``erpo``, the Hydra trainers, the sweep and benchmark workers) make; a Python user's own script
runs the libraries' own code unless it calls it too.

This module imports torch, tensordict and torchrl only: every other module may use it.
"""

from __future__ import annotations

import importlib
import logging
from datetime import timedelta
from typing import Any, Callable

import tensordict
import torch
import torchrl
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector, Collector
from torchrl.envs import EnvBase

__all__ = [
    "CompatError",
    "acting_policy",
    "apply_patches",
    "setup_worker_process",
    "batch_buffer",
    "carrier",
    "collector_closed",
    "mark_last_step_truncated",
    "overrides_step_and_maybe_reset",
    "overrides_step_proc_data",
    "ray_runtime_lease",
    "rollout_is_plain",
    "set_carrier",
    "set_writer_cursor",
    "stop_reason",
    "takes_generic_step",
    "unchecked_tensordict",
    "weight_sync_schemes",
    "worker_processes",
]


class CompatError(ImportError):
    """A private TorchRL or tensordict name the project uses is missing from the installed
    release."""


def _versions() -> str:
    return f"torchrl {torchrl.__version__}, tensordict {tensordict.__version__}"


def _missing(owner: str, name: str, why: str = "") -> CompatError:
    return CompatError(
        f"erpo_torchrl uses the private {owner}.{name}{why}, which the installed release "
        f"({_versions()}) does not have: install a torchrl and tensordict within the range "
        "erpo_torchrl requires."
    )


def _require(owner: type, name: str) -> None:
    if not hasattr(owner, name):
        raise _missing(owner.__qualname__, name)


def _instance_attr(obj: Any, owner: str, name: str) -> Any:
    try:
        return getattr(obj, name)
    except AttributeError:
        raise _missing(owner, name) from None


# ---- tensordict ----------------------------------------------------------------------------

_require(TensorDict, "_new_unsafe")

def unchecked_tensordict(
    source: dict[str, torch.Tensor], batch_size: torch.Size, device: torch.device | None = None
) -> TensorDict:
    """A TensorDict of ``source``, without the checks of each entry's shape and device.

    TorchRL's own envs build their step outputs this way. The caller guarantees that every
    entry has the leading ``batch_size`` and lives on ``device`` (``None``: no device).

    Waits for: a public unchecked constructor of ``TensorDict`` (tensordict 0.14 has only the
    private ``TensorDict._new_unsafe``; the public constructor checks every entry).
    """
    return TensorDict._new_unsafe(source, batch_size=batch_size, device=device)


# ---- EnvBase -------------------------------------------------------------------------------


def _override_of(owner: type, name: str) -> Callable[[Callable], Callable]:
    """A decorator for a method that overrides ``owner``'s private ``name``; it checks, when
    the overriding class is defined, that ``owner`` still has that method."""
    if not callable(getattr(owner, name, None)):
        raise _missing(owner.__qualname__, name)

    def override(method: Callable) -> Callable:
        if method.__name__ != name:
            raise TypeError(f"{method.__qualname__} does not override {owner.__qualname__}.{name}.")
        return method

    return override


# EnvBase.step passes _step's output through _step_proc_data, which reshapes the reward and
# fills missing done keys. Waits for: an EnvBase option to skip that pass for an env whose
# _step returns spec-shaped, complete data (torchrl 0.14 has none).
overrides_step_proc_data = _override_of(EnvBase, "_step_proc_data")

# EnvBase.step_and_maybe_reset (public, what collectors call) runs the private
# _step_and_maybe_reset, the per-env hook a batched env overrides to restart its finished
# copies itself. Waits for: a public hook for that (torchrl 0.14 has none).
overrides_step_and_maybe_reset = _override_of(EnvBase, "_step_and_maybe_reset")

_require(EnvBase, "_post_step_mdp_hooks")
# The instance flag of TorchRL's wrappers around natively auto-resetting simulators; it is
# absent by default, so what is checked is that EnvBase's generic path still reads it.
_NATIVE_AUTORESET = "_torchrl_native_autoreset"
if _NATIVE_AUTORESET not in EnvBase._step_and_maybe_reset.__code__.co_consts:
    raise _missing("EnvBase", _NATIVE_AUTORESET, " (read by EnvBase._step_and_maybe_reset)")


def takes_generic_step(env: EnvBase) -> bool:
    """Whether ``env``'s steps must take EnvBase's generic ``step_and_maybe_reset``: a
    post-step-MDP hook is set, or the env auto-resets natively.

    Waits for: public ``EnvBase`` properties for both (torchrl 0.14 keeps them in the private
    ``_post_step_mdp_hooks`` and ``_torchrl_native_autoreset``).
    """
    return env._post_step_mdp_hooks is not None or env.__dict__.get(_NATIVE_AUTORESET, False)


# ---- Collector -----------------------------------------------------------------------------
# A subclass of Collector that computes a batch its own way (TabularCollector) reads and
# writes the state that Collector.rollout keeps between batches. Waits for: a public Collector
# API for a custom rollout (torchrl 0.14 has none).

for _name in ("_wrapped_policy", "_should_use_random_frames", "_maybe_set_truncated"):
    _require(Collector, _name)


def acting_policy(collector: Collector) -> Any:
    """The policy ``collector`` calls: its ``policy``, or the wrapper or compiled version it
    made of it (Collector's private ``_wrapped_policy``)."""
    return collector._wrapped_policy


def rollout_is_plain(collector: Collector) -> bool:
    """Whether ``Collector.rollout`` would write this batch into the collector's batch buffer
    with no random frames (its private ``_use_buffers`` and ``_should_use_random_frames``)."""
    use_buffers = _instance_attr(collector, "Collector", "_use_buffers")
    return bool(use_buffers) and not collector._should_use_random_frames()


def carrier(collector: Collector) -> TensorDictBase:
    """The root of the next step, which ``Collector.rollout`` carries from one batch to the
    next (its private ``_carrier``)."""
    return _instance_attr(collector, "Collector", "_carrier")


def set_carrier(collector: Collector, root: TensorDictBase) -> None:
    """Sets the root that the next batch of ``collector`` starts from."""
    _instance_attr(collector, "Collector", "_carrier")  # the name must still be Collector's
    collector._carrier = root


def collector_position(collector: Collector) -> dict[str, int]:
    """Frames collected and batches yielded by ``collector`` (its private ``_frames`` and
    ``_iter``, which its ``state_dict`` reports but only a full ``load_state_dict`` sets)."""
    return {"frames": int(_instance_attr(collector, "Collector", "_frames")),
            "iter": int(_instance_attr(collector, "Collector", "_iter"))}


def set_collector_position(collector: Collector, position: dict[str, int]) -> None:
    """Sets what :func:`collector_position` reads."""
    collector_position(collector)  # the names must still be Collector's
    collector._frames, collector._iter = int(position["frames"]), int(position["iter"])


def batch_buffer(collector: Collector) -> TensorDictBase:
    """The TensorDict that ``Collector.rollout`` fills in place and yields for each batch
    (its private ``_final_rollout``)."""
    return _instance_attr(collector, "Collector", "_final_rollout")


def mark_last_step_truncated(collector: Collector, batch: TensorDictBase) -> TensorDictBase:
    """``batch`` with its last step truncated where ``collector`` was built with
    ``set_truncated=True``, as ``Collector.rollout`` returns it (its private
    ``_maybe_set_truncated``)."""
    return collector._maybe_set_truncated(batch)


# ---- weight sync, trainer, replay buffer ---------------------------------------------------

_require(BaseCollector, "_weight_sync_schemes")


def weight_sync_schemes(collector: BaseCollector) -> dict | None:
    """The weight sync schemes ``collector`` was built with, or ``None``.

    Waits for: a public ``BaseCollector`` property (torchrl 0.14 keeps them in the private
    ``_weight_sync_schemes``, which its own ``UpdateWeights`` reads too).
    """
    return getattr(collector, "_weight_sync_schemes", None)


# ---- the worker processes of a multi-process collector ---------------------------------------
# erpo_torchrl.watchdog watches them, since TorchRL's own waits on them are not all bounded
# (SharedMemWeightSyncScheme._wait_for_ack reads its queue with no timeout). Waits for: a
# public list of a collector's worker processes and a public "shutting down" state, or a
# timeout on every wait of the weight push (torchrl 0.14 has neither).


def worker_processes(collector: BaseCollector) -> list:
    """The worker processes of a multi-process collector, in worker order (its ``procs``,
    which TorchRL sets but does not document); empty for any other collector."""
    return list(getattr(collector, "procs", None) or [])


def collector_closed(collector: BaseCollector) -> bool:
    """Whether ``collector`` has begun its shutdown (its ``closed`` flag, which a multi-process
    collector sets before it tells its workers to stop: a worker exiting after that is no
    death)."""
    return bool(getattr(collector, "closed", False))


def ray_runtime_lease(ray_init_config: dict[str, Any]) -> Any:
    """A hold on the Ray runtime of this process, the one TorchRL's ``RayCollector`` takes:
    ``ray.init(**ray_init_config)`` unless Ray is initialised already; its ``release()`` by the
    last holder shuts down a runtime that a lease started (one that was running is left).

    Waits for: a public TorchRL API for it (torchrl 0.14 keeps it in the private
    ``torchrl._comm.ray_runtime._RayRuntimeLease``). Checked on use: Ray is optional.
    """
    try:
        from torchrl._comm.ray_runtime import _RayRuntimeLease
    except ImportError:
        raise _missing("torchrl._comm.ray_runtime", "_RayRuntimeLease") from None
    return _RayRuntimeLease.acquire(ray_init_config)


def stop_reason(trainer: Any) -> str | None:
    """The reason given to ``trainer.request_stop``, or ``None`` if none was requested.

    Waits for: a public ``Trainer`` property (torchrl 0.14 keeps it in the private
    ``_stop_reason``).
    """
    return _instance_attr(trainer, "Trainer", "_stop_reason")


_CURSOR = "_cursor"


def set_writer_cursor(writer: Any, cursor: int) -> None:
    """Moves a replay-buffer writer's cursor (where its next write goes) to ``cursor``, after
    its storage was written directly.

    Goes through the writer's public ``state_dict`` / ``load_state_dict``, whose ``"_cursor"``
    entry is private. Waits for: a public cursor setter, or a ``ReplayBuffer.extend`` that
    writes a contiguous run as one slice (torchrl 0.14 writes through an index tensor).
    """
    state = writer.state_dict()
    if _CURSOR not in state:
        raise _missing(type(writer).__qualname__, f"state_dict()[{_CURSOR!r}]")
    writer.load_state_dict({**state, _CURSOR: cursor})


# ---- patches, applied only by apply_patches() ------------------------------------------------

_log = logging.getLogger("erpo")
_applied: dict[str, str] = {}


def _from_any_tensors_first() -> str:
    """Makes ``TensorDict.from_any`` return a tensor before it looks for pandas.

    Every TensorDictModule passes each of its outputs through ``from_any``. tensordict 0.14's
    asks ``importlib.util.find_spec("pandas")`` for an object of none of the kinds it converts
    (a plain tensor among them): a search of ``sys.path`` on every output while pandas is not
    imported (25 us here; a PPO minibatch step writes a dozen outputs). A tensor comes back as
    it is either way. tensordict 0.15 moved ``from_any`` to a mixin and checks tensors first,
    so there nothing is changed.
    """
    original = TensorDictBase.__dict__.get("from_any")
    if not isinstance(original, classmethod):
        return (f"not applied: tensordict {tensordict.__version__} defines from_any elsewhere "
                "(0.15 returns tensors first itself); its own code runs")
    function = original.__func__

    def from_any(cls, obj, **kwargs):
        if isinstance(obj, torch.Tensor):
            return obj
        return function(cls, obj, **kwargs)

    from_any.__doc__ = function.__doc__
    from_any.__wrapped__ = function
    TensorDictBase.from_any = classmethod(from_any)
    return "applied: from_any returns a tensor before its pandas lookup"


# TorchRL's Ray weight sync gives every Ray worker 60 s (the module constant _DIST_TIMEOUT) to
# join its torch.distributed store, and the workers import torch and TorchRL first: on a loaded
# machine or a busy cluster they miss it, and the run fails with DistStoreError. Waits for: a
# timeout option of RayWeightSyncScheme (torchrl 0.14 and 0.15 have none).
RAY_WEIGHT_SYNC_TIMEOUT = timedelta(minutes=3)
_RAY_SYNC_MODULE = "torchrl.weight_update._ray"


def widen_ray_weight_sync_timeout() -> str:
    """Gives Ray workers :data:`RAY_WEIGHT_SYNC_TIMEOUT` to join TorchRL's weight-sync store.

    Called by :func:`apply_patches` in the run's process, and in every Ray worker by the
    runtime's ``worker_process_setup_hook`` (:func:`erpo_torchrl.distributed.ray_init_config`).
    """
    try:
        module = importlib.import_module(_RAY_SYNC_MODULE)  # imports no Ray itself
    except ImportError:
        return f"not applied: torchrl {torchrl.__version__} has no {_RAY_SYNC_MODULE}"
    if not isinstance(getattr(module, "_DIST_TIMEOUT", None), timedelta):
        return (f"not applied: {_RAY_SYNC_MODULE} of torchrl {torchrl.__version__} has no "
                "_DIST_TIMEOUT; TorchRL's own timeout holds")
    module._DIST_TIMEOUT = RAY_WEIGHT_SYNC_TIMEOUT
    return f"applied: {RAY_WEIGHT_SYNC_TIMEOUT.total_seconds():.0f} s for Ray workers to join"


_PATCHES = {"from_any": _from_any_tensors_first, "ray_weight_sync_timeout":
            widen_ray_weight_sync_timeout}


def apply_patches() -> dict[str, str]:
    """Applies the project's two changes to the installed TorchRL and tensordict, once.

    Each is checked against the installed release first; where the internals it relies on have
    moved, it is skipped (the library's own code runs) and the note says so, logged at INFO on
    the ``"erpo"`` logger. Calling it again changes nothing.

    Returns:
        A note per patch (``"from_any"``, ``"ray_weight_sync_timeout"``): applied, or why not.

    Examples:
        >>> from erpo_torchrl import compat
        >>> sorted(compat.apply_patches())
        ['from_any', 'ray_weight_sync_timeout']
    """
    for name, patch in _PATCHES.items():
        if name not in _applied:
            _applied[name] = patch()
            _log.info("erpo_torchrl patch %s: %s", name, _applied[name])
    return dict(_applied)


def setup_worker_process() -> None:
    """What every worker process of a sweep or a benchmark runs first: one torch thread (the
    cells' tensors are small; two processes share the cores), :func:`apply_patches`, and the
    levels' registration in gymnasium (a spawned process starts with none; its work may make
    a level by its id)."""
    from erpo_torchrl.envs import register_levels

    torch.set_num_threads(1)
    apply_patches()
    register_levels()
