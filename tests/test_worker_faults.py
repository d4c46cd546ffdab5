"""A dead collector worker never hangs a run: a sample of the faults of
``scripts/kill_workers.py`` (which kills workers at random moments), each bounded so that a hang
fails the test instead of blocking the suite."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.builders import EnvMaker, WorkerError
from erpo_torchrl.options import default_config
from erpo_torchrl.run import build_run

sys.path.insert(0, str(Path(__file__).parents[1] / "scripts"))
from kill_workers import children, cmdline  # noqa: E402

from helpers import bounded  # noqa: E402

# the system tier (scripts/test.sh --system; .ci/run runs both tiers)
pytestmark = pytest.mark.system

LEVEL = "erpo/FrozenLake-L2-v0"
ERPO = str(Path(sys.executable).with_name("erpo"))


@pytest.mark.xdist_group("workers")
def test_a_worker_killed_during_a_table_push_stops_the_run_within_seconds():
    # the death TorchRL's push cannot see: the worker is gone before the push's instruction
    # reaches it, and the push waits for its acknowledgement with no timeout
    config = default_config("FrozenLake").replace(total_frames=10_000_000)
    with bounded(120):
        run = build_run(EnvMaker.for_level(LEVEL, num_envs=config.num_envs), seed=0,
                        config=config, num_workers=2)
        collector, pushes, killed = run.collector, [], []
        push = collector.update_policy_weights_

        def dying_push(*args, **kwargs):
            pushes.append(len(pushes))
            if len(pushes) == 3:
                os.kill(collector.procs[1].pid, signal.SIGKILL)
                collector.procs[1].join(timeout=5)
                killed.append(time.monotonic())
            return push(*args, **kwargs)

        collector.update_policy_weights_ = dying_push
        with pytest.raises(WorkerError, match=r"^collector worker 1 \(exit code -9\) died mid-run;"
                                              r" the run stopped at \d+ frames\.$"):
            run.train()
    assert time.monotonic() - killed[0] < 10
    assert all(not proc.is_alive() for proc in collector.procs)  # the other one was stopped


@pytest.mark.xdist_group("workers")
def test_a_killed_resource_tracker_stops_the_run_with_one_line(tmp_path):
    run = subprocess.Popen([ERPO, "train", LEVEL, "--num-workers", "2", "--total-frames",
                            "10000000", "--log-dir", str(tmp_path), "--no-progress"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while len(procs := children(run.pid)) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)  # the tracker and the two workers
        tracker = [pid for pid in procs if "resource_tracker" in cmdline(pid)]
        assert tracker, [cmdline(pid) for pid in procs]
        time.sleep(2)
        os.kill(tracker[0], signal.SIGKILL)
        killed = time.monotonic()
        _, err = run.communicate(timeout=30)
        took = time.monotonic() - killed
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    lines = err.strip().splitlines()
    assert run.returncode == 1 and len(lines) == 1, err[-3000:]
    # where the kill lands decides which of the three lines is right: mid-run, while a worker
    # starts, or while the run's thread waits inside TorchRL's weight-sync setup
    tracker_died = r"resource tracker \(pid \d+, exit code (-9|\?)\)"
    assert re.match(rf"erpo train: (collector {tracker_died} died mid-run"
                    rf"|a collector worker died while starting: the multiprocessing {tracker_died}"
                    rf"|collector {tracker_died} died while the run waited inside TorchRL's "
                    r"weight-sync setup, which cannot be interrupted; the process ended)",
                    lines[0]), lines[0]
    assert took < 10


# a Ray worker killed before the run's first table push: the run's thread then waits inside
# gloo's connection setup, which no signal interrupts; the watch ends the process with the line
_RAY_STUCK = '''
import os, signal
from torchrl.collectors.distributed import RayCollector
import ray
from erpo_torchrl.builders import EnvMaker
from erpo_torchrl.compat import apply_patches
from erpo_torchrl.options import default_config
from erpo_torchrl.run import build_run
from erpo_torchrl.watchdog import exit_when_stuck

apply_patches()
exit_when_stuck(lambda dead: f"ended: {dead} died")
config = default_config("FrozenLake").replace(total_frames=10_000_000)
run = build_run(EnvMaker.for_level("erpo/FrozenLake-L2-v0", num_envs=config.num_envs), seed=0,
                config=config, num_workers=2, collector_cls=RayCollector)
pid = ray.get(run.collector.remote_collectors[1].__ray_call__.remote(lambda self: os.getpid()))
os.kill(pid, signal.SIGKILL)
print("killed", flush=True)
run.train()
'''


@pytest.mark.xdist_group("workers")
def test_a_ray_worker_killed_before_the_first_push_ends_the_process_with_one_line():
    pytest.importorskip("ray")
    run = subprocess.Popen([sys.executable, "-c", _RAY_STUCK], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    assert "killed" in out
    assert run.returncode == 1, err[-3000:]
    assert re.search(r"^ended: Ray worker 1 \((pid \d+, )?gone\) died$", err, re.M), err[-3000:]
    assert "Traceback" not in err, err[-3000:]
