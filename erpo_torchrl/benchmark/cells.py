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
run again. Convergence is :func:`~erpo_torchrl.trainers.is_converged` as everywhere: the first
exact evaluation from which the greedy return stays within 1% of ``|V*|`` to the end of the run
(``frames_to_converge``); a cell with none did not converge within its budget.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import yaml

__all__ = ["ALGOS", "FAMILIES", "Cell", "load_profiles", "make_cells", "read_results",
           "run_cell", "run_cells"]

# the paper's five families, and the algorithms of the comparison: ERPO's default and the
# paper's literal rule, the paper's seven deep baselines, and three references
FAMILIES = ("WallsLava", "CliffWalking", "Taxi", "DistributionShift", "FrozenLake")  # its order
ALGOS = ("erpo", "erpo-paper", "ppo", "dqn", "a2c", "ppo-b", "dqn-b", "a2c-b", "ppo-dr",
         "ppo-bc", "qlearning", "qlearning-b")
_KIND = {"erpo": "erpo", "erpo-paper": "erpo", "qlearning": "tabular", "qlearning-b": "tabular"}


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


@lru_cache(maxsize=None)
def load_profiles() -> dict:
    """The profiles of ``profiles.yaml`` (read with ``yaml.safe_load``)."""
    text = resources.files("erpo_torchrl.benchmark").joinpath("profiles.yaml").read_text()
    return yaml.safe_load(text)


def make_cells(profile: str, *, families=None, levels=(1, 2, 3), algos=None,
               seeds=None) -> list[Cell]:
    """The cells of ``profile`` for the families, levels and algorithms given (default: all),
    each algorithm with its kind's seeds (``seeds``, if given, for all).

    Raises:
        ValueError: an unknown profile, family, level or algorithm, naming the allowed ones.
    """
    profiles = load_profiles()
    if profile not in profiles:
        raise ValueError(f"unknown profile {profile!r}; the profiles: {sorted(profiles)}.")
    spec = profiles[profile]
    families = list(families or FAMILIES)
    algos = list(algos or ALGOS)
    for name, given, allowed in (("family", families, FAMILIES), ("algorithm", algos, ALGOS),
                                 ("level", levels, (1, 2, 3))):
        unknown = [g for g in given if g not in allowed]
        if unknown:
            raise ValueError(f"unknown {name} {unknown[0]!r}; allowed: {list(allowed)}.")
    cells = []
    for family in families:
        budgets = {**spec["budgets"].get("default", {}), **spec["budgets"].get(family, {})}
        for level in levels:
            for algo in algos:
                kind = _KIND.get(algo, "deep")
                budget = int(budgets[kind])
                for seed in (seeds if seeds is not None else range(spec["seeds"][kind])):
                    cells.append(Cell(family, level, algo, int(seed), profile, budget,
                                      int(spec["stable_share"] * budget)))
    return cells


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
    if _KIND.get(cell.algo) == "erpo":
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


def run_cells(cells: list[Cell], out: str | Path, *, jobs: int = 1,
              progress: bool = True) -> dict:
    """Runs the cells not yet done in ``out/results.jsonl``, ``jobs`` at a time (worker
    processes with one torch thread each), appending each record as it finishes and writing
    ``out/logs/<key>.log``; returns ``{"run", "skipped", "ok", "errors"}`` counts.

    Raises:
        ValueError: a ``jobs`` that is not a positive integer.
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}.")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    done = {r["key"] for r in read_results(results) if r.get("status") == "ok"}
    todo = [cell for cell in cells if cell.key not in done]
    counts = {"run": len(todo), "skipped": len(cells) - len(todo), "ok": 0, "errors": 0}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="cell", desc="erpo bench run")
    with results.open("a") as sink:
        if results.stat().st_size and not results.read_bytes().endswith(b"\n"):
            sink.write("\n")  # after a line cut short by a crash
        for record in _records(todo, jobs):
            sink.write(json.dumps(record) + "\n")
            sink.flush()
            os.fsync(sink.fileno())
            _write_log(out, record)
            counts["ok" if record["status"] == "ok" else "errors"] += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{record['key']} {record['status']}")
    if bar is not None:
        bar.close()
    return counts


def _records(cells: list[Cell], jobs: int):
    if jobs == 1:
        yield from map(run_cell, cells)
        return
    pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_one_thread)
    try:
        futures = {pool.submit(run_cell, cell): cell for cell in cells}
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception as err:  # noqa: BLE001  a worker that died: the cell is recorded
                yield _failed(futures[future], err)
    finally:
        pool.shutdown(cancel_futures=True)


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


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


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
