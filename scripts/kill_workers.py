"""Kills a worker of a live ``erpo train`` run at random moments and checks how the run ends.

    python scripts/kill_workers.py                      # 20 multiprocess kills, 5 Ray, 1 tracker
    python scripts/kill_workers.py --kills 3 --ray-kills 0 --tracker-kills 1

Each trial starts ``erpo train LEVEL --num-workers 2 --total-frames FRAMES --checkpoint DIR``
(or, for Ray, ``--collector ray --workers 2``) in its own session and kills one of its workers
with SIGKILL at a random moment: a quarter of the kills (``--at-start``) within
``--start-spread`` seconds of the workers' processes appearing (while they start up), the rest
within ``--spread`` seconds of the run's first checkpoint (mid-batch, or during a table push).
A tracker trial kills the multiprocessing resource tracker instead. A trial passes when the run
ends within ``--within`` seconds of the kill with exit code 1 and one line on stderr (no
traceback) that names the dead process and its exit code. A run that outlives the limit by
``--grace`` seconds is a hang: its whole session is killed. A summary table is printed at the
end; the exit code is 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ERPO = str(Path(sys.executable).with_name("erpo"))
# the one line of a death: the process, its exit code where known, and how the run stopped
DEATH = re.compile(r"^erpo train: (a (Ray )?collector worker died while starting: .*(exit code|pid)"
                   r"|collector (.*worker \d+|resource tracker) \(.*\).* died (mid-run|while the "
                   r"run waited inside TorchRL's weight-sync setup))")


@dataclass
class Trial:
    """One kill and how the run ended."""

    kind: str
    target: str
    delay: float
    phase: str = ""
    after_kill: float | None = None
    code: int | None = None
    lines: int = 0
    message: str = ""
    verdict: str = ""
    stderr: str = ""  # all of it, shown for a failed trial


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (read from ``/proc``)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found.append(int(entry))
    return found


def descendants(pid: int) -> list[int]:
    """Every process below ``pid``."""
    out, todo = [], [pid]
    while todo:
        for child in children(todo.pop()):
            out.append(child)
            todo.append(child)
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def targets(run: subprocess.Popen, kind: str) -> list[int]:
    """The processes of ``run`` that a trial of ``kind`` may kill: its two collector workers, or
    its resource tracker."""
    if kind == "ray":  # the workers' actors run below the raylet the run started
        return [p for p in descendants(run.pid)
                if cmdline(p).startswith("ray::WorkerTabularCollector")]
    procs = children(run.pid)
    if kind == "tracker":
        return [p for p in procs if "resource_tracker" in cmdline(p)]
    return [p for p in procs if "spawn_main" in cmdline(p) or "forkserver" in cmdline(p)]


def run_trial(kind: str, args: argparse.Namespace, rng: random.Random, log_dir: Path) -> Trial:
    """Starts a run, kills one of its processes and returns how the run ended."""
    checkpoint = log_dir / "checkpoint"
    command = [ERPO, "train", args.level, "--total-frames", str(args.total_frames), "--seed",
               str(rng.randrange(1000)), "--log-dir", str(log_dir), "--no-progress",
               "--checkpoint", str(checkpoint)]
    command += (["--collector", "ray", "--workers", "2"] if kind == "ray"
                else ["--num-workers", "2"])
    stderr = tempfile.TemporaryFile()
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr,
                           start_new_session=True)
    # a quarter of the kills land while the workers start, the rest once the run collects
    # (its first checkpoint is written), at a random moment of its batches and table pushes
    at_start = rng.random() < args.at_start
    trial = Trial(kind, "", rng.uniform(0, args.start_spread if at_start else args.spread),
                  "start" if at_start else "mid-run")
    try:
        wanted = 1 if kind == "tracker" else 2
        deadline = time.monotonic() + args.start_limit
        while (len(found := targets(run, kind)) < wanted
               or not (at_start or (checkpoint / "checkpoint.pt").exists())) and run.poll() is None:
            if time.monotonic() > deadline:
                trial.verdict = "no workers"
                return trial
            time.sleep(0.05)
        time.sleep(trial.delay)
        found = targets(run, kind) or found
        if run.poll() is not None:
            trial.verdict = "ended first"
            return trial
        victim = rng.choice(found)
        trial.target = ("tracker" if kind == "tracker" else
                        f"worker {sorted(found).index(victim)}")
        os.kill(victim, signal.SIGKILL)
        killed = time.monotonic()
        try:
            trial.code = run.wait(timeout=args.within + args.grace)
            trial.after_kill = time.monotonic() - killed
        except subprocess.TimeoutExpired:
            trial.verdict = f"HANG (>{args.within + args.grace:g} s)"
            return trial
        stderr.seek(0)
        lines = [line for line in stderr.read().decode(errors="replace").splitlines() if line]
        trial.lines, trial.message = len(lines), lines[-1] if lines else ""
        trial.stderr = "\n".join(lines)
        ok = (trial.code == 1 and len(lines) == 1 and DEATH.search(lines[0])
              and trial.after_kill <= args.within)
        trial.verdict = "ok" if ok else "FAIL"
        return trial
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
        stderr.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--level", default="erpo/FrozenLake-L2-v0")
    parser.add_argument("--total-frames", type=int, default=400_000,
                        help="frames of a run: more than the run reaches before its kill")
    parser.add_argument("--kills", type=int, default=20, help="multiprocess worker kills")
    parser.add_argument("--ray-kills", type=int, default=5, help="Ray worker kills (needs ray)")
    parser.add_argument("--tracker-kills", type=int, default=1, help="resource tracker kills")
    parser.add_argument("--spread", type=float, default=8.0,
                        help="a mid-run kill comes up to this many seconds after the run's first "
                             "checkpoint")
    parser.add_argument("--start-spread", type=float, default=4.0,
                        help="a kill at start comes up to this many seconds after the workers "
                             "appear")
    parser.add_argument("--at-start", type=float, default=0.25,
                        help="the share of the kills that come while the workers start")
    parser.add_argument("--within", type=float, default=10.0, help="seconds a run may take to "
                        "end after the kill")
    parser.add_argument("--grace", type=float, default=20.0, help="seconds more before a run "
                        "is called a hang (and killed)")
    parser.add_argument("--start-limit", type=float, default=120.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    kinds = ["mp"] * args.kills + ["tracker"] * args.tracker_kills
    if args.ray_kills:
        try:
            import ray  # noqa: F401
            kinds += ["ray"] * args.ray_kills
        except ImportError:
            print("ray is not installed: no Ray trials", file=sys.stderr)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # its runs are ended on the way
    log_dir = Path(tempfile.mkdtemp(prefix="kill_workers_"))
    trials = []
    try:
        for i, kind in enumerate(kinds):
            trial = run_trial(kind, args, rng, log_dir / str(i))
            trials.append(trial)
            took = "" if trial.after_kill is None else f"{trial.after_kill:.2f} s"
            print(f"{i:3d} {kind:7s} {trial.target:9s} {trial.phase:7s} +{trial.delay:5.2f} s: "
                  f"{trial.verdict} {took} rc={trial.code} {trial.message[:150]}", flush=True)
            if trial.verdict == "FAIL":
                print("      | " + trial.stderr[-3000:].replace("\n", "\n      | "), flush=True)
    finally:
        shutil.rmtree(log_dir, ignore_errors=True)
    print(f"\n{'kind':15s} {'trials':>6s} {'ok':>4s} {'fail':>4s} {'hang':>4s} "
          f"{'max s after kill':>16s} {'skipped':>7s}")
    for kind, phase in dict.fromkeys((t.kind, t.phase) for t in trials):
        mine = [t for t in trials if (t.kind, t.phase) == (kind, phase)]
        kind = f"{kind}/{phase}"
        ran = [t for t in mine if t.verdict in ("ok", "FAIL") or t.verdict.startswith("HANG")]
        times = [t.after_kill for t in ran if t.after_kill is not None]
        print(f"{kind:15s} {len(mine):6d} {sum(t.verdict == 'ok' for t in mine):4d} "
              f"{sum(t.verdict == 'FAIL' for t in mine):4d} "
              f"{sum(t.verdict.startswith('HANG') for t in mine):4d} "
              f"{max(times) if times else float('nan'):16.2f} {len(mine) - len(ran):7d}")
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())} "
          f"({os.cpu_count()} cores)")
    return 0 if all(t.verdict in ("ok", "ended first") for t in trials) else 1


if __name__ == "__main__":
    sys.exit(main())
