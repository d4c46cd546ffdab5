"""The builders every algorithm of the project shares: envs, base policies and collectors (the
run directory and the loggers are in :mod:`erpo_torchrl.run_logs`).

ERPO's run (:mod:`erpo_torchrl.run`), the baselines (:mod:`erpo_torchrl.baselines`) and the Hydra
nodes (:mod:`erpo_torchrl.hydra_configs`) all make their TorchRL objects here, so that every entry
point builds the same env and the same collector from the same settings.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import gymnasium as gym
import torch
from torchrl.collectors import (
    AsyncCollector,
    BaseCollector,
    Collector,
    MultiAsyncCollector,
    MultiSyncCollector,
)
from torchrl.collectors.distributed import RayCollector
from torchrl.envs import EnvBase, GymEnv, SerialEnv

from erpo_torchrl import compat
from erpo_torchrl.collectors import TabularCollector
from erpo_torchrl.distributed import check_ray_cpus, ray_errors, ray_failure, ray_lease
from erpo_torchrl.envs import (
    base_policy,
    get_level,
    level_ids,
    register_gym_env,
    register_gym_variant,
    register_layout,
    variant_source,
)
from erpo_torchrl.envs.registry import LevelSpec
from erpo_torchrl.envs.tabular_env import make_tabular_env
from erpo_torchrl.tabular import load_table
from erpo_torchrl.watchdog import WorkerDied, WorkerWatch, exit_code, kill

__all__ = [
    "BACKENDS",
    "EnvMaker",
    "make_base_policy",
    "make_collector",
    "make_env_for",
    "make_erpo_collector",
    "make_logger",
    "make_ray_collector",
    "resolve_level",
]

BACKENDS = ("tabular", "gym")


def resolve_level(env_id: str) -> LevelSpec | None:
    """The level ``env_id`` names (a family's, or a user's env with a model), ``None`` for a
    gymnasium id that is not a level; resolved once, then passed to what needs it."""
    return get_level(env_id) if env_id in level_ids() else None


def _family_level_id(family: str) -> str:
    """A numbered level of ``family`` (to register a layout of the family against)."""
    levels = (get_level(i) for i in level_ids())
    return next(level.env_id for level in levels if level.family == family and level.level >= 0)


def make_env_for(
    env_id: str, *, backend: str = "tabular", num_envs: int = 1, categorical_encoding: bool = False
) -> EnvBase:
    """A TorchRL env of ``num_envs`` copies of a registered level, on either backend.

    Both give the same specs: one-hot observations and actions, as ``GymEnv`` does for
    ``Discrete`` spaces, or scalar indices with ``categorical_encoding=True`` (``GymEnv``'s
    ``categorical_action_encoding=True``), so policies and objectives run on either unchanged.
    With ``backend="gym"`` any gymnasium id works, registered level or not.
    """
    if backend == "tabular":
        return make_tabular_env(env_id, num_envs=num_envs, categorical_encoding=categorical_encoding)
    if backend == "gym":
        make_one = partial(GymEnv, env_id, categorical_action_encoding=categorical_encoding)
        return make_one() if num_envs == 1 else SerialEnv(num_envs, make_one)
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")


@dataclass(frozen=True)
class EnvMaker:
    """Makes the TorchRL env of a level (or of any gymnasium id) when called; picklable.

    It is what TorchRL collectors call ``create_env_fn``: collector workers in other processes
    call it there. A level registered from a user's layout file (``register_layout``) is
    registered again where it is missing (a spawned worker), from ``layout`` and ``base_id``.

    Args:
        env_id (str): a registered level (``erpo/<Family>-L<k>-v0``) or any gymnasium id
            (``backend="gym"`` only: the tabular backend needs the level's model).

    Keyword Args:
        backend ("tabular" or "gym"): the batched env over the exact model, or ``GymEnv``.
            Default: ``"tabular"``.
        num_envs (int): env copies stepped together. Default: 1.
        layout (str, optional): the layout file ``env_id`` was registered from, if any.
        base_id (str, optional): the level ``layout`` was registered against.
        base_layout (str, optional): the layout file of ``layout``'s base level, when the user
            gave one (``register_layout(..., base_layout=...)``).
        family_id (str, optional): a level of the family, to register ``base_layout`` against.
        gym_source (tuple, optional): for a user's gymnasium env registered with
            :func:`~erpo_torchrl.envs.register_gym_env`, ``(gymnasium id, kwargs items,
            max_steps, gamma)``, to register it again where it is missing; ``gamma`` is
            ``None`` for an env with no model (:func:`~erpo_torchrl.envs.register_gym_variant`).
        categorical_encoding (bool): states and actions as scalar indices rather than one-hot
            vectors. Default: ``True``: ERPO reads indices, and a one-hot step costs more.

    Examples:
        >>> from erpo_torchrl.builders import EnvMaker
        >>> make_env = EnvMaker.for_level("erpo/FrozenLake-L1-v0", num_envs=4)
        >>> make_env().batch_size, make_env.family, make_env.has_model
        (torch.Size([4]), 'FrozenLake', True)
    """

    env_id: str
    backend: str = "tabular"
    num_envs: int = 1
    layout: str | None = None
    base_id: str | None = None
    categorical_encoding: bool = True
    gym_source: tuple | None = None
    base_layout: str | None = None
    family_id: str | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}.")
        n = self.num_envs
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"num_envs must be a positive integer, got {n!r}.")
        if self.backend == "tabular" and self.spec is None:
            raise ValueError(
                f"{self.env_id!r} is not a level of an ERPO family, so it has no tabular model: "
                "use backend='gym' (GymEnv over the gymnasium env)."
            )

    @classmethod
    def for_env(cls, env_id: str, *, backend: str = "tabular", num_envs: int = 1,
                level: LevelSpec | None = None) -> EnvMaker:
        """The maker of a registered level's env (:meth:`for_level`), else of a gymnasium id
        on ``GymEnv``, remembering how it was registered if it is one of
        :func:`~erpo_torchrl.envs.register_gym_variant`; ``level`` is ``env_id``'s level where
        the caller has resolved it already (:func:`resolve_level`)."""
        level = level if level is not None else resolve_level(env_id)
        if level is not None:
            return cls.from_spec(level, backend=backend, num_envs=num_envs)
        source = variant_source(env_id)
        return cls(env_id, backend=backend, num_envs=num_envs,
                   gym_source=None if source is None else (*source, None))

    @classmethod
    def for_level(cls, env_id: str, *, backend: str = "tabular", num_envs: int = 1) -> EnvMaker:
        """The maker of a registered level's env, remembering its layout file if it has one.

        Raises:
            KeyError: if ``env_id`` is not a registered level, listing the known ids.
        """
        return cls.from_spec(get_level(env_id), backend=backend, num_envs=num_envs)

    @classmethod
    def from_spec(cls, spec: LevelSpec, *, backend: str = "tabular", num_envs: int = 1) -> EnvMaker:
        """The maker of the env of the level ``spec`` (:meth:`for_level`)."""
        env_id = spec.env_id
        layout = spec.kwargs.get("layout") if spec.level == -1 else None
        base = get_level(spec.base_id) if layout is not None else None
        # a user's old map as the base level: itself a layout level, registered again with it
        base_layout = base.kwargs.get("layout") if base is not None and base.level == -1 else None
        return cls(
            env_id,
            backend=backend,
            num_envs=num_envs,
            layout=layout,
            base_id=spec.base_id if layout is not None and base_layout is None else None,
            base_layout=base_layout,
            family_id=_family_level_id(spec.family) if base_layout is not None else None,
            gym_source=(*spec.source, spec.max_steps, spec.gamma) if spec.source else None,
        )

    def _ensure_registered(self) -> None:
        """Registers the layout level or the user's gymnasium env ``env_id`` where this process
        lacks it (a spawned worker)."""
        if self.env_id in level_ids():
            return
        if self.gym_source is not None:
            gym_id, kwargs, max_steps, gamma = self.gym_source
            if gamma is None:  # an env with no model, under an id of register_gym_variant
                if self.env_id not in gym.registry:
                    register_gym_variant(gym_id, kwargs=dict(kwargs), max_steps=max_steps)
            else:
                # checked where it was first registered: a worker registers it as it was
                register_gym_env(gym_id, kwargs=dict(kwargs), max_steps=max_steps, gamma=gamma,
                                 check_model=False)
            return
        if self.layout is None:
            return
        if self.base_layout is not None:
            register_layout(self.family_id, self.layout, base_layout=self.base_layout)
        else:
            register_layout(self.base_id, self.layout)
        if self.env_id not in level_ids():
            raise ValueError(
                f"the layout file {self.layout!r} changed since {self.env_id!r} was registered "
                "from it."
            )

    @property
    def spec(self) -> LevelSpec | None:
        """The level's spec, ``None`` for a gymnasium id that is not a level of a family."""
        self._ensure_registered()
        return resolve_level(self.env_id)

    @property
    def family(self) -> str | None:
        """The level's family, ``None`` for a gymnasium id outside the families."""
        spec = self.spec
        return spec.family if spec is not None else None

    @property
    def has_model(self) -> bool:
        """Whether the level has an exact tabular model (every registered level has one)."""
        return self.spec is not None

    def __call__(self) -> EnvBase:
        self._ensure_registered()
        return make_env_for(
            self.env_id,
            backend=self.backend,
            num_envs=self.num_envs,
            categorical_encoding=self.categorical_encoding,
        )


def make_base_policy(
    source: str | Path | torch.Tensor, *, env_id: str, n_states: int, n_actions: int
) -> torch.Tensor:
    """The base policy ``pi_star`` of a run, as an ``[n_states, n_actions]`` table.

    Args:
        source: ``"base"`` (the optimal policy of the level's family on its level 0, by value
            iteration: registered levels only), ``"uniform"``, a table, or the path of a file
            holding one (saved with ``torch.save``, loaded with ``weights_only=True``; or a
            ``.npy`` file).

    Keyword Args:
        env_id (str): the level (or gymnasium id) the policy is for, named in errors.
        n_states (int): number of states of the env.
        n_actions (int): number of actions of the env.

    Raises:
        ValueError: a ``"base"`` policy for an env outside the families, a table of another
            shape, or an unknown file; the message says what is allowed.

    Examples:
        >>> from erpo_torchrl.builders import make_base_policy
        >>> make_base_policy("uniform", env_id="FrozenLake-v1", n_states=16, n_actions=4)[0]
        tensor([0.2500, 0.2500, 0.2500, 0.2500])
    """
    if isinstance(source, torch.Tensor):
        table = source
    elif source == "uniform":
        return torch.full((n_states, n_actions), 1.0 / n_actions)
    elif source == "base":
        spec = resolve_level(env_id)
        if spec is None:
            raise ValueError(
                f"{env_id!r} is not a level of an ERPO family, so it has no base policy: give one "
                "as a file (a [n_states, n_actions] table saved with torch.save, or .npy) or "
                "'uniform'."
            )
        table = base_policy(env_id)
        if table.shape != (n_states, n_actions):
            raise ValueError(
                f"{env_id} has {n_states} states and {n_actions} actions, its base level "
                f"{spec.base_id} has {table.shape[0]} and {table.shape[1]}: a layout must have the "
                "size of its base level (the family's level 0, or the --base-layout given)."
            )
        return table
    else:
        if not Path(source).is_file():
            raise ValueError(
                f"base policy must be 'base', 'uniform' or an existing file, got {str(source)!r}."
            )
        return load_table(source, n_states=n_states, n_actions=n_actions)
    table = table.float()
    if table.shape != (n_states, n_actions):
        raise ValueError(
            f"the base policy must have shape [{n_states}, {n_actions}] (the states and actions "
            f"of {env_id}), got {list(table.shape)}."
        )
    return table


def make_collector(
    env: EnvBase, policy, frames_per_batch: int, *, cls: type[Collector] = TabularCollector,
    **kwargs
) -> Collector:
    """A TorchRL ``Collector`` subclass ``cls`` running ``policy`` on ``env`` without end (the
    trainer counts): by default :class:`~erpo_torchrl.collectors.TabularCollector`, which
    fuses the steps of a ``TabularEnv`` and is ``Collector`` itself for any other env.

    The collector lives on the env's device: otherwise it keeps a device-less carrier and casts
    every step's data to the env's device. A tabular policy needs no env transform, so none is
    registered (which also keeps the collector from wrapping the env and warning about it).
    ``kwargs`` go to the collector as they are; ``track_traj_ids`` is ``False`` unless given:
    GAE, the losses and ERPO's one-process credit go by the done flags, and the ids cost every
    step.
    """
    return cls(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        device=env.device,
        auto_register_policy_transforms=False,
        **{"track_traj_ids": False, **kwargs},
    )


def make_erpo_collector(
    create_env_fn,
    policy,
    frames_per_batch: int,
    *,
    num_workers: int = 1,
    env: EnvBase | None = None,
    collector_cls: type[BaseCollector] | None = None,
    ray_address: str | None = None,
    **kwargs,
) -> BaseCollector:
    """The collector of an ERPO run: one process, ``num_workers`` worker processes, or
    ``num_workers`` Ray workers (``collector_cls=RayCollector``, :func:`make_ray_collector`).

    Args:
        create_env_fn (callable): makes the env (an :class:`EnvMaker`); called in every worker.
        policy: the policy the collector runs (workers run copies, kept in sync by the trainer).
        frames_per_batch (int): frames per batch, all workers together.

    Keyword Args:
        num_workers (int): worker processes; 1 collects in this process. Default: 1.
        env (EnvBase, optional): an env already made by ``create_env_fn``, used by a
            one-process collector instead of a new one.
        collector_cls (type, optional): the collector class: one collecting in this process,
            :class:`~erpo_torchrl.collectors.TabularCollector` (the default for one worker:
            TorchRL's ``Collector``, with the steps of a ``TabularEnv`` fused) or TorchRL's
            ``Collector`` itself, or a multi-process one such as ``MultiSyncCollector`` (the
            default for more) or ``MultiAsyncCollector``, or TorchRL's ``RayCollector``.
        ray_address (str, optional): with ``RayCollector``, the Ray cluster to connect to
            (``"auto"`` or ``HOST:PORT``); ``None`` starts a local one if Ray is not running.
        **kwargs: more keyword arguments of the collector class. For ``Collector``,
            ``track_traj_ids`` is ``False`` unless given: ERPOLoss finds episodes from the done
            flags of each row of a batch, and the collector's trajectory ids would add to the cost
            of every step (``docs/performance.md``). The multi-process collectors always write trajectory ids (and
            take no ``track_traj_ids``): ERPOLoss goes by them there.
    """
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive integer, got {num_workers!r}.")
    if collector_cls is None:
        collector_cls = TabularCollector if num_workers == 1 else MultiSyncCollector
    if isinstance(collector_cls, type) and issubclass(collector_cls, RayCollector):
        return make_ray_collector(create_env_fn, policy, frames_per_batch,
                                  num_workers=num_workers, address=ray_address,
                                  device=env.device if env is not None else None, **kwargs)
    if ray_address is not None:
        raise ValueError(f"ray_address={ray_address!r} is the cluster of a RayCollector, got "
                         f"collector_cls={getattr(collector_cls, '__name__', collector_cls)!r}.")
    if isinstance(collector_cls, type) and issubclass(collector_cls, Collector):
        if num_workers != 1:
            raise ValueError(
                f"{collector_cls.__name__} collects in this process, got "
                f"num_workers={num_workers}: use a "
                "multi-process collector (MultiSyncCollector or MultiAsyncCollector) for workers."
            )
        env = env if env is not None else create_env_fn()
        return make_collector(env, policy, frames_per_batch, cls=collector_cls, **kwargs)
    return _make_multiprocess_collector(create_env_fn, policy, frames_per_batch,
                                        num_workers=num_workers, collector_cls=collector_cls,
                                        **kwargs)


def _make_multiprocess_collector(create_env_fn, policy, frames_per_batch: int, *,
                                 num_workers: int, collector_cls: type, **kwargs) -> BaseCollector:
    """The multi-process collector of :func:`make_erpo_collector` (``MultiSyncCollector`` or
    ``MultiAsyncCollector``), its workers stopped again if one dies while starting.

    Raises:
        ValueError: ``track_traj_ids=False``, or a class that is none of the collectors
            allowed.
        WorkerError: a worker died while starting.
    """
    if kwargs.pop("track_traj_ids", True) is not True:
        raise ValueError(
            "track_traj_ids=False applies to Collector only: multi-process collectors always "
            "write trajectory ids (and the batches of MultiAsyncCollector need them: they come "
            "from the workers in any order)."
        )
    if not (
        isinstance(collector_cls, type)
        and issubclass(collector_cls, (MultiSyncCollector, MultiAsyncCollector))
        and not issubclass(collector_cls, AsyncCollector)
    ):
        raise ValueError(
            "collector_cls must be TabularCollector, Collector, MultiSyncCollector, "
            "MultiAsyncCollector or RayCollector, got "
            f"{getattr(collector_cls, '__name__', collector_cls)!r}."
        )
    kwargs = {"auto_register_policy_transforms": False, **kwargs}
    watch = WorkerWatch(grace_s=_START_GRACE_S)
    try:
        with watch:
            return collector_cls(
                [create_env_fn] * num_workers,
                policy,
                frames_per_batch=frames_per_batch,
                total_frames=-1,
                **kwargs,
            )
    except WorkerDied:
        failure = ", ".join(death.while_starting() for death in watch.deaths)
    except Exception as err:
        if _WORKER_RAISED in str(err) or all(exit_code(proc) is None for proc in watch.started()):
            raise  # an error a worker reported, or no worker's death: as TorchRL says it
        failure = _start_failure(err, watch.started())
    # a worker died while starting: stop the others, which would wait for it forever. Raised
    # out here, the error holds no frame of the half-built collector (whose clean-up at exit
    # would wait for the dead worker)
    kill(watch.started())
    raise WorkerError(f"a collector worker died while starting: {failure}; the run stopped "
                      "before its first batch.")


# seconds from a worker's death at start to the run's stop: TorchRL's own report, which names
# the worker it was waiting for, comes first where it is due within them
_START_GRACE_S = 1.5
# what TorchRL's error of a worker that raised (and reported it) holds: the user's own error
_WORKER_RAISED = "Worker traceback:"


def _start_failure(error: BaseException, started: list) -> str:
    """What TorchRL says of a worker that died while starting (its first sentence), with the
    worker's exit code."""
    failure = str(error).split(". ")[0].splitlines()[0] if str(error) else type(error).__name__
    named = re.search(r"Worker (\d+)", failure)
    index = int(named.group(1)) if named else next(
        i for i, proc in enumerate(started) if exit_code(proc) is not None)
    if index < len(started):
        deadline = time.monotonic() + 1  # its exit code, once it is reaped
        while exit_code(started[index]) is None and time.monotonic() < deadline:
            time.sleep(0.02)
        failure += f" (exit code {exit_code(started[index])})"
    return failure


class WorkerError(RuntimeError):
    """A collector worker process that died: the run stops, naming it."""


def make_ray_collector(
    create_env_fn,
    policy,
    frames_per_batch: int,
    *,
    num_workers: int = 1,
    address: str | None = None,
    device: torch.device | str | None = None,
    **kwargs,
) -> RayCollector:
    """TorchRL's ``RayCollector`` over ``num_workers`` Ray workers, laid out for ERPOLoss.

    Each worker is a Ray actor of one CPU and no GPU (CPU-only machines and clusters work)
    holding a :class:`~erpo_torchrl.collectors.TabularCollector` (a
    :class:`WorkerTabularCollector`: the run's seed also seeds the
    worker's draws) over its own ``create_env_fn()``, the batched ``TabularEnv`` of the
    level. The collection is synchronous: every batch is the stack of one batch per worker,
    ``[workers, copies, steps]``, ``frames_per_batch / num_workers`` frames each, in the same
    worker order every time. So row ``r`` of a batch continues row ``r`` of the one before, the
    layout ERPOLoss reads episodes from when there are no trajectory ids (none are written:
    each worker would number its own from 0). The policy's table reaches the workers through
    TorchRL's ``RayWeightSyncScheme`` (the collector's default): the trainer pushes it before
    the first batch and after every update (:meth:`~erpo_torchrl.trainers.TableTrainer.push_table`).

    Ray is used if it runs in this process already; otherwise it is started (a local cluster
    with a logical CPU for each worker, at least as many as this machine has cores) or, with
    ``address``, connected to; the collector then shuts it down with itself (at the end of
    training, or when a run fails).

    Args:
        create_env_fn (callable): makes the env in each worker (a picklable :class:`EnvMaker`).
        policy: the policy; the workers run copies of it.
        frames_per_batch (int): frames per batch, all workers together: a multiple of
            ``num_workers``.

    Keyword Args:
        num_workers (int): Ray workers. Default: 1.
        address (str, optional): the Ray cluster (``"auto"`` or ``HOST:PORT``).
        device: the device of the workers' collectors and envs. Default: CPU.
        **kwargs: more keyword arguments of ``RayCollector``; ``sync`` must stay ``True``.

    Raises:
        ImportError: Ray is not installed (it is the ``ray`` extra).
        ValueError: a bad ``num_workers`` or ``frames_per_batch``, ``sync=False``, or a cluster
            with fewer CPUs than workers (Ray would wait for them forever).
        WorkerError: a worker died while starting.
    """
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive integer, got {num_workers!r}.")
    if frames_per_batch % num_workers:
        raise ValueError(f"frames_per_batch={frames_per_batch} must be a multiple of the "
                         f"{num_workers} Ray workers: each collects the same share of a batch.")
    if not kwargs.pop("sync", True):
        raise ValueError("sync=False: ERPO's Ray collection is synchronous, so that every batch "
                         "holds each worker's rows in the same order (its episodes go on in "
                         "the same row of the next batch).")
    what = f"collecting on {num_workers} Ray workers"
    cpus = None if address else max(num_workers, os.cpu_count() or 1)
    # the run's side of TorchRL's weight-sync store waits as long as its workers may take
    compat.widen_ray_weight_sync_timeout()
    lease = ray_lease(address, num_cpus=cpus, what=what)
    try:
        check_ray_cpus(num_workers, what)
        return RayCollector(
            [create_env_fn] * num_workers,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=_NO_END,
            device=device if device is not None else torch.device("cpu"),
            sync=True,
            collector_class=WorkerTabularCollector,
            collector_kwargs={"track_traj_ids": False, "auto_register_policy_transforms": False},
            remote_configs={"num_cpus": 1, "num_gpus": 0},
            **kwargs,
        )
    except ray_errors() as err:
        raise WorkerError(f"a Ray collector worker died while starting: {ray_failure(err)}; the "
                          "run stopped before its first batch.") from None
    finally:
        lease.release()  # the collector holds Ray from here on


class WorkerTabularCollector(TabularCollector):
    """A :class:`~erpo_torchrl.collectors.TabularCollector` that owns its process, the actor of
    a Ray worker: :meth:`set_seed` also seeds the process's torch generator, which the policy
    draws its actions from (in the run's own process, the run seeds it), so that a run on Ray
    workers is repeated by its seed."""

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        torch.manual_seed(seed)
        return super().set_seed(seed, static_seed=static_seed)


# RayCollector yields until it has collected total_frames, with -1 read as nothing at all:
# the trainer counts the frames, so the collector is given a count it never reaches
_NO_END = 2**62
