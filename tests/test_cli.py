"""The erpo command line, as a user runs it."""

import json
import subprocess
import sys

import pytest

from erpo_torchrl.cli import main

FIELDS = {"env", "algo", "seed", "frames", "frames_to_converge", "wall_s", "final_return",
          "greedy_return", "optimal_return", "base_return", "converged"}


def test_train_json_reports_exact_returns(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "erpo_torchrl.cli", "train", "erpo/FrozenLake-L1-v0", "--seed", "3",
         "--total-frames", "3000", "--json"],
        capture_output=True, text=True, check=True, timeout=300, cwd=tmp_path,
    )
    # CSV logs by default, one file per metric
    scalars = tmp_path / "runs" / "erpo_FrozenLake_L1_seed3" / "scalars"
    assert (scalars / "fitness_mean.csv").is_file() and (scalars / "eval" / "greedy_return.csv").is_file()
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert FIELDS <= set(result)
    assert result["env"] == "erpo/FrozenLake-L1-v0" and result["algo"] == "erpo"
    assert result["seed"] == 3 and result["frames"] >= 3000
    assert result["optimal_return"] == pytest.approx(0.99**17)  # 18 steps on a 10x10 lake
    assert result["base_return"] == 0.0  # the base policy walks into the new holes
    assert result["converged"] == (
        abs(result["greedy_return"] - result["optimal_return"]) <= 0.01 * result["optimal_return"])


def test_json_output_is_one_line_with_nothing_else_on_stdout(tmp_path):
    """TorchRL logs storage allocations at INFO on stdout (DQN's replay buffer): erpo train keeps
    them off, so that ``--json`` prints one JSON line and nothing else."""
    out = subprocess.run(
        [sys.executable, "-m", "erpo_torchrl.cli", "train", "erpo/FrozenLake-L1-v0", "--algo",
         "dqn", "--total-frames", "2000", "--json", "--logger", "none"],
        capture_output=True, text=True, check=True, timeout=300, cwd=tmp_path,
    )
    lines = out.stdout.splitlines()
    assert len(lines) == 1, lines[:3]
    assert json.loads(lines[0])["algo"] == "dqn"


def test_train_with_worker_processes(tmp_path):
    # a MultiSyncCollector of two workers: its batches carry trajectory ids, which ERPO goes by
    out = subprocess.run(
        [sys.executable, "-m", "erpo_torchrl.cli", "train", "erpo/FrozenLake-L1-v0",
         "--num-workers", "2", "--total-frames", "6000", "--logger", "none", "--json"],
        capture_output=True, text=True, check=True, timeout=300, cwd=tmp_path,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["frames"] >= 6000 and result["updates"] > 0


def test_unknown_env_and_bad_values_are_reported(capsys):
    assert main(["train", "erpo/Nope-v0"]) == 2
    assert "unknown environment id 'erpo/Nope-v0'" in capsys.readouterr().err
    assert main(["train", "erpo/FrozenLake-L1-v0", "--alpha", "-1", "--total-frames", "100"]) == 2
    assert "alpha must be in (0, inf), got -1.0" in capsys.readouterr().err
    assert main(["train", "erpo/FrozenLake-L1-v0", "--w", "2", "--total-frames", "100"]) == 2
    assert "w must be in [0, 1], got 2.0" in capsys.readouterr().err


def test_envs_lists_every_level_with_exact_figures(capsys):
    assert main(["envs", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    by_id = {row["id"]: row for row in rows}
    families = {"FrozenLake", "FrozenLakeSlippery", "CliffWalking", "Taxi"}
    for family in families:
        for k in range(4):
            row = by_id[f"erpo/{family}-L{k}-v0"]
            assert row["family"] == family and row["level"] == k
            assert row["optimal_return"] >= row["base_return"] - 1e-9
            assert row["optimal_return"] >= row["random_return"] - 1e-9
            if k >= 1:
                assert row["base_return"] < row["optimal_return"] - 1e-3
    assert by_id["erpo/FrozenLake-L1-v0"]["optimal_return"] == pytest.approx(0.99**17)
    assert by_id["erpo/Taxi-L0-v0"]["n_states"] == 500


def test_train_on_a_user_layout(tmp_path, capsys):
    from erpo_torchrl.envs.layouts import layout_path

    rows = [line for line in layout_path("frozenlake", "L1.txt").read_text().splitlines()
            if not line.startswith("#")]
    rows[1] = "FFFFFFFFFH"  # one more hole, at the right edge of the second row
    mine = tmp_path / "my_lake.txt"
    mine.write_text("\n".join(rows) + "\n")
    assert main(["train", "erpo/FrozenLake-L1-v0", "--layout", str(mine), "--total-frames", "600",
                 "--json", "--logger", "none"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["env"].startswith("erpo/FrozenLake-my_lake-")
    assert result["optimal_return"] == pytest.approx(0.99**17)

    bad = tmp_path / "bad.txt"
    bad.write_text("SFF\nFXF\nFFG\n")
    assert main(["train", "erpo/FrozenLake-L1-v0", "--layout", str(bad), "--logger", "none"]) == 2
    assert "bad.txt:2:2: unknown character 'X'" in capsys.readouterr().err
    small = tmp_path / "small.txt"
    small.write_text("SFF\nFHF\nFFG\n")
    assert main(["train", "erpo/FrozenLake-L1-v0", "--layout", str(small), "--logger", "none"]) == 2
    assert "a layout must have the size of its base level" in capsys.readouterr().err
    assert main(["train", "erpo/FrozenLake-L1-v0", "--layout", str(tmp_path / "none.txt")]) == 2
    assert "no layout file" in capsys.readouterr().err
