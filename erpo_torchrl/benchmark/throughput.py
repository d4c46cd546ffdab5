"""Throughput of ERPO's data path, measured side by side in one process.

Four cases run on the same level, each warmed up and then timed for the same wall-clock
budget, with frames counted exactly; the budget is spent in rounds (each case in turn for a
share of it), so that a change of the machine's speed during the run weighs on every case:

(a) ``raw_gym``: a plain gymnasium loop (``gymnasium.make``, random actions, reset on done), the
    floor any Python-per-step simulator sits on;
(b) ``gym_collector``: TorchRL's ``GymEnv`` under a ``Collector`` with a random policy, the
    per-frame cost of stepping the gymnasium env through TorchRL (``erpo train --backend gym``);
(c) ``tabular_collector``: the batched :class:`~erpo_torchrl.envs.tabular_env.TabularEnv`
    (``num_envs`` copies) under a ``Collector`` with a random policy;
(d) ``erpo_loop``: ERPO's full loop on that batched env, as
    :class:`~erpo_torchrl.trainers.ERPOTrainer` runs it: the ``Collector`` runs a
    :class:`~erpo_torchrl.modules.TabularPolicy` (base policy mixed in with ``w``), every batch
    goes through :class:`~erpo_torchrl.objectives.ERPOLoss`, which really updates the table,
    and the table is pushed back with ``collector.update_policy_weights_``.

Both random cases use TorchRL's ``RandomPolicy`` on the env's action spec, and every collector
is given the env's device explicitly (see :func:`_random_policy` for why) and built as ``erpo
train`` builds ERPO's, without trajectory-id bookkeeping (ERPO finds episodes from the done flags);
the same settings serve all cases, so the ratios compare simulators, not collector options.

Running them in one process, interleaved, is the point: on a small shared machine the absolute
numbers drift by tens of percent from one minute to the next, while ratios of cases measured in
turn are far steadier.

:func:`throughput` sets the torch thread count to ``num_threads`` for the run (``None`` keeps
torch's own, the machine's cores unless set otherwise) and seeds the global torch random state
with ``seed``. The collectors' per-step tensors are too small for torch to split among threads,
so the thread count weighs on the ERPO update only (``docs/performance.md`` gives what a second
thread brings). It returns a dict with ``env``, ``num_envs``, the four rates ``raw_gym_fps``,
``gym_collector_fps``, ``tabular_collector_fps`` and ``erpo_loop_fps``, the ratios ``speedup``
(``tabular_collector_fps / gym_collector_fps``), ``tabular_vs_raw_gym`` and
``erpo_vs_gym_collector``, ``update_share`` and ``weight_sync_share`` (fractions of case (d)'s
wall time spent in the ``ERPOLoss`` call and in the weight push), ``erpo_batches``,
``erpo_updates`` (timed batches on which the replicator update ran: those that completed at
least ``episodes_per_batch`` episodes), ``erpo_episodes``, ``frames`` and ``seconds`` per case,
``torch_threads``, ``settings``, ``versions``, ``targets`` and ``targets_met``.

Run it with ``python -m erpo_torchrl.benchmark.throughput [--env ID] [--num-envs N] [--seconds S] [--json]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable, Iterator

import gymnasium as gym
import tensordict
import torch
import torchrl
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import GymEnv
from torchrl.modules import RandomPolicy

from erpo_torchrl.options import default_config
from erpo_torchrl.envs import base_policy, get_level
from erpo_torchrl.envs.registry import LevelSpec
from erpo_torchrl.envs.tabular_env import make_tabular_env
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.builders import make_collector

__all__ = ["TARGETS", "format_report", "main", "throughput"]

# Targets set by the issue for FrozenLake on the project's 2-core machine. They are reported
# next to the measurements, never enforced: throughput depends on the machine and its load.
TARGETS = {
    "speedup": (">=", 1000.0),
    "erpo_loop_fps": (">=", 1_000_000.0),
    "update_share": ("<=", 0.2),
}

# Raw gymnasium steps between two clock reads: a step costs microseconds, so reading the clock
# every step would be part of what is measured.
_RAW_CHUNK = 256


def _timed(step: Callable[[], int], seconds: float) -> tuple[int, float]:
    """Calls ``step`` (which returns the frames it produced) until ``seconds`` have passed.

    At least one call is made. The elapsed time is read after the last call, so frames and
    seconds describe exactly the same work.

    Returns:
        ``(frames, elapsed seconds)``.
    """
    frames = 0
    start = time.perf_counter()
    while True:
        frames += step()
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return frames, elapsed


def _raw_gym(env_id: str, warmup_steps: int, seed: int, closing: contextlib.ExitStack):
    """Case (a)'s step: ``_RAW_CHUNK`` steps of a plain gymnasium loop (warmed up here)."""
    env = gym.make(env_id)
    closing.callback(env.close)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    sample, step, reset = env.action_space.sample, env.step, env.reset

    def chunk(n: int = _RAW_CHUNK) -> int:
        for _ in range(n):
            _, _, terminated, truncated, _ = step(sample())
            if terminated or truncated:
                reset()
        return n

    chunk(warmup_steps)
    return chunk


def _random_policy(env) -> RandomPolicy:
    """TorchRL's uniform random policy over the env's action.

    Built on the action leaf spec rather than left to the collector, which builds it on the
    composite ``full_action_spec``: a composite draw goes through ``TensorDict.from_dict``, and
    with pandas absent that calls ``importlib.util.find_spec("pandas")`` (a file-system search)
    on every step, a large share of a 1024-copy tabular step. Same actions, same distribution.
    """
    return RandomPolicy(env.action_spec, action_key=env.action_key)


def _collect(collector: Collector, warmup_batches: int, closing: contextlib.ExitStack):
    """A collector case's step: one batch (warmed up here)."""
    closing.callback(collector.shutdown)
    batches = iter(collector)
    for _ in range(warmup_batches):
        next(batches)
    return lambda: next(batches).numel()


def _erpo_loop(
    spec: LevelSpec,
    *,
    closing: contextlib.ExitStack,
    warmup_batches: int,
    num_envs: int,
    frames_per_batch: int,
    categorical_encoding: bool,
    w: float,
    seed: int,
) -> dict:
    env_id = spec.env_id
    env = make_tabular_env(
        env_id, num_envs=num_envs, categorical_encoding=categorical_encoding, seed=seed
    )
    policy = TabularPolicy.from_env(env, pi_star=base_policy(env_id), w=w)
    # The objective exactly as `erpo train` builds it for this family.
    loss = ERPOLoss(policy, gamma=spec.gamma, **default_config(spec.family).loss_kwargs())
    collector = make_collector(env, policy, frames_per_batch, track_traj_ids=False)
    clock = {"update": 0.0, "sync": 0.0, "batches": 0, "updated": 0, "episodes": 0}

    def push_weights() -> None:
        # What ERPOTrainer's UpdateWeights hook does after every batch (and once at setup).
        collector.update_policy_weights_(TensorDict.from_module(policy))

    def iteration(batches: Iterator) -> int:
        batch = next(batches)
        start = time.perf_counter()
        metrics = loss(batch)
        middle = time.perf_counter()
        push_weights()
        clock["update"] += middle - start
        clock["sync"] += time.perf_counter() - middle
        clock["batches"] += 1
        clock["updated"] += bool(metrics["updated"])
        clock["episodes"] += int(metrics["episodes"])
        return batch.numel()

    closing.callback(collector.shutdown)
    push_weights()
    batches = iter(collector)
    for _ in range(warmup_batches):
        iteration(batches)
    clock.update(update=0.0, sync=0.0, batches=0, updated=0, episodes=0)

    def report() -> dict:
        return {
            "update_seconds": clock["update"],
            "sync_seconds": clock["sync"],
            "batches": clock["batches"],
            "updates": clock["updated"],
            "episodes": clock["episodes"],
            "final_w": float(policy.w),
            "pending_steps": loss.pending_steps,
        }

    return (lambda: iteration(batches)), report


def _check_count(name: str, value, *, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}.")


def _target_met(value: float, target: tuple[str, float]) -> bool:
    op, bound = target
    return value >= bound if op == ">=" else value <= bound


def throughput(
    env_id: str = "erpo/FrozenLake-L1-v0",
    *,
    seconds_per_case: float = 3.0,
    rounds: int = 3,
    num_envs: int = 1536,
    steps_per_batch: int = 400,
    gym_frames_per_batch: int = 200,
    categorical_encoding: bool = True,
    warmup_batches: int = 2,
    w: float = 0.2,
    num_threads: int | None = None,
    seed: int = 0,
) -> dict:
    """Measures the frames per second of the four cases of this module, in turn (the threads
    and the seed: see the module docstring; both are restored on return).

    Args:
        env_id: a registered level (its gymnasium id).

    Keyword Args:
        seconds_per_case: wall-clock budget of each timed case, after its warm-up.
        rounds: the budget is spent in this many rounds, each running every case in turn for
            ``seconds_per_case / rounds``.
        num_envs: copies of the batched ``TabularEnv`` in cases (c) and (d).
        steps_per_batch: steps per copy in one collector batch of cases (c) and (d), so
            ``frames_per_batch = num_envs * steps_per_batch``. Long batches spread the
            collector's and the update's fixed costs over more frames, and leave fewer steps of
            unfinished episodes for ERPO to carry over to the next batch.
        gym_frames_per_batch: frames per batch of the ``GymEnv`` collector, case (b).
        categorical_encoding: scalar observations and actions (``GymEnv(...,
            categorical_action_encoding=True)`` and ``TabularEnv(..., categorical_encoding=True)``)
            instead of one-hot: the collector clones every step's data, and one-hot
            observations are ``n_states`` times larger.
        warmup_batches: untimed collector batches (with their ERPO updates in case (d)) before
            each timed case; case (a) warms up with ``warmup_batches * gym_frames_per_batch``
            steps.
        w: initial weight of the base policy in case (d)'s training policy.
        num_threads: torch intra-op threads during the run; ``None``: torch's own count.
        seed: seeds the envs and torch's global generator (the policies' sampling).

    Returns:
        The result dict the module docstring lists.

    Raises:
        KeyError: if ``env_id`` is not a registered level.
        ValueError: if a count or a budget is not positive.

    Examples:
        >>> from erpo_torchrl.benchmark.throughput import throughput
        >>> result = throughput(seconds_per_case=0.2, num_envs=64)
        >>> result["speedup"] == result["tabular_collector_fps"] / result["gym_collector_fps"]
        True
    """
    spec = get_level(env_id)
    _check_settings(seconds_per_case=seconds_per_case, num_envs=num_envs,
                    steps_per_batch=steps_per_batch, gym_frames_per_batch=gym_frames_per_batch,
                    rounds=rounds, num_threads=num_threads, warmup_batches=warmup_batches)
    settings = dict(
        seconds_per_case=float(seconds_per_case), rounds=rounds, steps_per_batch=steps_per_batch,
        frames_per_batch=num_envs * steps_per_batch, gym_frames_per_batch=gym_frames_per_batch,
        categorical_encoding=categorical_encoding, warmup_batches=warmup_batches, w=w, seed=seed,
    )
    with _torch_threads(num_threads), torch.random.fork_rng(devices=[]), \
            contextlib.ExitStack() as closing:
        torch.manual_seed(seed)
        threads = torch.get_num_threads()
        steps, erpo_report = _cases(
            spec, closing=closing, num_envs=num_envs, frames_per_batch=num_envs * steps_per_batch,
            gym_frames_per_batch=gym_frames_per_batch, categorical_encoding=categorical_encoding,
            warmup_batches=warmup_batches, w=w, seed=seed,
        )
        timed = _time_in_rounds(steps, settings["seconds_per_case"], rounds)
        erpo = {**erpo_report(), "frames": timed["erpo_loop"][0],
                "seconds": timed["erpo_loop"][1]}
    return _report(spec, num_envs=num_envs, timed=timed, erpo=erpo, threads=threads,
                   settings=settings)


@contextlib.contextmanager
def _torch_threads(num_threads: int | None) -> Iterator[None]:
    """Torch's intra-op thread count set to ``num_threads`` (``None``: as it is), restored on
    exit."""
    previous = torch.get_num_threads()
    torch.set_num_threads(previous if num_threads is None else num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _check_settings(*, seconds_per_case, num_envs, steps_per_batch, gym_frames_per_batch, rounds,
                    num_threads, warmup_batches) -> None:
    """Raises ``ValueError`` for the first of :func:`throughput`'s budgets and counts that is
    not positive (``warmup_batches`` may be 0)."""
    if isinstance(seconds_per_case, bool) or not (
        isinstance(seconds_per_case, (int, float)) and 0 < seconds_per_case < math.inf
    ):
        raise ValueError(f"seconds_per_case must be a positive number, got {seconds_per_case!r}.")
    for name, value in (
        ("num_envs", num_envs),
        ("steps_per_batch", steps_per_batch),
        ("gym_frames_per_batch", gym_frames_per_batch),
        ("rounds", rounds),
    ):
        _check_count(name, value)
    if num_threads is not None:
        _check_count("num_threads", num_threads)
    _check_count("warmup_batches", warmup_batches, minimum=0)


def _cases(spec: LevelSpec, *, num_envs: int, closing: contextlib.ExitStack,
           frames_per_batch: int, gym_frames_per_batch: int, categorical_encoding: bool,
           warmup_batches: int, w: float, seed: int) -> tuple[dict, Callable[[], dict]]:
    """The step of each of the four cases, built and warmed up in order (their envs and
    collectors closed by ``closing``), and the report of case (d)'s own counts."""
    env_id = spec.env_id
    steps = {"raw_gym": _raw_gym(env_id, warmup_batches * gym_frames_per_batch, seed, closing)}
    gym_env = GymEnv(env_id, categorical_action_encoding=categorical_encoding)
    closing.callback(gym_env.close)
    gym_env.set_seed(seed)
    collector = make_collector(
        gym_env, _random_policy(gym_env), gym_frames_per_batch, track_traj_ids=False
    )
    steps["gym_collector"] = _collect(collector, warmup_batches, closing)
    tabular_env = make_tabular_env(
        env_id, num_envs=num_envs, categorical_encoding=categorical_encoding, seed=seed,
    )
    collector = make_collector(
        tabular_env, _random_policy(tabular_env), frames_per_batch, track_traj_ids=False,
    )
    steps["tabular_collector"] = _collect(collector, warmup_batches, closing)
    steps["erpo_loop"], erpo_report = _erpo_loop(
        spec,
        closing=closing,
        warmup_batches=warmup_batches,
        num_envs=num_envs,
        frames_per_batch=frames_per_batch,
        categorical_encoding=categorical_encoding,
        w=w,
        seed=seed,
    )
    return steps, erpo_report


def _time_in_rounds(steps: dict[str, Callable[[], int]], seconds: float,
                    rounds: int) -> dict[str, list]:
    """``[frames, seconds]`` of each case, timed in ``rounds`` rounds of every case in turn,
    ``seconds / rounds`` each."""
    timed = {name: [0, 0.0] for name in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            frames, elapsed = _timed(step, seconds / rounds)
            timed[name][0] += frames
            timed[name][1] += elapsed
    return timed


def _report(spec: LevelSpec, *, num_envs: int, timed: dict[str, list], erpo: dict, threads: int,
            settings: dict) -> dict:
    """The result of :func:`throughput` (see there) from the timed cases."""
    raw, gym_case = timed["raw_gym"], timed["gym_collector"]
    tabular_case = timed["tabular_collector"]
    fps = {
        "raw_gym_fps": raw[0] / raw[1],
        "gym_collector_fps": gym_case[0] / gym_case[1],
        "tabular_collector_fps": tabular_case[0] / tabular_case[1],
        "erpo_loop_fps": erpo["frames"] / erpo["seconds"],
    }
    result = {
        "env": spec.env_id,
        "num_envs": num_envs,
        **fps,
        "speedup": fps["tabular_collector_fps"] / fps["gym_collector_fps"],
        "tabular_vs_raw_gym": fps["tabular_collector_fps"] / fps["raw_gym_fps"],
        "erpo_vs_gym_collector": fps["erpo_loop_fps"] / fps["gym_collector_fps"],
        "update_share": erpo["update_seconds"] / erpo["seconds"],
        "weight_sync_share": erpo["sync_seconds"] / erpo["seconds"],
        "erpo_batches": erpo["batches"],
        "erpo_updates": erpo["updates"],
        "erpo_episodes": erpo["episodes"],
        "erpo_final_w": erpo["final_w"],
        "erpo_pending_steps": erpo["pending_steps"],
        "frames": {
            "raw_gym": raw[0],
            "gym_collector": gym_case[0],
            "tabular_collector": tabular_case[0],
            "erpo_loop": erpo["frames"],
        },
        "seconds": {
            "raw_gym": raw[1],
            "gym_collector": gym_case[1],
            "tabular_collector": tabular_case[1],
            "erpo_loop": erpo["seconds"],
        },
        "torch_threads": threads,
        "settings": {
            **settings,
            "random_policy": "RandomPolicy(env.action_spec)",
            "collector_device": "cpu",
            "gamma": spec.gamma,
            "loss": default_config(spec.family).loss_kwargs(),
            "cpu_count": os.cpu_count(),
        },
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__,
            "gymnasium": gym.__version__,
        },
        "targets": {name: f"{op} {bound:g}" for name, (op, bound) in TARGETS.items()},
    }
    result["targets_met"] = {
        name: _target_met(result[name], target) for name, target in TARGETS.items()
    }
    return result


def format_report(result: dict) -> str:
    """A readable table of a :func:`throughput` result: rates, ratios, targets and settings."""
    s = result["settings"]
    n = result["num_envs"]
    encoding = "categorical" if s["categorical_encoding"] else "one-hot"
    rows = [
        ("(a) raw gymnasium loop, random actions", "raw_gym"),
        ("(b) GymEnv + Collector, random policy", "gym_collector"),
        (f"(c) TabularEnv x{n} + Collector, random policy", "tabular_collector"),
        (f"(d) ERPO loop: TabularEnv x{n} + Collector + ERPOLoss", "erpo_loop"),
    ]
    width = max(len(label) for label, _ in rows)
    lines = [
        f"Throughput on {result['env']}: {s['seconds_per_case']:g} s per case in "
        f"{s['rounds']} rounds, "
        f"torch threads {result['torch_threads']}, {encoding} encoding, "
        f"{s['frames_per_batch']} frames per batch ({s['steps_per_batch']} steps x {n} copies)",
        "",
        f"{'case':<{width}}  {'frames/s':>12}  {'frames':>10}  {'seconds':>7}",
    ]
    for label, key in rows:
        lines.append(
            f"{label:<{width}}  {result[key + '_fps']:>12,.0f}  {result['frames'][key]:>10,}  "
            f"{result['seconds'][key]:>7.2f}"
        )

    def verdict(name: str) -> str:
        met = result["targets_met"][name]
        return f"target {result['targets'][name]}: {'met' if met else 'NOT met'}"

    lines += [
        "",
        f"speedup (c)/(b)        {result['speedup']:>12,.1f}x   {verdict('speedup')}",
        f"(c)/(a)                {result['tabular_vs_raw_gym']:>12,.1f}x",
        f"(d)/(b)                {result['erpo_vs_gym_collector']:>12,.1f}x",
        f"ERPO loop frames/s     {result['erpo_loop_fps']:>12,.0f}    {verdict('erpo_loop_fps')}",
        f"update share of (d)    {result['update_share']:>12.3f}    {verdict('update_share')}",
        f"weight push share (d)  {result['weight_sync_share']:>12.3f}",
        "",
        f"ERPO loop: {result['erpo_updates']} of {result['erpo_batches']} timed batches updated "
        f"the table, {result['erpo_episodes']:,} episodes, w {s['w']:g} -> "
        f"{result['erpo_final_w']:g}, {result['erpo_pending_steps']:,} steps carried over",
        f"objective: ERPOLoss(gamma={s['gamma']:g}, "
        + ", ".join(f"{k}={v!r}" for k, v in s["loss"].items())
        + ")",
        f"warm-up: {s['warmup_batches']} batches per case; seed {s['seed']}; "
        f"{s['cpu_count']} CPUs; GymEnv batches of {s['gym_frames_per_batch']} frames",
    ]
    return "\n".join(lines)


@contextlib.contextmanager
def _quiet_torchrl() -> Iterator[None]:
    """Silences TorchRL's INFO messages (it logs every replay-buffer allocation to stdout) and
    its collector FutureWarnings, so that the table and the JSON line stay readable."""
    logger = logging.getLogger("torchrl")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        logger.setLevel(level)


def main(argv: list[str] | None = None, prog: str = "python -m erpo_torchrl.benchmark.throughput") -> int:
    """The benchmark's command line: prints the table, and the JSON result last with ``--json``.

    Returns:
        0 on success, 2 on a bad argument (the message goes to stderr).
    """
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Frames per second of a gymnasium loop, GymEnv and the batched TabularEnv "
        "under TorchRL collectors, and ERPO's full loop, measured in one run.",
    )
    parser.add_argument("--env", default="erpo/FrozenLake-L1-v0", help="a registered level id")
    parser.add_argument("--num-envs", type=int, default=1536, help="copies of the batched env")
    parser.add_argument("--seconds", type=float, default=3.0, help="timed seconds per case")
    parser.add_argument(
        "--rounds", type=int, default=3, help="the seconds are spent in rounds of every case"
    )
    parser.add_argument(
        "--steps-per-batch", type=int, default=400, help="steps per copy in one collector batch"
    )
    parser.add_argument(
        "--num-threads", type=int, default=None,
        help=f"torch threads (default: torch's own, {torch.get_num_threads()} here)",
    )
    parser.add_argument(
        "--one-hot", action="store_true", help="one-hot observations and actions (slower)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the result as JSON, last")
    args = parser.parse_args(argv)
    try:
        with _quiet_torchrl():
            result = throughput(
                args.env,
                seconds_per_case=args.seconds,
                rounds=args.rounds,
                num_envs=args.num_envs,
                steps_per_batch=args.steps_per_batch,
                categorical_encoding=not args.one_hot,
                num_threads=args.num_threads,
                seed=args.seed,
            )
    except KeyError as err:
        print(f"{parser.prog}: {err.args[0]}", file=sys.stderr)
        return 2
    except ValueError as err:
        print(f"{parser.prog}: {err}", file=sys.stderr)
        return 2
    print(format_report(result))
    if args.json:
        print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
