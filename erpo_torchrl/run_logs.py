"""Where a run writes: its directory, and the TorchRL logger of its metrics (a CSV logger whose
files start with a header line, or TensorBoard)."""

from __future__ import annotations

import os
from pathlib import Path

from torchrl.record.loggers import Logger
from torchrl.record.loggers.csv import CSVExperiment, CSVLogger

__all__ = ["CSV_HEADER", "HeaderCSVLogger", "make_logger", "new_run_dir", "truncate_logs"]


def new_run_dir(log_dir: str | Path, name: str) -> Path:
    """A new directory for a run under ``log_dir``: ``name``, or ``name-2``, ``name-3``, ...
    where that is taken. Made here (``mkdir`` fails on one that exists), so that two runs
    started together never share one.

    Examples:
        >>> import tempfile
        >>> from erpo_torchrl.run_logs import new_run_dir
        >>> root = tempfile.mkdtemp()
        >>> [new_run_dir(root, "erpo_Taxi_L2_seed0").name for _ in range(2)]
        ['erpo_Taxi_L2_seed0', 'erpo_Taxi_L2_seed0-2']
    """
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    for n in range(1, 100_000):
        run_dir = log_dir / (name if n == 1 else f"{name}-{n}")
        try:
            run_dir.mkdir()
        except FileExistsError:
            continue
        return run_dir
    raise ValueError(f"{log_dir} holds 100,000 runs named {name}: give another --log-dir.")


def make_logger(kind: str | None, log_dir: str | Path, exp_name: str) -> Logger | None:
    """A TorchRL logger: ``"csv"`` (:class:`HeaderCSVLogger`), ``"tensorboard"`` or ``None``
    (no logging)."""
    if kind is None or kind == "none":
        return None
    if kind == "csv":
        return HeaderCSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    if kind == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
    raise ValueError(f"logger must be one of 'csv', 'tensorboard', 'none', got {kind!r}.")


CSV_HEADER = "step,value"


class _HeaderCSVExperiment(CSVExperiment):
    """TorchRL's CSV experiment, each scalar's file starting with the line ``step,value``."""

    def add_scalar(self, name: str, value: float, global_step: int | None = None) -> None:
        path = os.path.join(self.log_dir, "scalars", f"{name}.csv")
        if path not in self.files and not os.path.isfile(path):
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "w") as f:
                f.write(CSV_HEADER + "\n")
        super().add_scalar(name, value, global_step)


class HeaderCSVLogger(CSVLogger):
    """TorchRL's ``CSVLogger``, each scalar's CSV file with a header line (``step,value``)."""

    def _create_experiment(self) -> CSVExperiment:
        return _HeaderCSVExperiment(os.path.join(self.log_dir, self.exp_name),
                                    video_format=self.video_format, video_fps=self.video_fps)


def truncate_logs(logger: Logger, frames: int | None) -> None:
    """Drops the rows a CSV logger wrote after step ``frames`` (a run resumed from its
    checkpoint at ``frames`` logs them again), or every row for ``frames=None`` (a fresh run in
    a directory that holds the logs of a run killed before its first checkpoint: never appended
    to); a row cut short by a kill goes too. Other loggers are left as they are."""
    if not isinstance(logger, CSVLogger):
        return
    for path in Path(logger.experiment.log_dir, "scalars").rglob("*.csv"):
        lines = path.read_text().splitlines()
        kept = [line for line in lines
                if line == CSV_HEADER or frames is not None and _step(line) <= frames]
        if len(kept) < len(lines):
            path.write_text("".join(f"{line}\n" for line in kept))


def _step(row: str) -> float:
    """The step of a CSV row ``step,value``; infinite for a row that is not one (cut short)."""
    step, _, value = row.partition(",")
    try:
        float(value)
        return int(step)
    except ValueError:
        return float("inf")
