"""``erpo export`` writes a table exactly as a deep policy (a TorchRL actor file, a
stable-baselines3 PPO model), checks it state by state, and ``erpo eval`` reads every policy
format with stable-baselines3's episode figures."""

import json
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl.envs import register_gym_env, tabular_model
from erpo_torchrl.tabular import (
    TabularModel,
    evaluate_policy,
    greedy_policy,
    save_table,
    value_iteration,
)

# the 64-state lake, not slippery, with the make kwargs every command takes
LAKE = ["FrozenLake8x8-v1", "--env-kwarg", "is_slippery=false"]


def _lake_model():
    return tabular_model(register_gym_env("FrozenLake8x8-v1", kwargs={"is_slippery": False}))


def _run_policy_file(tmp_path):
    """A run's policy.pt on the 64-state lake: a stochastic 'policy' (with zeros, a tie and the
    optimum's action most probable) and its one-hot 'greedy' entry."""
    optimum = value_iteration(_lake_model()).policy.float()
    noise = torch.rand(64, 4, generator=torch.Generator().manual_seed(0))
    table = 0.6 * optimum + 0.4 * noise / noise.sum(-1, keepdim=True)
    table[0] = torch.tensor([0.0, 0.5, 0.5, 0.0])  # zeros, and a tie (the lowest index wins)
    table[5] = torch.tensor([0.0, 0.0, 1.0, 0.0])
    table = table / table.sum(-1, keepdim=True)
    return save_table(tmp_path / "policy.pt", table, greedy=greedy_policy(table)), table


def _export(args, capsys):
    """``erpo export`` in this process: its JSON and its wall-clock seconds."""
    started = time.perf_counter()
    assert erpo_main(["export", *LAKE, *args, "--json"]) == 0
    seconds = time.perf_counter() - started
    return json.loads(capsys.readouterr().out.strip()), seconds


def _sb3_probs(model, n_states):
    """The action probabilities of a loaded stable-baselines3 model at every state."""
    obs, _ = model.policy.obs_to_tensor(np.arange(n_states))
    with torch.no_grad():
        return model.policy.get_distribution(obs).distribution.probs.double()


def test_a_64_state_table_goes_to_sb3_exactly_and_fast(tmp_path, capsys):
    from stable_baselines3 import PPO

    from erpo_torchrl.modules.sb3_file import sb3_table

    path, table = _run_policy_file(tmp_path)
    greedy = greedy_policy(table)
    # the default: the file's 'greedy' entry, the policy to deploy
    exported, seconds = _export(["--policy", str(path), "--to", "sb3", "--out",
                                 str(tmp_path / "model.zip")], capsys)
    assert seconds < 5, f"export to sb3 took {seconds:.1f} s"
    assert exported["table"] == "greedy" and exported["table_from"] == "its 'greedy' entry"
    assert 0 < exported["seconds"] < 5 and exported["check"]["greedy_equal"] == 64
    model = PPO.load(tmp_path / "model.zip", device="cpu")  # stable-baselines3's own reader
    actions = [int(model.predict(s, deterministic=True)[0]) for s in range(64)]
    assert actions == greedy.argmax(-1).tolist()  # every state
    torch.testing.assert_close(_sb3_probs(model, 64), greedy.double(), atol=1e-6, rtol=0)
    assert exported["actor_return"] == pytest.approx(exported["table_return"], abs=1e-9)
    assert exported["table_return"] == pytest.approx(evaluate_policy(_lake_model(), greedy))
    # the stochastic table: every probability, read by PPO.load and by the project's reader
    exported, seconds = _export(["--policy", str(path), "--table", "policy", "--to", "sb3",
                                 "--out", str(tmp_path / "stochastic.zip")], capsys)
    assert seconds < 5 and exported["table"] == "policy"
    assert exported["check"]["max_prob_error"] < 1e-6
    model = PPO.load(tmp_path / "stochastic.zip", device="cpu")
    torch.testing.assert_close(_sb3_probs(model, 64), table.double(), atol=1e-6, rtol=0)
    assert [int(model.predict(s, deterministic=True)[0]) for s in range(64)] == (
        table.argmax(-1).tolist())
    torch.testing.assert_close(sb3_table(tmp_path / "stochastic.zip", n_states=64, n_actions=4),
                               table, atol=1e-6, rtol=0)
    # float32 weights: the return to about 1e-7
    assert exported["actor_return"] == pytest.approx(evaluate_policy(_lake_model(), table),
                                                     rel=1e-6)


def test_a_64_state_table_goes_to_torchrl_exactly_and_fast(tmp_path, capsys):
    from erpo_torchrl.export import is_actor_file, load_actor
    from erpo_torchrl.modules import policy_table
    from erpo_torchrl.policy_commands import base_policy_source

    path, table = _run_policy_file(tmp_path)
    for which, expected in (("greedy", greedy_policy(table)), ("policy", table)):
        out = tmp_path / f"{which}.pt"
        exported, seconds = _export(["--policy", str(path), "--table", which, "--out", str(out)],
                                    capsys)
        assert seconds < 5, f"export to torchrl took {seconds:.1f} s"
        assert exported["table"] == which and exported["to"] == "torchrl"
        assert is_actor_file(out)
        actor = load_actor(out)  # the actor rebuilt, no pickle
        loaded = policy_table(actor, n_states=64, n_actions=4)
        assert loaded.argmax(-1).tolist() == expected.argmax(-1).tolist()
        torch.testing.assert_close(loaded, expected, atol=1e-6, rtol=0)
        # the actor acts as the table: its greedy action from the one-hot state
        from tensordict import TensorDict

        td = actor(TensorDict({"observation": torch.eye(64, dtype=torch.int64)}, [64]))
        assert td["logits"].argmax(-1).tolist() == expected.argmax(-1).tolist()
        # as erpo train --base-policy reads it
        env_id = register_gym_env("FrozenLake8x8-v1", kwargs={"is_slippery": False})
        torch.testing.assert_close(base_policy_source(str(out), env_id), expected, atol=1e-6,
                                   rtol=0)


def test_eval_reads_the_sb3_zip_the_torchrl_file_and_the_table_alike(tmp_path, capsys):
    path, table = _run_policy_file(tmp_path)
    for to, out in (("sb3", "model.zip"), ("torchrl", "actor.pt")):
        _export(["--policy", str(path), "--table", "policy", "--to", to, "--out",
                 str(tmp_path / out)], capsys)
    results = {}
    for name, kind in (("policy.pt", "table"), ("model.zip", "stable-baselines3 model"),
                       ("actor.pt", "actor file of erpo export")):
        assert erpo_main(["eval", *LAKE, "--policy", str(tmp_path / name), "--json"]) == 0
        results[name] = json.loads(capsys.readouterr().out)
        assert results[name]["policy_kind"] == kind
        assert results[name]["episode_figures"] == "exact"
    model = _lake_model()
    for result in results.values():
        assert result["return"] == pytest.approx(evaluate_policy(model, table), rel=1e-6)
        for figure in ("return_std", "mean_reward", "std_reward", "success_rate",
                       "mean_ep_length", "greedy_success_rate", "greedy_mean_ep_length"):
            assert result[figure] == pytest.approx(results["policy.pt"][figure], abs=1e-6)
    figures = results["model.zip"]
    # the greedy policy is the optimum's: 14 steps to the goal, every time
    assert figures["greedy_success_rate"] == pytest.approx(1.0)
    assert figures["greedy_mean_ep_length"] == pytest.approx(14.0)
    assert figures["greedy_std_reward"] == pytest.approx(0.0, abs=1e-6)
    # the stochastic one reaches the goal on some episodes only; its reward is its success
    assert 0 < figures["success_rate"] < 1 and 0 < figures["mean_ep_length"] <= 200
    assert figures["mean_reward"] == pytest.approx(figures["success_rate"])
    assert figures["std_reward"] == pytest.approx(
        np.sqrt(figures["success_rate"] * (1 - figures["success_rate"])))
    # a TorchRL policy file of save_torchrl_policy (a Q-value MLP: its greedy action)
    from torchrl.data import OneHot
    from torchrl.modules import MLP, QValueActor

    from erpo_torchrl.modules import save_torchrl_policy, torchrl_policy_table

    torch.manual_seed(0)
    save_torchrl_policy(QValueActor(MLP(in_features=64, out_features=4, num_cells=[16]),
                                    in_keys=["observation"], spec=OneHot(4)), tmp_path / "dqn.pt")
    assert erpo_main(["eval", *LAKE, "--policy", str(tmp_path / "dqn.pt"), "--json"]) == 0
    dqn = json.loads(capsys.readouterr().out)
    assert dqn["policy_kind"] == "TorchRL policy file"
    assert dqn["return"] == pytest.approx(evaluate_policy(
        model, torchrl_policy_table(tmp_path / "dqn.pt", n_states=64, n_actions=4)))
    # the text form prints them too
    assert erpo_main(["eval", *LAKE, "--policy", str(tmp_path / "model.zip")]) == 0
    assert "success rate 1.0000, episode length 14.00 (exact, on the model)" in (
        capsys.readouterr().out)


def test_exact_figures_are_what_episodes_give():
    from erpo_torchrl.trainers.episode_figures import (
        exact_episode_figures,
        monte_carlo_episode_figures,
    )
    from erpo_torchrl.trainers.evaluation import monte_carlo_return

    # known values: the 4x4 lake's optimum, six steps; always down, into a hole at step 3
    model = TabularModel.from_toy_text(gym.make("FrozenLake-v1", is_slippery=False), gamma=0.99)
    optimum = exact_episode_figures(model, value_iteration(model).policy, max_steps=100)
    assert optimum == pytest.approx({"return": 0.99**5, "return_std": 0.0, "mean_reward": 1.0,
                                     "std_reward": 0.0, "success_rate": 1.0,
                                     "mean_ep_length": 6.0}, abs=1e-6)
    down = torch.zeros(16, 4)
    down[:, 1] = 1
    assert exact_episode_figures(model, down, max_steps=100)["mean_ep_length"] == 3.0
    # the slippery lake: the exact figures against 4,000 seeded episodes, of a stochastic
    # policy and of the optimum (a success rate of 0.74: its spread is estimated to about 1%)
    model = TabularModel.from_toy_text(gym.make("FrozenLake-v1"), gamma=0.99)
    table = torch.softmax(torch.randn(16, 4, generator=torch.Generator().manual_seed(1)), -1)
    table[:, 1:3] += 1.0  # mostly down and right
    table = table / table.sum(-1, keepdim=True)
    make = lambda: gym.make("FrozenLake-v1")  # noqa: E731
    n = 4_000
    for policy in (table, value_iteration(model).policy.float()):
        exact = exact_episode_figures(model, policy, max_steps=100)
        assert exact["return"] == pytest.approx(evaluate_policy(model, policy), abs=1e-12)
        sampled = monte_carlo_episode_figures(make, policy, episodes=n, gamma=0.99)
        # the same episodes as the Monte-Carlo return's
        assert sampled["return"] == monte_carlo_return(make, policy, episodes=n, gamma=0.99)[0]
        p = exact["success_rate"]
        assert abs(sampled["success_rate"] - p) < 4 * np.sqrt(p * (1 - p) / n)
        assert abs(sampled["mean_reward"] - exact["mean_reward"]) < (
            4 * exact["std_reward"] / n**0.5)
        assert abs(sampled["return"] - exact["return"]) < 4 * exact["return_std"] / n**0.5
        # the length lies in [1, 100]: its standard deviation is at most 50
        assert abs(sampled["mean_ep_length"] - exact["mean_ep_length"]) < 4 * 50 / n**0.5
    assert p == pytest.approx(0.74, abs=0.01)
    assert sampled["std_reward"] == pytest.approx(exact["std_reward"], rel=0.05)
    assert sampled["return_std"] == pytest.approx(exact["return_std"], rel=0.05)


class _Corridor(gym.Env):
    """A discrete env with no model: four cells, the last pays 1 and ends the episode."""

    observation_space = gym.spaces.Discrete(4)
    action_space = gym.spaces.Discrete(2)  # 0 left, 1 right

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = 0
        return 0, {}

    def step(self, action):
        self.s = max(0, min(3, self.s + (1 if action == 1 else -1)))
        return self.s, float(self.s == 3), self.s == 3, False, {}


def _corridor_model(cap):
    """The corridor's model, written by hand, to check the Monte-Carlo figures against."""
    P = torch.zeros(4, 2, 4, dtype=torch.float64)
    for s in range(4):
        P[s, 0, max(0, s - 1)] = 1
        P[s, 1, min(3, s + 1)] = 1
    R = torch.zeros_like(P)
    R[:, :, 3] = 1
    done = torch.zeros_like(P, dtype=torch.bool)
    done[:, :, 3] = True
    return TabularModel.from_dense(P, R, done, torch.tensor([1.0, 0, 0, 0], dtype=torch.float64), 0.99, cap)


def test_eval_of_an_env_with_no_model_gives_seeded_monte_carlo_figures(tmp_path, capsys):
    from erpo_torchrl.trainers.episode_figures import exact_episode_figures

    if "ExportCorridor-v0" not in gym.registry:
        gym.register("ExportCorridor-v0", entry_point=_Corridor, max_episode_steps=20)
    table = torch.tensor([[0.4, 0.6], [0.45, 0.55], [0.3, 0.7], [0.5, 0.5]])
    np.save(tmp_path / "pi.npy", table.numpy())
    runs = []
    for _ in range(2):
        assert erpo_main(["eval", "ExportCorridor-v0", "--policy", str(tmp_path / "pi.npy"),
                          "--json"]) == 0
        runs.append(json.loads(capsys.readouterr().out))
    result = runs[0]
    assert runs[0] == runs[1]  # seeded: the same figures every time
    assert result["episode_figures"] == "monte-carlo" and result["episode_seed"] == 0
    assert result["evaluation"] == "monte-carlo" and result["mc_episodes"] == 1_000
    exact = exact_episode_figures(_corridor_model(20), table, max_steps=20)
    n = result["mc_episodes"]
    p = exact["success_rate"]
    assert 0 < p < 1 and abs(result["success_rate"] - p) < 4 * np.sqrt(p * (1 - p) / n)
    assert abs(result["mean_ep_length"] - exact["mean_ep_length"]) < 4 * 20 / n**0.5
    # the greedy policy walks right: three steps, always
    assert result["greedy_mean_ep_length"] == 3.0 and result["greedy_success_rate"] == 1.0
    assert result["greedy_return"] == pytest.approx(0.99**2)


def test_bad_inputs_are_refused_naming_the_value(tmp_path, capsys):
    from stable_baselines3 import PPO

    from erpo_torchrl.export import (
        ExportCheckError,
        check_export,
        export_actor,
        table_of_actor,
        written_atomically,
    )

    path, table = _run_policy_file(tmp_path)
    # a CartPole model: its Box observations named, not Discrete(None)
    PPO("MlpPolicy", gym.make("CartPole-v1"), device="cpu").save(tmp_path / "cartpole.zip")
    assert erpo_main(["eval", *LAKE, "--policy", str(tmp_path / "cartpole.zip")]) == 2
    err = capsys.readouterr().err
    assert "the model's observation_space is Box(shape (4,), float32)" in err
    assert "Discrete(64) and Discrete(4)" in err and "None" not in err
    # an sb3 model file that does not end in .zip; a --table that does not exist
    assert erpo_main(["export", *LAKE, "--policy", str(path), "--to", "sb3", "--out",
                      str(tmp_path / "model.pt")]) == 2
    assert "model.pt: a stable-baselines3 model file ends in .zip" in capsys.readouterr().err
    (tmp_path / "folder").mkdir()
    assert erpo_main(["export", *LAKE, "--policy", str(path), "--out",
                      str(tmp_path / "folder")]) == 2
    assert "folder cannot be written: Is a directory" in capsys.readouterr().err
    (tmp_path / "folder").rmdir()
    with pytest.raises(SystemExit):
        erpo_main(["export", *LAKE, "--policy", str(path), "--table", "pi_new"])
    err = capsys.readouterr().err.replace("'greedy'", "greedy").replace("'policy'", "policy")
    assert "--table: invalid choice: 'pi_new' (choose from greedy, policy)" in err
    # a table of another env's size, and an actor file of another env's size, named
    assert erpo_main(["export", "FrozenLake-v1", "--policy", str(path), "--out",
                      str(tmp_path / "actor.pt")]) == 2
    assert "a table of shape [64, 4]" in capsys.readouterr().err
    export_actor(table, tmp_path / "actor64.pt", env_id="FrozenLake8x8-v1")
    assert erpo_main(["eval", "FrozenLake-v1", "--policy", str(tmp_path / "actor64.pt")]) == 2
    assert "an actor file of 64 states and 4 actions; the env has 16 states" in (
        capsys.readouterr().err)
    assert not (tmp_path / "actor.pt").exists()  # nothing written by a refused export
    # a file that does not act as its table fails the check, named, and replaces nothing
    with pytest.raises(ExportCheckError, match=r"does not act as its table at 1 of 64 states; "
                       r"at state 5 the table's probabilities are \[0.0, 0.0, 1.0, 0.0\]"):
        other = table.clone()
        other[5] = torch.tensor([0.0, 1.0, 0.0, 0.0])
        written_atomically(tmp_path / "checked.pt",
                           lambda tmp: export_actor(other, tmp, env_id="FrozenLake8x8-v1"),
                           lambda tmp: check_export(table, table_of_actor(tmp)))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "actor64.pt", "cartpole.zip", "policy.pt"]
    # probabilities off by more than 1e-6 fail it too, though the greedy action agrees
    near = table.double().clone()
    near[5] = torch.tensor([0.0, 2e-6, 1 - 2e-6, 0.0], dtype=torch.float64)
    with pytest.raises(ExportCheckError, match="at 1 of 64 states; at state 5"):
        check_export(table, near)
    assert check_export(table, table.double())["greedy_equal"] == 64


def test_greedy_of_a_file_with_one_table_is_its_greedy_policy(tmp_path, capsys):
    _, table = _run_policy_file(tmp_path)
    np.save(tmp_path / "pi.npy", table.numpy())
    exported, _ = _export(["--policy", str(tmp_path / "pi.npy"), "--out",
                           str(tmp_path / "actor.pt")], capsys)
    assert exported["table"] == "policy" and exported["table_from"] == "its table"
    exported, _ = _export(["--policy", str(tmp_path / "pi.npy"), "--table", "greedy", "--out",
                           str(tmp_path / "actor.pt")], capsys)
    assert exported["table"] == "greedy"
    assert exported["table_from"] == "the greedy policy of its table, as it has no 'greedy' entry"
    assert exported["actor_return"] == pytest.approx(
        evaluate_policy(_lake_model(), greedy_policy(table)), abs=1e-9)
