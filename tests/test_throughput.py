"""The speed benchmarks of ERPO itself (``erpo bench throughput``, ``erpo bench checkpoint``): their
fields, their ratios, their checks and their command lines (never their timings)."""

import json
import math

import pytest
import torch

from erpo_torchrl.benchmark import checkpoint
from erpo_torchrl.benchmark.throughput import TARGETS, main, throughput

ENV = "erpo/FrozenLake-L1-v0"
RATES = ("raw_gym_fps", "gym_collector_fps", "tabular_collector_fps", "erpo_loop_fps")
CASES = ("raw_gym", "gym_collector", "tabular_collector", "erpo_loop")
# Tiny budgets: these tests check what the benchmark reports, not how fast anything is.
TINY = dict(seconds_per_case=0.2, num_envs=64, steps_per_batch=20, warmup_batches=1, num_threads=1)


@pytest.fixture(scope="module")
def result():
    return throughput(ENV, **TINY)


def _check_consistent(result: dict, num_envs: int, steps_per_batch: int, threads: int) -> None:
    assert result["env"] == ENV and result["num_envs"] == num_envs
    for name in RATES:
        assert math.isfinite(result[name]) and result[name] > 0, name
    for case in CASES:
        assert result["frames"][case] > 0 and result["seconds"][case] > 0, case
    # every rate is exactly the frames counted over the seconds timed
    for case, name in zip(CASES, RATES):
        assert result[name] == pytest.approx(result["frames"][case] / result["seconds"][case])
    assert result["speedup"] == pytest.approx(
        result["tabular_collector_fps"] / result["gym_collector_fps"], rel=1e-12)
    assert result["tabular_vs_raw_gym"] == pytest.approx(
        result["tabular_collector_fps"] / result["raw_gym_fps"], rel=1e-12)
    assert result["erpo_vs_gym_collector"] == pytest.approx(
        result["erpo_loop_fps"] / result["gym_collector_fps"], rel=1e-12)
    assert 0 < result["update_share"] < 1 and 0 <= result["weight_sync_share"] < 1
    assert result["update_share"] + result["weight_sync_share"] < 1
    # collector cases count whole batches
    frames_per_batch = num_envs * steps_per_batch
    assert result["settings"]["frames_per_batch"] == frames_per_batch
    assert result["frames"]["tabular_collector"] % frames_per_batch == 0
    assert result["frames"]["erpo_loop"] == result["erpo_batches"] * frames_per_batch
    assert result["frames"]["gym_collector"] % result["settings"]["gym_frames_per_batch"] == 0
    assert result["torch_threads"] == threads
    assert set(result["targets"]) == set(TARGETS) == set(result["targets_met"])


def test_throughput_reports_every_case_with_consistent_ratios(result):
    _check_consistent(result, num_envs=64, steps_per_batch=20, threads=1)
    assert result["settings"]["categorical_encoding"] is True
    assert result["settings"]["seconds_per_case"] == 0.2


def test_erpo_loss_runs_on_every_batch(result):
    # the loss is called on every timed batch; the default credit updates the table on every
    # one (the episode credit only on those that complete episodes_per_batch episodes), so w,
    # which drops by the family's nu at every update (warm-up included), says how many ran
    assert result["settings"]["loss"]["credit"] == "model"
    assert result["erpo_updates"] == result["erpo_batches"] >= 1
    nu, w0 = result["settings"]["loss"]["nu"], result["settings"]["w"]
    warmup = result["settings"]["warmup_batches"]
    most = max(w0 - nu * result["erpo_updates"], 0.0)
    least = max(w0 - nu * (result["erpo_updates"] + warmup), 0.0)
    assert least - 1e-5 <= result["erpo_final_w"] <= most + 1e-5


def test_thread_count_and_random_state_are_restored():
    threads = torch.get_num_threads()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    throughput(ENV, seconds_per_case=0.05, num_envs=8, steps_per_batch=10, warmup_batches=0)
    assert torch.get_num_threads() == threads
    assert torch.equal(torch.rand(3), expected)


def test_main_json_is_the_last_line(capsys):
    threads = torch.get_num_threads()
    assert main(["--json", "--env", ENV, "--num-envs", "32", "--seconds", "0.1",
                 "--steps-per-batch", "10"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("speedup (c)/(b)") for line in out)  # the table comes first
    result = json.loads(out[-1])
    _check_consistent(result, num_envs=32, steps_per_batch=10, threads=threads)  # torch's own
    assert result["settings"]["seconds_per_case"] == 0.1


def test_main_runs_with_the_threads_asked_for_and_restores_them(capsys):
    threads = torch.get_num_threads()
    asked = 1 if threads > 1 else 2
    assert main(["--json", "--num-envs", "8", "--seconds", "0.05", "--steps-per-batch", "10",
                 "--num-threads", str(asked)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    _check_consistent(result, num_envs=8, steps_per_batch=10, threads=asked)
    assert torch.get_num_threads() == threads


def test_main_without_json_prints_only_the_table(capsys):
    assert main(["--num-envs", "8", "--seconds", "0.05", "--steps-per-batch", "10",
                 "--one-hot"]) == 0
    out = capsys.readouterr().out
    assert "one-hot encoding" in out and "update share of (d)" in out
    assert not out.strip().splitlines()[-1].startswith("{")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "erpo/Nope-v0"], "unknown environment id 'erpo/Nope-v0'"),
        (["--num-envs", "0"], "num_envs must be an integer >= 1, got 0"),
        (["--seconds", "-1"], "seconds_per_case must be a positive number, got -1.0"),
        (["--num-threads", "0"], "num_threads must be an integer >= 1, got 0"),
    ],
)
def test_main_reports_bad_arguments(capsys, argv, message):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_the_checkpoint_cost_compares_runs_that_end_with_one_table(capsys, monkeypatch):
    threads = torch.get_num_threads()
    assert checkpoint.main(["--env", ENV, "--total-frames", "6000", "--repeats", "1",
                            "--num-threads", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["env"] == ENV and result["total_frames"] == 6000 and result["repeats"] == 1
    assert result["ratio"] == pytest.approx(result["with_s"] / result["without_s"])
    assert torch.get_num_threads() == threads
    # a checkpoint that changed the run would make the ratio meaningless: refused
    tables = iter(["a", "b"])
    monkeypatch.setattr(checkpoint, "adapt", lambda *a, **k: {"table_sha256": next(tables)})
    with pytest.raises(RuntimeError, match="ended with 2 tables"):
        checkpoint.checkpoint_cost(ENV, total_frames=6000, repeats=1)
