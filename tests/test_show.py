"""``erpo show``: a policy's greedy path on the map of a level, or its states and actions."""

import json

import gymnasium as gym
import torch

from erpo_torchrl.cli import main
from erpo_torchrl.envs import base_policy

LEVEL = "erpo/FrozenLake-L1-v0"


def _show(capsys, *argv) -> tuple[int, str, str]:
    code = main(["show", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_the_optimal_table_reaches_the_goal_on_the_map(tmp_path, capsys):
    assert main(["solve", LEVEL, "--out", str(tmp_path / "opt.npy")]) == 0
    capsys.readouterr()
    code, out, _ = _show(capsys, LEVEL, "--policy", str(tmp_path / "opt.npy"), "--png",
                         str(tmp_path / "path.png"))
    assert code == 0 and "reaches the goal in 18 steps" in out
    lines = out.splitlines()
    grid = [line.strip() for line in lines[1:11]]  # the 10x10 lake, the path on it
    assert len(grid) == 10 and all(len(row) == 10 for row in grid)
    assert grid[-1].endswith("G") and grid[0][0] in "v>"  # from the start to the goal
    assert sum(c in "<>v^" for row in grid for c in row) == 18  # one arrow per step
    lake = [row.tobytes().decode() for row in gym.make(LEVEL).unwrapped.desc]
    for row, marked in zip(lake, grid):  # the path crosses frozen cells only, and no end mark
        assert "X" not in marked
        assert all(m == c or c in "SF" for c, m in zip(row, marked))
    assert (tmp_path / "path.png").stat().st_size > 0
    code, out, _ = _show(capsys, LEVEL, "--policy", str(tmp_path / "opt.npy"), "--json")
    result = json.loads(out)
    assert result["grid"] and result["end"] == "goal" and result["reached_goal"]
    assert result["states"][0] == 0 and result["states"][-1] == 99
    assert len(result["actions"]) == 18 and result["map"] == grid


def test_the_base_policy_falls_into_a_new_hole(tmp_path, capsys):
    torch.save(base_policy(LEVEL), tmp_path / "base.pt")
    code, out, _ = _show(capsys, LEVEL, "--policy", str(tmp_path / "base.pt"), "--json")
    result = json.loads(out)
    assert code == 0 and result["end"] == "terminal" and not result["reached_goal"]
    assert result["states"] == [0, 10, 20, 30, 40]  # straight down, into the hole at row 4
    assert result["map"][4][0] == "X"


def test_a_level_that_is_not_a_grid_gets_its_states_and_actions(tmp_path, capsys):
    env = "erpo/Taxi-L1-v0"
    assert main(["solve", env, "--out", str(tmp_path / "taxi.npy")]) == 0
    capsys.readouterr()
    code, out, _ = _show(capsys, env, "--policy", str(tmp_path / "taxi.npy"))
    assert code == 0 and "not a grid" in out and "reaches the goal" in out
    assert "states: " in out and "-a" in out
    code, out, err = _show(capsys, env, "--policy", str(tmp_path / "taxi.npy"), "--png",
                           str(tmp_path / "taxi.png"))
    assert code == 2 and "not a grid" in err and not (tmp_path / "taxi.png").exists()


def test_a_missing_policy_file_is_refused(tmp_path, capsys):
    code, _, err = _show(capsys, LEVEL, "--policy", str(tmp_path / "none.npy"))
    assert code == 2 and "no policy file" in err
