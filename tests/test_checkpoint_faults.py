"""A run's directory at its edges: flipped bytes in a checkpoint, a save killed midway, a run
killed before its first checkpoint, a finished run resumed, and many processes taking one
directory's lock at once (docs/reliability.md, "Checkpoint integrity and locks")."""

import contextlib
import importlib.util
import io
import json
import multiprocessing
import os
import random
import signal
import time
from pathlib import Path

import pytest
import torch

from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl.trainers.checkpoint import (
    CHECKPOINT_FILE,
    CheckpointError,
    DirectoryLock,
    checkpoint_frames,
)

LEVEL = "erpo/FrozenLake-L2-v0"
_FORK = multiprocessing.get_context("fork")  # children start in milliseconds, torch imported


def _run(tmp_path, frames, **kwargs):
    from erpo_torchrl.builders import EnvMaker
    from erpo_torchrl.options import default_config
    from erpo_torchrl.run import build_run

    config = default_config("FrozenLake").replace(total_frames=frames)
    return build_run(EnvMaker.for_level(LEVEL, num_envs=config.num_envs), config=config,
                     checkpoint_path=tmp_path / "ckpt", **kwargs)


def _temp_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.glob(".*.tmp"))


def test_a_flipped_byte_is_refused_or_changes_nothing(tmp_path):
    _run(tmp_path, 3_000).train()
    path = tmp_path / "ckpt" / CHECKPOINT_FILE
    good = path.read_bytes()
    content = torch.load(io.BytesIO(good), weights_only=True)
    reference = _run(tmp_path, 6_000, resume=True).train()["table_sha256"]
    # the lowest bit of one of the table's values (stored as they are): its rows still sum to
    # 1, so only the digest sees it; refused, the tensor named
    start = good.find(content["loss"]["actor_network.pi_new"].numpy().tobytes())
    assert start > 0
    bad = bytearray(good)
    bad[start + 4] ^= 0x01
    path.write_bytes(bytes(bad))
    with pytest.raises(CheckpointError, match="is corrupted: the digest of entry "
                                              "loss/actor_network.pi_new does not match"):
        _run(tmp_path, 6_000, resume=True)
    assert not (tmp_path / "ckpt" / ".lock").exists()  # refused: the directory is left free
    # anywhere in the file: refused (naming the file), or the very same run
    rng = random.Random(0)
    outcomes = []
    for position in rng.sample(range(len(good)), 6):
        bad = bytearray(good)
        bad[position] ^= rng.randrange(1, 256)
        path.write_bytes(bytes(bad))
        try:
            outcomes.append(_run(tmp_path, 6_000, resume=True).train()["table_sha256"])
        except CheckpointError as err:
            outcomes.append(str(err))
    assert all(o == reference or str(path) in o for o in outcomes), outcomes
    # a file of version 1 (before the digest) is read, unchecked; one of version 2 needs it
    old = {k: v for k, v in content.items() if k != "digest"}
    torch.save({**old, "version": 1}, path)
    assert _run(tmp_path, 6_000, resume=True).train()["table_sha256"] == reference
    torch.save(old, path)
    with pytest.raises(CheckpointError, match=r"lacks the entries \['digest'\]"):
        _run(tmp_path, 6_000, resume=True)


def _train_killed_in_its_save(checkpoint: str) -> None:
    """``erpo train`` whose first save (the final checkpoint) is killed halfway (SIGKILL)."""
    def dying_save(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 half a checkpoint")
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    torch.save = dying_save
    erpo_main(["train", LEVEL, "--total-frames", "3000", "--checkpoint", checkpoint])


def _hold(directory: str, ready, stop) -> None:
    lock = DirectoryLock(directory)
    ready.set()
    stop.wait(60)
    lock.release()


@contextlib.contextmanager
def _held_by_another_process(directory: Path):
    """A live process holding ``directory``'s lock while the block runs."""
    ready, stop = _FORK.Event(), _FORK.Event()
    holder = _FORK.Process(target=_hold, args=(str(directory), ready, stop))
    holder.start()
    try:
        assert ready.wait(30)
        yield holder
    finally:
        stop.set()
        holder.join(30)


@pytest.mark.xdist_group("checkpoint_faults")
def test_a_run_killed_before_its_first_checkpoint_leaves_nothing_to_the_next(tmp_path, capsys):
    checkpoint = tmp_path / "ckpt"
    killed = _FORK.Process(target=_train_killed_in_its_save, args=(str(checkpoint),))
    killed.start()
    killed.join(120)
    assert killed.exitcode == -signal.SIGKILL
    # what the kill left: half a save, the CSV logs of 10 batches, no checkpoint
    debris = _temp_files(checkpoint)
    assert len(debris) == 1 and debris[0].startswith(".checkpoint.pt.")
    assert checkpoint_frames(checkpoint) is None
    assert len((checkpoint / "scalars" / "w.csv").read_text().splitlines()) == 11
    # a run refused while another holds the directory removes none of its temporary files
    with _held_by_another_process(checkpoint) as holder:
        assert erpo_main(["train", LEVEL, "--checkpoint", str(checkpoint)]) == 2
        assert f"{checkpoint} is in use by a live run (pid {holder.pid})" in \
            capsys.readouterr().err
        assert _temp_files(checkpoint) == debris
    assert erpo_main(["train", LEVEL, "--checkpoint", str(checkpoint), "--resume"]) == 2
    assert "no checkpoint in" in capsys.readouterr().err
    # the next run takes the directory: a fresh run, its logs its own, no temporary file left
    assert erpo_main(["train", LEVEL, "--total-frames", "3000", "--checkpoint",
                      str(checkpoint), "--json"]) == 0
    capsys.readouterr()
    rows = (checkpoint / "scalars" / "w.csv").read_text().splitlines()
    assert rows[0] == "step,value"
    assert [int(row.split(",")[0]) for row in rows[1:]] == list(range(300, 3_001, 300))
    assert _temp_files(checkpoint) == [] and checkpoint_frames(checkpoint) == 3000
    assert not (checkpoint / ".lock").exists()


def test_a_save_removes_the_temporary_files_of_a_killed_one(tmp_path):
    run = _run(tmp_path, 3_000)  # takes the directory
    stale = tmp_path / "ckpt" / ".checkpoint.pt.abcd_123.tmp"
    stale.write_bytes(b"left by a kill")
    (tmp_path / "ckpt" / ".checkpoint.pt.not-mkstemp.txt").write_bytes(b"not one of them")
    run.train()  # its final save
    assert _temp_files(tmp_path / "ckpt") == []
    assert (tmp_path / "ckpt" / ".checkpoint.pt.not-mkstemp.txt").exists()


@pytest.mark.parametrize(("level", "extra", "frames", "stopped_by"), [
    (LEVEL, ["--total-frames", "3000"], 3000, "frame budget"),
    # the paper's stopping rule ends this run at 32,400 of its 200,000 frames
    ("erpo/FrozenLake-L1-v0", ["--preset", "paper", "--total-frames", "200000"], 32_400,
     "stopping rule"),
])
def test_resuming_a_finished_run_changes_nothing_and_prints_its_result(
        tmp_path, capsys, level, extra, frames, stopped_by):
    checkpoint = str(tmp_path / "ckpt")
    args = ["train", level, *extra, "--checkpoint", checkpoint, "--json", "--logger", "csv"]
    assert erpo_main(args) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    files = {p: p.read_bytes() for p in Path(checkpoint).rglob("*") if p.is_file()
             and p.suffix in (".pt", ".csv")}
    assert erpo_main([*args, "--resume"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {**again, "wall_s": None} == {**first, "wall_s": None}
    assert again["frames"] == frames and again["stopped_by"] == stopped_by
    for path, data in files.items():  # the checkpoint, the table and the logs as they were
        assert path.read_bytes() == data, path


def _lock_script():
    path = Path(__file__).parents[1] / "scripts" / "checkpoint_faults.py"
    spec = importlib.util.spec_from_file_location("checkpoint_faults", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.xdist_group("checkpoint_faults")
@pytest.mark.parametrize("case", ["fresh", "stale", "released"])
def test_processes_released_together_take_a_lock_once(tmp_path, case):
    """Four processes, a barrier, 30 trials: exactly one wins each (with the holder releasing
    it as the others take it, at most one)."""
    counts = _lock_script().lock_trials(30, 4, case, tmp_path / "dir")
    assert sum(counts.values()) == 30
    assert set(counts) <= ({0, 1} if case == "released" else {1}), counts


def _hold_then_fork(directory: str, child_pid) -> None:
    lock = DirectoryLock(directory)  # noqa: F841  held until this process is killed
    child = _FORK.Process(target=time.sleep, args=(60,))
    child.start()
    child_pid.value = child.pid
    time.sleep(60)


@pytest.mark.xdist_group("checkpoint_faults")
def test_a_killed_owners_lock_is_taken_over_and_its_children_never_hold_it(tmp_path):
    child_pid = _FORK.Value("i", 0)
    owner = _FORK.Process(target=_hold_then_fork, args=(str(tmp_path), child_pid))
    owner.start()
    deadline = time.monotonic() + 30
    while child_pid.value == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        with pytest.raises(CheckpointError, match=rf"in use by a live run \(pid {owner.pid}\)"):
            DirectoryLock(tmp_path)
        owner.kill()
        os.waitpid(owner.pid, 0)  # not join: the child holds the owner's sentinel pipe
        # the owner's child (a collector worker, say) lives on, and does not hold the lock
        os.kill(child_pid.value, 0)
        lock = DirectoryLock(tmp_path)
        assert lock.path.read_text() == str(os.getpid())
        lock.release()
    finally:
        owner.kill()
        with contextlib.suppress(ProcessLookupError):
            os.kill(child_pid.value, signal.SIGKILL)
    # an empty lock file that no process holds (its owner killed before writing): taken
    (tmp_path / ".lock").write_text("")
    with DirectoryLock(tmp_path) as lock:
        assert lock.held
    assert not (tmp_path / ".lock").exists()


@pytest.mark.xdist_group("checkpoint_faults")
def test_a_second_bench_run_on_an_out_in_use_is_refused(tmp_path, capsys):
    from erpo_torchrl.benchmark.commands import run_main

    out = tmp_path / "bench"
    with _held_by_another_process(out) as holder:
        assert run_main(["--families", "FrozenLake", "--levels", "1", "--algos", "erpo",
                         "--seeds", "0", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"erpo bench run: {out} is in use by a live run (pid {holder.pid}): "
                       "wait for it, or give another directory."]
    assert not (out / "results.jsonl").exists()
