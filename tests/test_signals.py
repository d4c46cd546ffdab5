"""SIGINT and SIGTERM at any moment of ``erpo train``, from its first line (while torch is still
being imported) to the middle of a run with a checkpoint: one line, exit ``128 + signal``, no
traceback; and after a second signal, a line that is true to what was saved."""

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from erpo_torchrl.trainers.checkpoint import checkpoint_frames

ERPO = str(Path(sys.executable).with_name("erpo"))
LEVEL = "erpo/FrozenLake-L2-v0"

# the system tier (scripts/test.sh --system; .ci/run runs both tiers)
pytestmark = [pytest.mark.system, pytest.mark.xdist_group("signals")]


def _start(tmp_path, *extra) -> subprocess.Popen:
    return subprocess.Popen(
        [ERPO, "train", LEVEL, "--total-frames", "3000000", "--logger", "none", *extra],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # a test run in the background may inherit SIGINT ignored; a user's shell does not
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


# moments after the start: during the imports of torch and TorchRL (0.3-2 s here), while the
# run is built, and mid-run
@pytest.mark.parametrize(("signum", "after_s"), [(signal.SIGINT, 0.3), (signal.SIGTERM, 0.8),
                                                (signal.SIGINT, 1.6), (signal.SIGTERM, 3.0)])
def test_a_signal_at_any_moment_ends_the_command_with_one_line(tmp_path, after_s, signum):
    process = _start(tmp_path, "--checkpoint", str(tmp_path / "ckpt"))
    time.sleep(after_s)
    process.send_signal(signum)
    _, err = process.communicate(timeout=60)
    name = signal.Signals(signum).name
    assert process.returncode == 128 + signum, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert re.match(rf"erpo( train)?: (interrupted|stopped) (\({name}\)|by {name})", err), err


def test_after_a_second_sigint_the_line_names_the_checkpoint_that_was_saved(tmp_path):
    checkpoint = tmp_path / "ckpt"
    process = _start(tmp_path, "--checkpoint", str(checkpoint))
    deadline = time.monotonic() + 60
    while checkpoint_frames_or_none(checkpoint) is None and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    process.send_signal(signal.SIGINT)  # at once: the run has no time to finish its batch
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    frames = checkpoint_frames(checkpoint)
    assert frames is not None and frames > 0
    assert (f"the last checkpoint ({frames} frames) in {checkpoint} is intact" in err
            or f"stopped by SIGINT at {frames} frames" in err), err
    assert "nothing was saved" not in err


def checkpoint_frames_or_none(directory: Path):
    """The frames of the checkpoint in ``directory``, ``None`` while it has none (or is being
    written for the first time)."""
    try:
        return checkpoint_frames(directory)
    except Exception:  # noqa: BLE001  a first save under way
        return None
