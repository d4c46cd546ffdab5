"""The benchmark's cells (family x level x algorithm x seed), run through ``erpo train``'s own
code path and appended to ``results.jsonl`` as they finish, so that a long benchmark resumes.

A cell runs ERPO (:func:`~erpo_torchrl.run.adapt`) or a baseline
(:func:`~erpo_torchrl.baselines.train_baseline`) for its profile's frame budget, evaluated
exactly along the way (the curve is kept); it stops earlier once its greedy policy has stayed
converged for the profile's ``stable_share`` of the budget (``stopped_by: "stable at the
optimum"``). Its line in ``results.jsonl`` holds the fields of
``erpo train --json`` plus ``key``, ``family``, ``level``, ``profile``, ``budget``,
``stable_frames``, ``curve``,
``status`` (``"ok"`` or ``"error"``, then with ``error``), ``version`` and ``commit``.

Resuming: a cell whose key has an ``"ok"`` line is skipped; one with only ``"error"`` lines is
run again. The cells run on an executor (:class:`LocalExecutor`: this process or a pool of
worker processes; :class:`RayExecutor`: Ray tasks on a local or remote cluster), which yields
each record as its cell finishes; everything else (the skipping, the appending, the logs) is the
same whichever runs them. Convergence is :func:`~erpo_torchrl.trainers.is_converged` as everywhere: the first
exact evaluation from which the greedy return stays within 1% of ``|V*|`` to the end of the run
(``frames_to_converge``); a cell with none did not converge within its budget.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Protocol

import yaml

__all__ = ["ALGOS", "EXECUTORS", "FAMILIES", "Cell", "CellExecutor", "LocalExecutor",
           "RayExecutor", "algo_kind", "benchmark_families", "load_profiles", "make_cells",
           "make_executor", "read_results", "run_cell", "run_cells"]

# the paper's five families, and the algorithms of the comparison: ERPO's default and the
# paper's literal rule, the paper's seven deep baselines, and three references
FAMILIES = ("WallsLava", "CliffWalking", "Taxi", "DistributionShift", "FrozenLake")  # its order
ALGOS = ("erpo", "erpo-paper", "ppo", "dqn", "a2c", "ppo-b", "dqn-b", "a2c-b", "ppo-dr",
         "ppo-bc", "qlearning", "qlearning-b")
_KIND = {"erpo": "erpo", "erpo-paper": "erpo", "qlearning": "tabular", "qlearning-b": "tabular"}


def algo_kind(algo: str) -> str:
    """The kind of one of :data:`ALGOS`, which its budget and seeds go by: ``"erpo"``,
    ``"tabular"`` (the Q-learning references) or ``"deep"``."""
    return _KIND.get(algo, "deep")


@dataclass(frozen=True)
class Cell:
    """One run of the benchmark: ``budget`` frames at most, fewer once its greedy policy has
    stayed converged for ``stable_frames``."""

    family: str
    level: int
    algo: str
    seed: int
    profile: str
    budget: int
    stable_frames: int

    @property
    def key(self) -> str:
        """What identifies the cell in ``results.jsonl``."""
        return f"{self.profile}/{self.family}/L{self.level}/{self.algo}/seed{self.seed}"

    @property
    def env_id(self) -> str:
        return f"erpo/{self.family}-L{self.level}-v0"


def benchmark_families() -> tuple[str, ...]:
    """The families the benchmark runs by default: the paper's five (:data:`FAMILIES`), then
    every family whose declaration asks for it (``benchmark=True`` of
    :func:`~erpo_torchrl.families.declare_family`)."""
    from erpo_torchrl.families import declared_families

    return FAMILIES + tuple(f.name for f in declared_families()
                            if f.benchmark and f.name not in FAMILIES)


@lru_cache(maxsize=None)
def load_profiles() -> dict:
    """The profiles of ``profiles.yaml`` (read with ``yaml.safe_load``)."""
    text = resources.files("erpo_torchrl.benchmark").joinpath("profiles.yaml").read_text()
    return yaml.safe_load(text)


def make_cells(profile: str, *, families=None, levels=(1, 2, 3), algos=None,
               seeds=None) -> list[Cell]:
    """The cells of ``profile`` for the families, levels and algorithms given (default: all,
    :func:`benchmark_families`), each algorithm with its kind's seeds (``seeds``, if given, for
    all). A family's budgets are the profile's ``default`` entry, then the family's entry of
    ``profiles.yaml``, then the ``budgets[profile]`` its module declares.

    Raises:
        ValueError: an unknown profile, family, level or algorithm, naming the allowed ones.
    """
    profiles = load_profiles()
    if profile not in profiles:
        raise ValueError(f"unknown profile {profile!r}; the profiles: {sorted(profiles)}.")
    spec = profiles[profile]
    known_families = benchmark_families()
    families = list(families or known_families)
    algos = list(algos or ALGOS)
    for name, given, allowed in (("family", families, known_families),
                                 ("algorithm", algos, ALGOS), ("level", levels, (1, 2, 3))):
        unknown = [g for g in given if g not in allowed]
        if unknown:
            raise ValueError(f"unknown {name} {unknown[0]!r}; allowed: {list(allowed)}.")
    cells = []
    for family in families:
        budgets = {**spec["budgets"].get("default", {}), **spec["budgets"].get(family, {}),
                   **_declared_budgets(family, profile)}
        for level in levels:
            for algo in algos:
                kind = algo_kind(algo)
                budget = int(budgets[kind])
                for seed in (seeds if seeds is not None else range(spec["seeds"][kind])):
                    cells.append(Cell(family, level, algo, int(seed), profile, budget,
                                      int(spec["stable_share"] * budget)))
    return cells


def _declared_budgets(family: str, profile: str) -> dict:
    """The budgets of ``profile`` that ``family``'s module declares (none for the paper's five,
    whose budgets are in ``profiles.yaml``)."""
    if family in FAMILIES:
        return {}
    from erpo_torchrl.families import family_declaration

    return dict(family_declaration(family).budgets.get(profile, {}))


def run_cell(cell: Cell) -> dict:
    """Runs one cell and returns its ``results.jsonl`` record (``status: "error"`` with the
    error's type, message and traceback if it failed; nothing is raised)."""
    start = time.perf_counter()
    try:
        result = _train(cell)
    except Exception as err:  # noqa: BLE001  recorded, and retried on the next invocation
        return {**_failed(cell, err), "traceback": traceback.format_exc(),
                "wall_s": time.perf_counter() - start}
    for name in ("policy", "initial_policy"):
        result.pop(name, None)
    return {**result, **_identity(cell), "status": "ok"}


def _train(cell: Cell) -> dict:
    if algo_kind(cell.algo) == "erpo":
        from erpo_torchrl.options import default_config, preset
        from erpo_torchrl.run import adapt

        config = default_config(cell.family).replace(total_frames=cell.budget)
        if cell.algo == "erpo-paper":
            config = config.replace(**preset("paper"))
        return adapt(cell.env_id, seed=cell.seed, config=config,
                     stop_when_stable=cell.stable_frames)
    from erpo_torchrl.baselines import train_baseline

    return train_baseline(cell.env_id, cell.algo, seed=cell.seed,
                          hparams={"total_frames": cell.budget},
                          stop_when_stable=cell.stable_frames)


def read_results(path: str | Path) -> list[dict]:
    """The records of a ``results.jsonl`` (a line cut short by a crash, or that is no cell's
    record, is skipped)."""
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and "key" in record:
            records.append(record)
    return records


def run_cells(cells: list[Cell], out: str | Path, *, jobs: int | None = None,
              executor: str | CellExecutor = "local", ray_address: str | None = None,
              progress: bool | str = True) -> dict:
    """Runs the cells not yet done in ``out/results.jsonl`` on ``executor``, appending each
    record as it finishes and writing ``out/logs/<key>.log``; returns ``{"run", "skipped",
    "ok", "errors"}`` counts.

    Args:
        cells (list of Cell): the cells (:func:`make_cells`).
        out (str or Path): the benchmark's directory.

    Keyword Args:
        jobs (int, optional): cells at a time: worker processes of the local executor (default
            1), or the CPUs of the local Ray cluster that the Ray executor starts (default: the
            machine's cores); not with ``ray_address`` (the cluster's own CPUs count there).
        executor: ``"local"``, ``"ray"`` (:func:`make_executor`) or a :class:`CellExecutor`.
        ray_address (str, optional): ``executor="ray"``: the cluster (``"auto"`` or
            ``HOST:PORT``).
        progress (bool or str): ``True``: a progress bar; ``"lines"``: a line on stderr per
            finished cell with the count and the time left at the pace so far (for a log
            file, where a bar's carriage returns pile up); ``False``: nothing. Default: True.

    Raises:
        ValueError: a bad ``jobs``, executor or address (see :func:`make_executor`), or an
            ``out`` in use by another run of the benchmark (named with its pid).
    """
    if progress not in (True, False, "lines"):
        raise ValueError(f"progress must be True, False or 'lines', got {progress!r}.")
    if not hasattr(executor, "records"):
        executor = make_executor(executor, jobs=jobs, ray_address=ray_address)
    elif jobs is not None or ray_address is not None:
        raise ValueError("jobs and ray_address set up a named executor ('local' or 'ray'); an "
                         f"executor object has its own, got {type(executor).__name__}.")
    from erpo_torchrl.trainers.checkpoint import DirectoryLock

    out = Path(out)
    with DirectoryLock(out):  # a second run on out would run every cell again
        return _run_todo(cells, out, executor, progress)


def _run_todo(cells: list[Cell], out: Path, executor: CellExecutor,
              progress: bool | str) -> dict:
    """:func:`run_cells` once ``out`` is locked: the cells not in ``out/results.jsonl``."""
    results = out / "results.jsonl"
    done = {r["key"] for r in read_results(results) if r.get("status") == "ok"}
    todo = [cell for cell in cells if cell.key not in done]
    counts = {"run": len(todo), "skipped": len(cells) - len(todo), "ok": 0, "errors": 0}
    bar, started = None, time.monotonic()
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="cell", desc="erpo bench run")
    with results.open("a") as sink:
        if results.stat().st_size and not results.read_bytes().endswith(b"\n"):
            sink.write("\n")  # after a line cut short by a crash
        for record in executor.records(todo) if todo else ():
            sink.write(json.dumps(record) + "\n")
            sink.flush()
            os.fsync(sink.fileno())
            _write_log(out, record)
            counts["ok" if record["status"] == "ok" else "errors"] += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{record['key']} {record['status']}")
            elif progress == "lines":
                finished = counts["ok"] + counts["errors"]
                left = (time.monotonic() - started) / finished * (len(todo) - finished)
                print(f"erpo bench run: {finished}/{len(todo)} cells, {record['key']} "
                      f"{record['status']}, about {left / 60:.0f} min left", file=sys.stderr,
                      flush=True)
    if bar is not None:
        bar.close()
    return counts


EXECUTORS = ("local", "ray")


class CellExecutor(Protocol):
    """What runs the benchmark's cells: :meth:`records` yields the record of every cell given
    (``run(cell)``, or :func:`_failed`'s record when the cell's worker died), in the order
    they finish, never raising for a cell."""

    def records(self, cells: list[Cell]) -> Iterator[dict]:
        """The record of each of ``cells``, as each finishes."""


def make_executor(name: str = "local", *, jobs: int | None = None,
                  ray_address: str | None = None) -> CellExecutor:
    """The executor ``name``: ``"local"`` (:class:`LocalExecutor` of ``jobs`` processes) or
    ``"ray"`` (:class:`RayExecutor` on the cluster at ``ray_address``, or on a local one of
    ``jobs`` CPUs).

    Raises:
        ValueError: an unknown name, a ``jobs`` that is not a positive integer, an address for
            the local executor, or ``jobs`` with an address.

    Examples:
        >>> from erpo_torchrl.benchmark.cells import make_executor
        >>> make_executor("local", jobs=2).jobs, make_executor("ray", jobs=2).num_cpus
        (2, 2)
    """
    if name not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {name!r}.")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}.")
    if name == "local":
        if ray_address is not None:
            raise ValueError(f"ray_address={ray_address!r} is for the Ray executor "
                             "(executor='ray'), not the local one.")
        return LocalExecutor(jobs=jobs or 1)
    if ray_address is not None and jobs is not None:
        raise ValueError(f"jobs={jobs} sets the CPUs of a local Ray cluster; the cluster at "
                         f"{ray_address} runs as many cells at a time as it has CPUs.")
    return RayExecutor(address=ray_address, num_cpus=jobs)


class LocalExecutor:
    """The cells in this process (``jobs=1``), or in ``jobs`` spawned worker processes with one
    torch thread each; a worker process that dies fails its cell (:func:`_failed`).

    Keyword Args:
        jobs (int): cells at a time. Default: 1.
        run (callable): what runs a cell and returns its record. Default: :func:`run_cell`.
    """

    def __init__(self, *, jobs: int = 1, run: Callable[[Cell], dict] | None = None) -> None:
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ValueError(f"jobs must be a positive integer, got {jobs!r}.")
        self.jobs = jobs
        self.run = run or run_cell

    def records(self, cells: list[Cell]) -> Iterator[dict]:
        if self.jobs == 1:
            yield from map(self.run, cells)
            return
        from erpo_torchrl.compat import setup_worker_process  # imports torch

        pool = ProcessPoolExecutor(self.jobs, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=setup_worker_process)
        try:
            futures = {pool.submit(self.run, cell): cell for cell in cells}
            for future in as_completed(futures):
                try:
                    yield future.result()
                except Exception as err:  # noqa: BLE001  a worker that died: the cell is recorded
                    yield _failed(futures[future], err)
        finally:
            pool.shutdown(cancel_futures=True)


class RayExecutor:
    """Every cell a Ray task of one CPU (``num_cpus=1``, one torch thread), all submitted at
    once: the cluster runs as many at a time as it has CPUs, and each record comes back as its
    task ends. A task whose worker process dies is not retried by Ray (``max_retries=0``): its
    cell is recorded as failed (:func:`_failed`), so the next invocation runs it again. Ray is
    held for :meth:`records` (:func:`~erpo_torchrl.distributed.ray_session`): the Ray running
    in this process, else the cluster at ``address``, else a local cluster started for the
    cells and shut down after them. The cluster's workers need erpo-torchrl installed.

    Keyword Args:
        address (str, optional): the Ray cluster (``"auto"`` or ``HOST:PORT``).
        num_cpus (int, optional): the CPUs of a local cluster (default: the machine's cores).
        run (callable): what a task runs on its cell (a picklable function returning the
            record). Default: :func:`run_cell`.
    """

    def __init__(self, *, address: str | None = None, num_cpus: int | None = None,
                 run: Callable[[Cell], dict] | None = None) -> None:
        from erpo_torchrl.distributed import ray_init_config

        ray_init_config(address, num_cpus=num_cpus)  # checks both now, not at the first cell
        self.address, self.num_cpus = address, num_cpus
        self.run = run or run_cell

    def records(self, cells: list[Cell]) -> Iterator[dict]:
        from erpo_torchrl.distributed import ray_errors, ray_session

        with ray_session(self.address, num_cpus=self.num_cpus, what="the Ray executor") as ray:
            task = ray.remote(num_cpus=1, max_retries=0)(_in_one_thread)
            pending = {task.remote(self.run, cell): cell for cell in cells}
            try:
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    cell = pending.pop(ready[0])
                    try:
                        yield ray.get(ready[0])
                    except ray_errors() as err:  # its worker died, or the task was cancelled
                        yield _failed(cell, err)
            finally:  # stopped early (an interrupt): the cells not yet done are not left running
                for ref in pending:
                    ray.cancel(ref, force=True)


def _in_one_thread(run: Callable[[Cell], dict], cell: Cell) -> dict:
    from erpo_torchrl.compat import setup_worker_process  # imports torch

    setup_worker_process()
    return run(cell)


def _identity(cell: Cell) -> dict:
    """What every record of ``cell`` says of it, and of the code that ran it."""
    return {"key": cell.key, "family": cell.family, "level": cell.level, "algo": cell.algo,
            "seed": cell.seed, "profile": cell.profile, "budget": cell.budget,
            "stable_frames": cell.stable_frames, "version": _version(), "commit": _commit()}


def _failed(cell: Cell, err: BaseException) -> dict:
    """The record of a cell that failed (its worker process died, or its result never came
    back)."""
    return {**_identity(cell), "status": "error", "error": f"{type(err).__name__}: {err}",
            "traceback": "", "wall_s": None}



def _write_log(out: Path, record: dict) -> None:
    path = out / "logs" / (record["key"].replace("/", "_") + ".log")
    path.parent.mkdir(parents=True, exist_ok=True)
    if record["status"] == "ok":
        text = (f"{record['key']}: converged {record['converged']}, frames to converge "
                f"{record['frames_to_converge']}, greedy return {record['greedy_return']:.6g} "
                f"(V* {record['optimal_return']:.6g}), {record['frames']} frames, "
                f"{record['wall_s']:.1f} s\n")
    else:
        text = f"{record['key']}: error\n{record['traceback']}"
    path.write_text(text)


@lru_cache(maxsize=None)
def _version() -> str:
    import erpo_torchrl

    return erpo_torchrl.__version__


@lru_cache(maxsize=None)
def _commit() -> str | None:
    """The git commit of the package's checkout (``None`` outside one)."""
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent,
                              capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if done.returncode != 0:
        return None
    return done.stdout.strip() or None
