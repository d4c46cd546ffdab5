"""A user's own gymnasium env, as a user runs it: strict ``--env-kwarg`` values, the model
checked against ``step()``, run directories a user can find, and the greedy table to deploy."""

import json
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl.envs import (
    InexactModelError,
    get_level,
    model_check,
    register_gym_env,
    run_name,
    tabular_model,
)
from erpo_torchrl.envs.sampled_check import model_mismatch
from erpo_torchrl.envs.user_kwargs import parse_env_kwargs
from erpo_torchrl.tabular import evaluate_policy, greedy_policy, load_table, table_sha256

ERPO = str(Path(sys.executable).with_name("erpo"))  # the console script, as a user runs it
V_STAR_4X4 = 0.99**5  # the non-slippery 4x4 lake: six steps to the goal


def _out(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _uniform(tmp_path, n_states, n_actions):
    path = tmp_path / f"uniform{n_states}x{n_actions}.npy"
    np.save(path, np.full((n_states, n_actions), 1.0 / n_actions))
    return path


# 1. --env-kwarg: JSON or a Python literal; a bare word only where the parameter takes a string


@pytest.mark.parametrize("value", ["False", "false", "0"])
def test_a_false_given_either_way_builds_the_non_slippery_lake(tmp_path, capsys, value):
    assert erpo_main(["solve", "FrozenLake-v1", "--env-kwarg", f"is_slippery={value}",
                      "--out", str(tmp_path / "pi.npy"), "--json"]) == 0
    # only the deterministic lake has V* = 0.99**5; the slippery one is far below
    assert _out(capsys)["optimal_return"] == pytest.approx(V_STAR_4X4)


def test_values_are_json_or_python_literals_and_words_only_for_string_parameters():
    kwargs = parse_env_kwargs("FrozenLake-v1", [
        "is_slippery=False", "success_rate=0.5", "reward_schedule=(1, 0, 0)", "desc=null",
        "map_name=8x8", "render_mode=ansi", "max_episode_steps=50",
    ])
    assert kwargs == {"is_slippery": False, "success_rate": 0.5, "reward_schedule": (1, 0, 0),
                      "desc": None, "map_name": "8x8", "render_mode": "ansi",
                      "max_episode_steps": 50}
    assert parse_env_kwargs("FrozenLake-v1", ['desc=["SF", "FG"]', "is_slippery=None"]) == {
        "desc": ["SF", "FG"], "is_slippery": None}
    assert parse_env_kwargs("FrozenLake-v1", ["map_name='8x8'"]) == {"map_name": "8x8"}
    assert parse_env_kwargs("Taxi-v4", ["fickle_passenger=true", "is_rainy=True"]) == {
        "fickle_passenger": True, "is_rainy": True}
    assert parse_env_kwargs("CliffWalking-v1", ["is_slippery=True"]) == {"is_slippery": True}


@pytest.mark.parametrize(
    ("gym_id", "text", "message"),
    [
        ("FrozenLake-v1", "is_slippery=flase",
         "--env-kwarg is_slippery=flase: 'flase' is neither JSON nor a Python literal; "
         "FrozenLake-v1's is_slippery takes a bool (its default is True), not a string: give "
         "true or false (JSON), or True or False (Python)."),
        ("FrozenLake-v1", "is_slippery=\"false\"",
         "FrozenLake-v1's is_slippery takes a bool (its default is True), not the string 'false'"),
        ("FrozenLake-v1", "desc=[SFFF,FHFH]",
         "--env-kwarg desc=[SFFF,FHFH]: '[SFFF,FHFH]' is neither JSON nor a Python literal (a "
         "list of unquoted words, as Hydra writes it, is not one on the command line): quote "
         "each string, e.g. --env-kwarg 'desc=[\"SFFF\", \"FHFH\"]'."),
        ("FrozenLake-v1", "desc=SFFF", "FrozenLake-v1's desc is declared list[str] | None"),
        ("FrozenLake-v1", "success_rate=high", "success_rate takes a number (its default is 0.33"),
        ("Taxi-v4", "fickle_passenger=yes", "Taxi-v4's fickle_passenger takes a bool"),
        ("CliffWalking-v1", "is_slippery=ture", "'ture' is neither JSON nor a Python literal"),
        ("FrozenLake-v1", "colour=1", "FrozenLake-v1 takes no keyword argument 'colour'; it "
                                      "takes render_mode, desc, map_name, is_slippery,"),
        ("FrozenLake-v1", "is_slippery", "--env-kwarg must be KEY=VALUE"),
        ("NoSuchEnv-v0", "a=1", "cannot make the gymnasium env 'NoSuchEnv-v0'"),
    ],
)
def test_bad_values_are_refused_naming_the_value_and_what_is_allowed(gym_id, text, message):
    with pytest.raises(ValueError) as err:
        parse_env_kwargs(gym_id, [text])
    assert message in str(err.value)


def test_a_key_given_twice_is_refused():
    with pytest.raises(ValueError, match="'is_slippery' is given twice"):
        parse_env_kwargs("FrozenLake-v1", ["is_slippery=false", "is_slippery=true"])


@pytest.mark.parametrize("command", ["train", "eval", "solve", "export"])
def test_every_command_refuses_a_typo_before_doing_anything(tmp_path, capsys, command):
    extra = {"train": ["--base-policy", "uniform", "--log-dir", str(tmp_path / "runs")],
             "eval": ["--policy", str(_uniform(tmp_path, 16, 4))],
             "export": ["--policy", str(_uniform(tmp_path, 16, 4)), "--out",
                        str(tmp_path / "actor.pt")],
             "solve": ["--out", str(tmp_path / "pi.npy")]}[command]
    for text, words in (("is_slippery=flase", "'flase' is neither JSON nor a Python literal"),
                        ("desc=[SFFF,FHFH]", "'desc=[\"SFFF\", \"FHFH\"]'")):
        assert erpo_main([command, "FrozenLake-v1", "--env-kwarg", text, *extra]) == 2
        err = capsys.readouterr().err
        assert f"erpo {command}: --env-kwarg {text}:" in err and words in err
        assert "not enough values to unpack" not in err
    # nothing written: no run directory, no table, no actor
    assert not any((tmp_path / name).exists() for name in ("runs", "pi.npy", "actor.pt"))


def test_the_console_script_refuses_a_typo_as_a_user_sees_it(tmp_path):
    done = subprocess.run([ERPO, "train", "FrozenLake8x8-v1", "--env-kwarg", "is_slippery=flase",
                           "--base-policy", "uniform"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip() == (
        "erpo train: --env-kwarg is_slippery=flase: 'flase' is neither JSON nor a Python "
        "literal; FrozenLake8x8-v1's is_slippery takes a bool (its default is True), not a "
        "string: give true or false (JSON), or True or False (Python).")
    assert not (tmp_path / "runs").exists()


# 2. the model checked against step()


class _GoalPaysTwo(FrozenLakeEnv):
    """A user's lake whose step() pays 2 at the goal while its P says 1."""

    def step(self, action):
        s, r, terminated, truncated, info = super().step(action)
        return s, 2.0 * r, terminated, truncated, info


class _HolesDoNotEnd(FrozenLakeEnv):
    """A user's lake whose step() lets the agent walk on from a hole while its P ends there."""

    def step(self, action):
        s, r, terminated, truncated, info = super().step(action)
        return s, r, terminated and r > 0, truncated, info


@pytest.mark.parametrize(
    ("gym_id", "kwargs", "cap"),
    [
        ("FrozenLake-v1", {}, None),
        ("FrozenLake-v1", {"is_slippery": False}, None),
        ("FrozenLake8x8-v1", {}, None),
        ("Taxi-v4", {}, None),
        ("Taxi-v4", {"is_rainy": True}, None),
        ("CliffWalking-v1", {}, 500),
        ("CliffWalking-v1", {"is_slippery": True}, 500),
    ],
)
def test_exact_models_pass_the_check_in_well_under_a_second(gym_id, kwargs, cap):
    env = gym.make(gym_id, **kwargs)
    start = time.perf_counter()
    assert model_mismatch(env, max_steps=cap) is None
    assert time.perf_counter() - start < 1.0


def test_a_fickle_taxi_acts_outside_its_model_and_is_caught():
    env = gym.make("Taxi-v4", fickle_passenger=True)
    start = time.perf_counter()
    reason = model_mismatch(env, max_steps=None)
    assert time.perf_counter() - start < 1.0
    assert reason is not None and "step() went to state" in reason
    assert "which P gives probability 0" in reason
    with pytest.raises(InexactModelError, match="is not what its step\\(\\) does") as err:
        register_gym_env("Taxi-v4", kwargs={"fickle_passenger": True})
    assert err.value.reason == reason
    # trusted on request: a level again, its model P as it is
    trusted = register_gym_env("Taxi-v4", kwargs={"fickle_passenger": True}, check_model=False)
    assert tabular_model(trusted).n_states == 500 and model_check(trusted).startswith("skipped")


def test_other_rewards_and_end_flags_than_the_models_are_caught():
    for entry_point, words in ((_GoalPaysTwo, "step() paid the reward 2.0, P gives [1.0]"),
                               (_HolesDoNotEnd, "step() gave terminated=False, P gives True")):
        env = gym.wrappers.TimeLimit(entry_point(is_slippery=False), 100)
        reason = model_mismatch(env, max_steps=100)
        assert reason is not None and words in reason, reason


def test_erpo_refuses_exact_for_a_fickle_taxi_and_estimates_by_monte_carlo(tmp_path, capsys):
    fickle = ["Taxi-v4", "--env-kwarg", "fickle_passenger=true", "--max-steps", "20"]
    uniform = str(_uniform(tmp_path, 500, 6))
    assert erpo_main(["eval", *fickle, "--policy", uniform, "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["evaluation"] == "monte-carlo" and result["optimal_return"] is None
    assert result["converged"] is None and result["model_check"].startswith("failed: step ")
    assert ("erpo eval: note: the model (P) of Taxi-v4 with {'fickle_passenger': True} is not "
            "what its step() does, so it is not used: step ") in captured.err
    assert "--no-model-check trusts the model" in captured.err
    # solve has no model to solve, and says why
    assert erpo_main(["solve", *fickle, "--out", str(tmp_path / "pi.npy")]) == 2
    err = capsys.readouterr().err
    assert "'Taxi-v4' has a model that is not exact (failed: step " in err
    assert "--no-model-check solves it anyway" in err and not (tmp_path / "pi.npy").exists()
    # train: on GymEnv, estimated by Monte Carlo, and the summary says why
    assert erpo_main(["train", *fickle, "--base-policy", uniform, "--total-frames", "3000",
                      "--logger", "none", "--log-dir", str(tmp_path / "runs")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Taxi-v4  seed 0: model not exact (its P is not what step() does), "
                          "returns estimated from 1000 episodes each")
    # --no-model-check: the model as it is, exact on it
    assert erpo_main(["eval", *fickle, "--policy", uniform, "--json", "--no-model-check"]) == 0
    trusted = json.loads(capsys.readouterr().out)
    assert trusted["evaluation"] == "exact" and trusted["optimal_return"] is not None
    assert trusted["model_check"] == "skipped: P trusted as it is"


def test_an_exact_model_says_so_in_the_result(tmp_path, capsys):
    assert erpo_main(["eval", "CliffWalking-v1", "--max-steps", "500", "--policy",
                      str(_uniform(tmp_path, 48, 4)), "--json"]) == 0
    result = _out(capsys)
    assert result["evaluation"] == "exact"
    assert result["model_check"] == "passed: 10,000 steps of step() sampled, each one P gives"


# 3. runs a user can find


def test_run_names_read_as_the_env_its_kwargs_and_the_seed():
    short = register_gym_env("FrozenLake8x8-v1", kwargs={"is_slippery": False})
    assert run_name("erpo", short, 0) == "erpo_FrozenLake8x8-v1-is_slippery-False_seed0"
    lake = register_gym_env("FrozenLake-v1", kwargs={"is_slippery": False,
                                                     "desc": ["SFFF", "FHFH", "HFFH", "FFFG"]})
    name = run_name("erpo", lake, 3)
    assert name.startswith("erpo_FrozenLake-v1-desc-") and name.endswith("-is_slippery-False_seed3")
    assert len(name.split("-desc-")[1].split("-")[0]) == 6  # the list: a short hash of it
    capped = register_gym_env("CliffWalking-v1", max_steps=500, gamma=0.9)
    assert run_name("erpo", capped, 1) == "erpo_CliffWalking-v1-max_steps-500-gamma-0.9_seed1"
    long = register_gym_env("FrozenLake-v1", kwargs={
        "is_slippery": True, "map_name": "8x8", "success_rate": 0.5, "reward_schedule": (1, 0, 0),
        "render_mode": "ansi"})
    name = run_name("erpo", long, 0)
    head, digest = name.removesuffix("_seed0").rsplit("-", 1)
    assert head == "erpo_FrozenLake-v1" and len(digest) == 8  # past 80 characters: one hash
    assert get_level(long).source[0] == "FrozenLake-v1"


def test_a_refused_or_failed_run_leaves_no_run_directory(tmp_path, capsys):
    runs = tmp_path / "runs"
    cases = [
        (["--base-policy", str(_uniform(tmp_path, 500, 6))], "must be [16, 4]"),  # another shape
        (["--base-policy", "uniform", "--total-frames", "10"], "less than one batch"),
        (["--base-policy", "uniform", "--run-name", "a/b"], "--run-name must be a plain"),
    ]
    for extra, words in cases:
        assert erpo_main(["train", "FrozenLake-v1", "--env-kwarg", "is_slippery=false", *extra,
                          "--log-dir", str(runs)]) == 2
        assert words in capsys.readouterr().err
        assert not runs.exists(), extra  # neither the run's directory nor the --log-dir it made
    runs.mkdir()
    assert erpo_main(["train", "FrozenLake-v1", "--base-policy", "missing.npy",
                      "--log-dir", str(runs)]) == 2
    assert "'missing.npy'" in capsys.readouterr().err
    assert list(runs.iterdir()) == []  # the user's own --log-dir is kept, empty as it was
    assert erpo_main(["train", "FrozenLake-v1", "--base-policy", "missing.npy",
                      "--out", str(tmp_path / "mine" / "lake")]) == 2
    capsys.readouterr()
    assert not (tmp_path / "mine").exists()


def test_run_name_and_out_place_the_run_and_the_paths_printed_are_written(tmp_path, capsys):
    lake = ["FrozenLake-v1", "--env-kwarg", "is_slippery=False", "--base-policy", "uniform",
            "--total-frames", "3000", "--logger", "none"]
    runs = tmp_path / "runs"
    assert erpo_main(["train", *lake, "--log-dir", str(runs), "--run-name", "my_lake",
                      "--json"]) == 0
    assert _out(capsys)["policy_path"] == str(runs / "my_lake" / "policy.pt")
    # the same name again: a new directory, and the path printed is that one
    assert erpo_main(["train", *lake, "--log-dir", str(runs), "--run-name", "my_lake"]) == 0
    out = capsys.readouterr().out
    assert f"adapted policy: {runs / 'my_lake-2' / 'policy.pt'}" in out
    assert (runs / "my_lake-2" / "policy.pt").is_file()
    # the default name: the env's id and kwargs
    assert erpo_main(["train", *lake, "--log-dir", str(runs), "--json"]) == 0
    path = Path(_out(capsys)["policy_path"])
    assert path == runs / "erpo_FrozenLake-v1-is_slippery-False_seed0" / "policy.pt"
    assert path.is_file()
    # --out: that directory itself; one that holds files is refused, and kept as it was
    out_dir = tmp_path / "deploy" / "lake"
    assert erpo_main(["train", *lake, "--out", str(out_dir), "--json"]) == 0
    assert _out(capsys)["policy_path"] == str(out_dir / "policy.pt")
    before = sorted(p.name for p in out_dir.iterdir())
    assert erpo_main(["train", *lake, "--out", str(out_dir)]) == 2
    assert f"--out {out_dir} holds files already" in capsys.readouterr().err
    assert sorted(p.name for p in out_dir.iterdir()) == before
    assert erpo_main(["train", *lake, "--out", str(out_dir), "--run-name", "x"]) == 2
    assert "is the run's directory itself" in capsys.readouterr().err


# 4. the greedy table to deploy


def test_policy_pt_holds_the_greedy_table_to_deploy_and_the_summary_names_it(tmp_path):
    done = subprocess.run(
        [ERPO, "train", "FrozenLake-v1", "--env-kwarg", "is_slippery=false", "--base-policy",
         "uniform", "--total-frames", "30000"], cwd=tmp_path, capture_output=True, text=True,
        timeout=300)
    assert done.returncode == 0, done.stderr
    path = "runs/erpo_FrozenLake-v1-is_slippery-False_seed0/policy.pt"
    lines = done.stdout.strip().splitlines()
    assert lines[0].startswith("FrozenLake-v1  seed 0: converged")
    assert f"  adapted policy: {path}, learning curve:" in lines[2]
    assert lines[3] == (f"  to deploy: the greedy policy, entry \"greedy\" of {path} (a one-hot "
                        "[states, actions] table; \"policy\" is the stochastic training table)")
    content = torch.load(tmp_path / path, weights_only=True)
    assert {"policy", "greedy", "pi_new", "pi_star", "w", "deploy"} <= set(content)
    greedy, table = content["greedy"], content["policy"]
    assert greedy.shape == (16, 4) and set(greedy.unique().tolist()) == {0.0, 1.0}
    assert torch.equal(greedy.sum(-1), torch.ones(16))
    assert torch.equal(greedy, greedy_policy(greedy))  # one action per state
    assert content["deploy"].startswith("deploy 'greedy'")
    # the greedy table is the policy the run judged: exactly optimal on the lake
    model = tabular_model(register_gym_env("FrozenLake-v1", kwargs={"is_slippery": False}))
    assert evaluate_policy(model, greedy) == pytest.approx(V_STAR_4X4)
    # table_sha256 stays the digest of "policy", which erpo eval reads
    assert erpo_main(["eval", "FrozenLake-v1", "--env-kwarg", "is_slippery=false", "--policy",
                      str(tmp_path / path), "--json"]) == 0
    assert torch.equal(load_table(tmp_path / path, n_states=16, n_actions=4), table.float())


def test_the_json_digest_is_of_policy_not_greedy(tmp_path, capsys):
    assert erpo_main(["train", "FrozenLake-v1", "--env-kwarg", "is_slippery=false",
                      "--base-policy", "uniform", "--total-frames", "3000", "--logger", "none",
                      "--log-dir", str(tmp_path), "--json"]) == 0
    result = _out(capsys)
    content = torch.load(result["policy_path"], weights_only=True)
    assert result["table_sha256"] == table_sha256(content["policy"])
    assert result["table_sha256"] != table_sha256(content["greedy"])
    # "greedy" is the policy whose return the run reports
    model = tabular_model(result["registered_id"])
    assert evaluate_policy(model, content["greedy"]) == pytest.approx(result["greedy_return"])
    assert result["env"] == "FrozenLake-v1" and result["registered_id"].startswith("erpo-user/")
    assert result["model_check"].startswith("passed: ")
