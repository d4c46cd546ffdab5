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
