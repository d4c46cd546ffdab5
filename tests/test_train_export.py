"""``erpo train --save-sb3 FILE.zip --save-torchrl FILE.pt`` writes the run's deployable policy
(entry ``"greedy"`` of its policy.pt) as ``erpo export`` does, and refuses a bad path before the
run."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from erpo_torchrl.cli import main as erpo_main

LEVEL = "erpo/FrozenLake-L1-v0"
FAST = ["--total-frames", "3000"]


def _sizes(env_id):
    env = gym.make(env_id)
    try:
        return int(env.observation_space.n), int(env.action_space.n)
    finally:
        env.close()


def _check_files(result, env_id, sb3_path, actor_path):
    """Both files read back (stable-baselines3's PPO.load and the project's loaders) act as the
    run's greedy table in every state."""
    from stable_baselines3 import PPO

    from erpo_torchrl.export import load_actor, table_of_actor
    from erpo_torchrl.modules import policy_table
    from erpo_torchrl.modules.sb3_file import sb3_table
    from erpo_torchrl.tabular import load_table

    n_states, n_actions = _sizes(env_id)
    greedy = load_table(result["policy_path"], n_states=n_states, n_actions=n_actions,
                        entry="greedy")
    actions = greedy.argmax(-1)
    assert bool(greedy.sum(-1).eq(1).all())
    model = PPO.load(sb3_path, device="cpu")
    predicted, _ = model.predict(np.arange(n_states), deterministic=True)
    assert torch.equal(torch.as_tensor(predicted).long(), actions)
    assert torch.equal(sb3_table(sb3_path, n_states=n_states, n_actions=n_actions).argmax(-1),
                       actions)
    assert torch.equal(policy_table(load_actor(actor_path), n_states=n_states,
                                    n_actions=n_actions).argmax(-1), actions)
    assert torch.equal(table_of_actor(actor_path).argmax(-1), actions)


def test_train_writes_both_exports(tmp_path, capsys):
    sb3, actor = tmp_path / "model.zip", tmp_path / "actor.pt"
    assert erpo_main(["train", LEVEL, *FAST, "--out", str(tmp_path / "run"), "--json",
                      "--save-sb3", str(sb3), "--save-torchrl", str(actor)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["sb3_path"] == str(sb3) and result["torchrl_path"] == str(actor)
    _check_files(result, LEVEL, sb3, actor)
    # the human summary names both files
    sb3b, actorb = tmp_path / "b.zip", tmp_path / "b.pt"
    assert erpo_main(["train", LEVEL, *FAST, "--out", str(tmp_path / "run-b"),
                      "--save-sb3", str(sb3b), "--save-torchrl", str(actorb)]) == 0
    out = capsys.readouterr().out
    assert f"stable-baselines3 model {sb3b}" in out and f"TorchRL actor {actorb}" in out
    assert sb3b.is_file() and actorb.is_file()


def test_train_export_user_env(tmp_path, capsys):
    sb3, actor = tmp_path / "lake.zip", tmp_path / "lake.pt"
    assert erpo_main(["train", "FrozenLake-v1", "--env-kwarg", "is_slippery=false",
                      "--base-policy", "uniform", *FAST, "--out", str(tmp_path / "run"),
                      "--json", "--save-sb3", str(sb3), "--save-torchrl", str(actor)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["sb3_path"] == str(sb3) and result["torchrl_path"] == str(actor)
    _check_files(result, result["registered_id"], sb3, actor)


def test_train_export_baseline(tmp_path, capsys):
    sb3 = tmp_path / "ppo.zip"
    assert erpo_main(["train", LEVEL, "--algo", "ppo", *FAST, "--out", str(tmp_path / "run"),
                      "--json", "--save-sb3", str(sb3)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["sb3_path"] == str(sb3) and "torchrl_path" not in result
    assert sb3.is_file()


@pytest.mark.parametrize("option, name, message", [
    ("--save-sb3", "model.pt", "a stable-baselines3 model file ends in .zip"),
    ("--save-sb3", "folder.zip", "cannot be written: Is a directory"),
    ("--save-torchrl", "folder", "cannot be written: Is a directory"),
])
def test_train_export_bad_path_refused_before_training(tmp_path, capsys, monkeypatch,
                                                       option, name, message):
    import erpo_torchrl.run

    def no_run(*args, **kwargs):  # no frame is collected
        raise AssertionError("the run started")

    monkeypatch.setattr(erpo_torchrl.run, "adapt", no_run)
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder.zip").mkdir()
    path = tmp_path / name
    assert erpo_main(["train", LEVEL, *FAST, "--out", str(tmp_path / "run"),
                      option, str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{option} {path}" in err and message in err
    assert not (tmp_path / "run").exists()  # no run directory left behind
