"""Faults a user's long runs meet: a run killed and resumed, signals, corrupted or planted
checkpoint files, runs that share a directory."""

import json
import os
import pickle
import signal
import subprocess
import sys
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
FRAMES = 300_000  # long enough to be stopped mid-run (after 50,000 frames): about 5 s here
ERPO = str(Path(sys.executable).with_name("erpo"))


def _train(args, capsys):
    assert erpo_main(["train", *args, "--json", "--logger", "none"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The table of the run that nothing stops."""
    from erpo_torchrl.options import default_config
    from erpo_torchrl.run import adapt

    config = default_config("FrozenLake").replace(total_frames=FRAMES)
    return adapt(LEVEL, config=config)["table_sha256"]


def _stop_mid_run(tmp_path, how: int) -> subprocess.Popen:
    """Starts ``erpo train`` with a checkpoint directory and sends ``how`` once it has saved at
    least 50,000 frames."""
    checkpoint = tmp_path / "ckpt"
    run = subprocess.Popen([ERPO, "train", LEVEL, "--total-frames", str(FRAMES), "--checkpoint",
                            str(checkpoint), "--json"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and run.poll() is None:
        try:
            frames = checkpoint_frames(checkpoint)
        except CheckpointError:  # a reader racing the rename sees the old or the new file
            frames = None
        if frames is not None and frames >= 50_000:
            break
        time.sleep(0.02)
    assert run.poll() is None, "the run ended before it could be stopped"
    run.send_signal(how)
    run.wait(timeout=60)
    return run


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_a_run_stopped_mid_way_and_resumed_ends_with_the_uninterrupted_table(
        tmp_path, capsys, uninterrupted, how):
    run = _stop_mid_run(tmp_path, how)
    err = run.stderr.read()
    saved = checkpoint_frames(tmp_path / "ckpt")
    assert 50_000 <= saved < FRAMES
    if how == signal.SIGKILL:
        assert run.returncode == -signal.SIGKILL
    else:  # one line, where the checkpoint is and how to go on; no traceback
        assert run.returncode == 128 + signal.SIGTERM, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert f"stopped by SIGTERM at {saved} frames" in err and "--resume" in err
    resumed = _train([LEVEL, "--total-frames", str(FRAMES), "--checkpoint",
                      str(tmp_path / "ckpt"), "--resume"], capsys)
    assert resumed["frames"] >= FRAMES and resumed["table_sha256"] == uninterrupted
    assert checkpoint_frames(tmp_path / "ckpt") == resumed["frames"]


def test_a_checkpoint_directory_is_never_reused_without_resume(tmp_path, capsys):
    checkpoint = str(tmp_path / "ckpt")
    first = _train([LEVEL, "--total-frames", "3000", "--checkpoint", checkpoint], capsys)
    assert (tmp_path / "ckpt" / "policy.pt").is_file() and first["frames"] == 3000
    assert erpo_main(["train", LEVEL, "--total-frames", "3000", "--checkpoint", checkpoint]) == 2
    err = capsys.readouterr().err
    assert f"{checkpoint} holds the checkpoint of a run at 3000 frames: continue it with " \
           "--resume" in err
    assert erpo_main(["train", LEVEL, "--resume"]) == 2
    assert "--resume continues the run of a checkpoint: give its directory" in \
        capsys.readouterr().err
    assert erpo_main(["train", LEVEL, "--checkpoint", str(tmp_path / "none"), "--resume"]) == 2
    assert "no checkpoint in" in capsys.readouterr().err
    # a resumed run with other settings is another run: refused, naming what differs
    assert erpo_main(["train", LEVEL, "--total-frames", "6000", "--checkpoint", checkpoint,
                      "--resume", "--alpha", "2"]) == 2
    assert "is the checkpoint of another run (config.alpha: saved 3.0, now 2.0)" in \
        capsys.readouterr().err
    assert erpo_main(["train", "erpo/FrozenLake-L1-v0", "--checkpoint", checkpoint,
                      "--resume"]) == 2
    assert "env: saved 'erpo/FrozenLake-L2-v0', now 'erpo/FrozenLake-L1-v0'" in \
        capsys.readouterr().err
    # a longer budget continues it
    more = _train([LEVEL, "--total-frames", "6000", "--checkpoint", checkpoint, "--resume"],
                  capsys)
    assert more["frames"] == 6000 and more["updates"] > first["updates"]


def test_a_directory_in_use_by_a_live_run_is_refused(tmp_path, capsys):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "ckpt").mkdir()
        (tmp_path / "ckpt" / ".lock").write_text(str(live.pid))
        assert erpo_main(["train", LEVEL, "--checkpoint", str(tmp_path / "ckpt")]) == 2
        assert f"is in use by a live run (pid {live.pid})" in capsys.readouterr().err
    finally:
        live.kill()
        live.wait()
    # the owner is gone (killed): its lock is taken over
    lock = DirectoryLock(tmp_path / "ckpt")
    assert lock.path.read_text() == str(os.getpid())
    lock.release()


def test_two_runs_in_one_log_dir_get_their_own_directories(tmp_path):
    runs = [subprocess.Popen([ERPO, "train", LEVEL, "--total-frames", "30000", "--log-dir",
                              str(tmp_path / "runs"), "--json"], stdout=subprocess.PIPE,
                             text=True) for _ in range(2)]
    results = [json.loads(run.communicate(timeout=120)[0].strip().splitlines()[-1])
               for run in runs]
    dirs = sorted(Path(r["policy_path"]).parent.name for r in results)
    assert dirs == ["erpo_FrozenLake_L2_seed0", "erpo_FrozenLake_L2_seed0-2"]
    for name in dirs:  # each its own rows, in order, under a header
        rows = (tmp_path / "runs" / name / "scalars" / "w.csv").read_text().splitlines()
        steps = [int(row.split(",")[0]) for row in rows[1:]]
        assert rows[0] == "step,value" and steps == sorted(steps) == list(range(300, 30_001, 300))


class _Planted:
    """Unpickling this writes a file: the proof that a load ran code."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _saved_run(tmp_path, frames=3_000):
    from erpo_torchrl.builders import EnvMaker
    from erpo_torchrl.options import default_config
    from erpo_torchrl.run import build_run

    config = default_config("FrozenLake").replace(total_frames=frames)
    return lambda **kw: build_run(EnvMaker.for_level(LEVEL, num_envs=config.num_envs),
                                  config=config, checkpoint_path=tmp_path / "ckpt", **kw)


def test_corrupted_planted_and_foreign_checkpoints_are_refused_and_nothing_is_loaded(tmp_path):
    make = _saved_run(tmp_path)
    make().train()
    path = tmp_path / "ckpt" / CHECKPOINT_FILE
    good = path.read_bytes()
    content = torch.load(path, weights_only=True)
    marker = tmp_path / "ran"
    cases = {
        "truncated": lambda: path.write_bytes(good[: len(good) // 2]),
        "garbage": lambda: path.write_bytes(os.urandom(4096)),
        "empty": lambda: path.write_bytes(b""),
        "planted pickle": lambda: path.write_bytes(
            pickle.dumps({"loss": _Planted(str(marker))}, protocol=2)),
        "planted in torch.save": lambda: torch.save({**content, "run": _Planted(str(marker))},
                                                    path),
        "other format": lambda: torch.save({**content, "format": "something"}, path),
        "other version": lambda: torch.save({**content, "version": 99}, path),
        "other table": lambda: torch.save({**content, "run": {**content["run"],
                                                              "table": [16, 4]}}, path),
    }
    messages = {
        "truncated": "is not a readable checkpoint", "garbage": "is not a readable checkpoint",
        "empty": "is not a readable checkpoint", "planted pickle": "is not a readable checkpoint",
        "planted in torch.save": "is not a readable checkpoint",
        "other format": "is not a checkpoint of format 'erpo-torchrl-checkpoint'",
        "other version": "is a checkpoint of version 99; this version of erpo-torchrl reads "
                         "version 1",
        "other table": r"of another run \(table: saved \[16, 4\], now \[100, 4\]\)",
    }
    for name, write in cases.items():
        write()
        with pytest.raises(CheckpointError, match=messages[name]) as caught:
            make(resume=True)
        assert str(path.parent) in str(caught.value), name
    assert not marker.exists()
    # a tensor of another shape inside: refused, and the run is left as it was built
    path.unlink()
    fresh = make()  # no checkpoint there: a fresh run
    fresh.lock.release()
    before = {k: v.clone() if isinstance(v, torch.Tensor) else v
              for k, v in fresh.loss.state_dict().items()}
    torch.save({**content, "loss": {**content["loss"],
                                    "actor_network.pi_new": torch.zeros(3, 3)}}, path)
    with pytest.raises(CheckpointError, match="does not fit this run"):
        fresh.trainer.load_from_file(tmp_path / "ckpt")
    after = fresh.loss.state_dict()
    assert all(torch.equal(before[k], after[k]) if isinstance(before[k], torch.Tensor)
               else before[k] == after[k] for k in before)
    assert fresh.trainer.collected_frames == 0


@pytest.mark.parametrize("variant", ["default", "episode"])
def test_a_run_split_in_two_by_its_checkpoint_equals_the_whole(tmp_path, variant):
    """The paper's episode credit carries unfinished episodes over: the checkpoint holds them."""
    from erpo_torchrl.options import default_config, preset
    from erpo_torchrl.run import adapt

    config = default_config("FrozenLake").replace(**(preset(variant) if variant != "default"
                                                    else {}))
    whole = adapt(LEVEL, config=config.replace(total_frames=60_000))
    adapt(LEVEL, config=config.replace(total_frames=30_000), checkpoint_path=tmp_path / "c")
    resumed = adapt(LEVEL, config=config.replace(total_frames=60_000),
                    checkpoint_path=tmp_path / "c", resume=True)
    assert resumed["table_sha256"] == whole["table_sha256"]
    assert resumed["updates"] == whole["updates"]
    assert resumed["frames_to_converge"] == whole["frames_to_converge"]


_DYING = '''
import os
import signal

import gymnasium as gym
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv


class DyingLake(gym.Env):
    """A lake with no model whose copies in other processes than the run's die: when made
    (AT=0), or after AT steps."""

    def __init__(self):
        self._lake = FrozenLakeEnv(is_slippery=False)
        self.observation_space, self.action_space = (self._lake.observation_space,
                                                     self._lake.action_space)
        self._steps = 0
        self._die_if_a_worker(0)

    def _die_if_a_worker(self, at):
        if int(os.environ["AT"]) == at and int(os.environ["OWNER_PID"]) != os.getpid():
            os.kill(os.getpid(), signal.SIGKILL)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._lake.reset(seed=seed)

    def step(self, action):
        self._steps += 1
        self._die_if_a_worker(self._steps)
        return self._lake.step(action)


gym.register("DyingLake-v0", entry_point=DyingLake, max_episode_steps=100)
'''


@pytest.mark.parametrize(("at", "message"), [
    (0, "a collector worker died while starting: Worker 0 failed to initialize"),
    (100, r"collector worker \d \(exit code -9\).* died mid-run; the run stopped at \d+ frames"),
])
def test_a_dead_worker_stops_the_run_with_its_name_within_seconds(tmp_path, at, message):
    import numpy as np

    (tmp_path / "dying.py").write_text(_DYING)
    np.save(tmp_path / "uniform.npy", np.full((16, 4), 0.25))
    script = (f"export OWNER_PID=$$ AT={at}; exec {ERPO} train dying:DyingLake-v0 --base-policy "
              "uniform.npy --num-workers 2 --total-frames 600000 --log-dir runs")
    start = time.monotonic()
    done = subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                          timeout=180)
    assert done.returncode == 1, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    import re

    assert re.search(message, done.stderr), done.stderr
    assert time.monotonic() - start < 90  # start-up and the few batches before the death


def test_bad_inputs_are_refused_before_any_work_naming_them(tmp_path, capsys, monkeypatch):
    # a 1000x1000 lake takes about 1.5 GB with its toy-text P: over a budget of 0.5 GiB
    monkeypatch.setenv("ERPO_MODEL_MEMORY_GIB", "0.5")
    lake = tmp_path / "huge.txt"
    lake.write_text("S" + "F" * 999 + "\n" + ("F" * 1000 + "\n") * 998 + "F" * 999 + "G\n")
    (tmp_path / "larger.txt").write_bytes(("F" * 100_000 + "\n").encode() * 170)
    (tmp_path / "binary.txt").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    cases = [
        (["--layout", str(lake)], f"{lake}:269: the layout has more than 268435 cells (269 rows "
                                  "of 1000 so far): its exact model would take more than the "
                                  "memory budget of 0.5 GiB; set ERPO_MODEL_MEMORY_GIB to raise it"),
        (["--layout", str(tmp_path / "larger.txt")], "bytes is not a layout (at most 16777216"),
        (["--layout", str(tmp_path / "binary.txt")], "binary.txt: not a text layout (byte 0 is "
                                                     "not UTF-8)"),
        (["--total-frames", "1"], "total_frames=1 is less than one batch (frames_per_batch=300)"),
        (["--frames-per-batch", "0"], "frames_per_batch must be a positive integer, got 0"),
    ]
    for extra, message in cases:
        start = time.monotonic()
        env = "erpo/FrozenLake" if "--layout" in extra else "erpo/FrozenLake-L1-v0"
        assert erpo_main(["train", env, *extra, "--logger", "none",
                          "--log-dir", str(tmp_path / "runs")]) == 2, extra
        assert message in capsys.readouterr().err, extra
        assert time.monotonic() - start < 10, extra  # refused before any model is built
    for seed in ("-1", str(2**64), "x"):
        with pytest.raises(SystemExit):
            erpo_main(["train", "erpo/FrozenLake-L1-v0", "--seed", seed])
        assert f"argument --seed: must be an integer in [0, 2**63), got '{seed}'" in \
            capsys.readouterr().err
    assert erpo_main(["train", "erpo/FrozenLak-L2-v0"]) == 2
    assert "unknown environment id 'erpo/FrozenLak-L2-v0'; did you mean erpo/FrozenLake-L2-v0" \
        in capsys.readouterr().err


def test_a_second_run_on_the_directory_of_a_live_one_is_refused(tmp_path, capsys):
    checkpoint = tmp_path / "ckpt"
    first = subprocess.Popen([ERPO, "train", LEVEL, "--total-frames", str(FRAMES),
                              "--checkpoint", str(checkpoint)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (checkpoint / ".lock").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert first.poll() is None
        assert erpo_main(["train", LEVEL, "--checkpoint", str(checkpoint), "--resume"]) == 2
        assert f"is in use by a live run (pid {first.pid})" in capsys.readouterr().err
    finally:
        first.kill()
        first.wait()


def test_no_file_the_project_loads_runs_a_planted_pickle(tmp_path, capsys):
    """Each loader, given a file whose unpickling would write a marker: refused, nothing run."""
    import zipfile

    from erpo_torchrl.export import is_actor_file
    from erpo_torchrl.modules.sb3_file import is_sb3_file
    from erpo_torchrl.modules.torchrl_file import is_torchrl_policy_file
    from erpo_torchrl.tabular import load_table

    marker = tmp_path / "ran"
    planted = _Planted(str(marker))
    files = {
        "raw.pt": lambda p: p.write_bytes(pickle.dumps(planted, protocol=2)),
        "in_torch_save.pt": lambda p: torch.save({"policy": planted, "state_dict": planted,
                                                  "kind": "q-value", "format": planted}, p),
        "table.npy": lambda p: p.write_bytes(pickle.dumps(planted, protocol=2)),
        "model.zip": lambda p: zipfile.ZipFile(p, "w").writestr("policy.pth",
                                                                pickle.dumps(planted)),
    }
    for name, write in files.items():
        path = tmp_path / name
        write(path)
        assert not is_actor_file(path) and not is_torchrl_policy_file(path)
        assert not is_sb3_file(path) or name == "model.zip"
        with pytest.raises(ValueError):
            load_table(path, n_states=16, n_actions=4)
        # as a base policy, a policy to evaluate, a checkpoint and a layout
        assert erpo_main(["train", "FrozenLake-v1", "--base-policy", str(path),
                          "--logger", "none", "--log-dir", str(tmp_path / "runs")]) in (1, 2)
        assert erpo_main(["eval", "FrozenLake-v1", "--policy", str(path)]) == 2
        (tmp_path / "ckpt").mkdir(exist_ok=True)
        (tmp_path / "ckpt" / CHECKPOINT_FILE).write_bytes(path.read_bytes())
        assert erpo_main(["train", LEVEL, "--checkpoint", str(tmp_path / "ckpt"),
                          "--resume"]) == 2
        assert erpo_main(["train", "erpo/FrozenLake", "--layout", str(path)]) == 2
        capsys.readouterr()
    assert not marker.exists()


def test_a_run_that_cannot_be_built_leaves_its_directory_unclaimed(tmp_path):
    from erpo_torchrl.builders import EnvMaker
    from erpo_torchrl.run import build_run

    (tmp_path / "bad.npy").write_bytes(b"not a table")
    with pytest.raises(ValueError, match="bad.npy is not a policy table"):
        build_run(EnvMaker.for_level(LEVEL, num_envs=30), pi_star=tmp_path / "bad.npy",
                  checkpoint_path=tmp_path / "ckpt")
    assert not (tmp_path / "ckpt" / ".lock").exists()
