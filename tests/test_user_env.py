"""A user's own problem: any gymnasium env with a model, a base policy from a file, the adapted
table out, and table files that are read without running anything."""

import json
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch

from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl.envs import base_policy, get_level, register_gym_env, tabular_model
from erpo_torchrl.tabular import (
    TabularModel,
    evaluate_policy,
    load_table,
    save_table,
    table_sha256,
    value_iteration,
)

# the stock 4x4 lake, then the same lake with a hole on the base policy's path (0-4-8-...)
STOCK = ["SFFF", "FHFH", "FFFH", "HFFG"]
CHANGED = ["SFFF", "FHFH", "HFFH", "FFFG"]
V_STAR = 0.99**5  # six steps around the new hole


def _stock_optimum(tmp_path):
    """The user's old policy: optimal on the stock lake, saved as .npy."""
    model = TabularModel.from_toy_text(gym.make("FrozenLake-v1", is_slippery=False), gamma=0.99)
    path = tmp_path / "pi.npy"
    np.save(path, value_iteration(model).policy.numpy())
    return path


def test_a_gymnasium_env_with_a_model_becomes_a_level():
    env_id = register_gym_env("FrozenLake-v1", kwargs={"is_slippery": False, "desc": CHANGED})
    spec = get_level(env_id)
    assert (spec.max_steps, spec.gamma, spec.base_id) == (100, 0.99, None)
    model = tabular_model(env_id)
    assert (model.n_states, model.n_actions) == (16, 4)
    assert value_iteration(model).optimal_return == pytest.approx(V_STAR)
    # the same env and kwargs give the same id; other kwargs another one
    assert register_gym_env("FrozenLake-v1", kwargs={"desc": CHANGED, "is_slippery": False}) == env_id
    assert register_gym_env("FrozenLake-v1", kwargs={"is_slippery": False}) != env_id
    with pytest.raises(ValueError, match="is a user's env: it has no base level.*--base-policy"):
        base_policy(env_id)


@pytest.mark.parametrize(
    ("gym_id", "kwargs", "message"),
    [
        ("CartPole-v1", {}, r"'CartPole-v1' has spaces Box.*both must be gymnasium.spaces.Discrete"),
        ("CliffWalking-v1", {}, r"'CliffWalking-v1' has no episode cap .*--max-steps"),
        ("FrozenLake-v1", {"colour": 1}, r"cannot make the gymnasium env 'FrozenLake-v1'"),
        ("NoSuchEnv-v0", {}, r"cannot make the gymnasium env 'NoSuchEnv-v0'"),
    ],
)
def test_envs_that_cannot_be_levels_are_refused_with_the_reason(gym_id, kwargs, message):
    with pytest.raises(ValueError, match=message):
        register_gym_env(gym_id, kwargs=kwargs)


def test_an_env_without_a_cap_takes_one():
    env_id = register_gym_env("CliffWalking-v1", max_steps=500)
    assert get_level(env_id).max_steps == 500 and tabular_model(env_id).max_steps == 500


def test_erpo_train_adapts_a_users_policy_on_a_users_env_and_writes_the_table(tmp_path, capsys):
    pi = _stock_optimum(tmp_path)
    env = ["FrozenLake-v1", "--env-kwarg", "is_slippery=false",
           "--env-kwarg", "desc=" + json.dumps(CHANGED)]
    assert erpo_main(["train", *env, "--base-policy", str(pi), "--total-frames", "30000",
                      "--json", "--logger", "none", "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # exact: the old policy walks into the new hole, the adapted one goes round it
    assert result["optimal_return"] == pytest.approx(V_STAR)
    assert result["base_return"] == 0.0 and result["converged"]
    table = load_table(result["policy_path"], n_states=16, n_actions=4)
    assert table_sha256(table) == result["table_sha256"]
    with open(result["curve_path"], "rb") as curve:  # the learning curve, drawn beside it
        assert result["curve_path"].endswith("curve.png") and curve.read(4) == b"\x89PNG"
    # the table evaluated again, on its own
    assert erpo_main(["eval", *env, "--policy", result["policy_path"], "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out.strip())
    assert evaluated["return"] == pytest.approx(result["final_return"])
    assert evaluated["greedy_return"] == pytest.approx(result["greedy_return"])
    assert evaluated["table_sha256"] == result["table_sha256"] and evaluated["converged"]


def test_erpo_train_refuses_a_base_level_policy_for_a_users_env(tmp_path, capsys):
    assert erpo_main(["train", "FrozenLake-v1", "--total-frames", "300", "--logger", "none",
                      "--log-dir", str(tmp_path)]) == 2
    assert "--base-policy FILE" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ["qlearning", "rmax", "rmax-b", "mbie-eb-b"])
def test_the_tabular_baselines_run_on_a_users_env_against_its_base_policy(tmp_path, capsys,
                                                                          algo):
    pi = _stock_optimum(tmp_path)
    env = ["FrozenLake-v1", "--env-kwarg", "is_slippery=false",
           "--env-kwarg", "desc=" + json.dumps(CHANGED)]
    assert erpo_main(["train", *env, "--algo", algo, "--base-policy", str(pi),
                      "--total-frames", "4000", "--json", "--logger", "none",
                      "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["env"] == "FrozenLake-v1" and result["algo"] == algo
    # exact, against the user's old policy: it walks into the new hole
    assert result["optimal_return"] == pytest.approx(V_STAR) and result["base_return"] == 0.0
    if algo != "qlearning":  # the model-based explorers find the way round within the budget
        assert result["converged"] and result["frames_to_converge"] < 4000
    # the deep baselines and qlearning-b need a family's base level; a base policy is needed
    assert erpo_main(["train", *env, "--algo", "qlearning-b", "--base-policy", str(pi)]) == 2
    assert "the tabular baselines do: qlearning, rmax" in capsys.readouterr().err
    assert erpo_main(["train", *env, "--algo", algo]) == 2
    assert "give the policy that was optimal before the change" in capsys.readouterr().err


class _Planted:
    """Unpickling this writes a file: the proof that a load ran code."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_table_files_never_run_code_and_bad_ones_are_named(tmp_path):
    marker = tmp_path / "ran"
    cases = {}
    cases["planted.pt"] = lambda p: torch.save({"policy": _Planted(str(marker))}, p)
    cases["planted.npy"] = lambda p: p.write_bytes(pickle.dumps(_Planted(str(marker))))
    cases["garbage.pt"] = lambda p: p.write_bytes(b"\x00 not a table")
    cases["empty.pt"] = lambda p: p.write_bytes(b"")
    for name, write in cases.items():
        path = tmp_path / name
        write(path)
        with pytest.raises(ValueError, match=str(path)):
            load_table(path, n_states=2, n_actions=2)
    assert not marker.exists()
    with pytest.raises(ValueError, match=r"shape \[3, 2\].*must be \[2, 2\]"):
        load_table(save_table(tmp_path / "big.pt", torch.full((3, 2), 0.5)), n_states=2, n_actions=2)
    with pytest.raises(ValueError, match="probability distribution"):
        load_table(save_table(tmp_path / "bad.pt", torch.ones(2, 2)), n_states=2, n_actions=2)
    with pytest.raises(ValueError, match="no policy file"):
        load_table(tmp_path / "missing.pt", n_states=2, n_actions=2)


def test_a_saved_table_reads_back_exactly(tmp_path):
    table = torch.softmax(torch.randn(5, 3, generator=torch.Generator().manual_seed(0)), -1)
    path = save_table(tmp_path / "t.pt", table, w=torch.tensor(0.0))
    back = load_table(path, n_states=5, n_actions=3)
    assert torch.equal(back, table) and table_sha256(back) == table_sha256(table)
    assert set(torch.load(path, weights_only=True)) == {"policy", "w"}
    assert not list(tmp_path.glob(".t.pt.*"))  # no temporary file left


def _lake(tmp_path, name, size, holes=()):
    rows = [list("F" * size) for _ in range(size)]
    rows[0][0], rows[-1][-1] = "S", "G"
    for r, c in holes:
        rows[r][c] = "H"
    path = tmp_path / f"{name}.txt"
    path.write_text("\n".join("".join(row) for row in rows) + "\n")
    return path


def test_an_old_and_a_new_map_of_any_size(tmp_path, capsys):
    # the old 12x12 lake is open: the base policy goes down the left edge, which the new one cuts
    old = _lake(tmp_path, "old", 12)
    new = _lake(tmp_path, "new", 12, holes=[(6, 0), (6, 1)])
    assert erpo_main(["train", "erpo/FrozenLake", "--base-layout", str(old), "--layout", str(new),
                      "--total-frames", "30000", "--json", "--logger", "none",
                      "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["optimal_return"] == pytest.approx(0.99**21)  # 22 steps, around the holes
    assert result["base_return"] == 0.0 and result["converged"]
    # maps of two sizes cannot share a base policy
    other = _lake(tmp_path, "small", 10)
    assert erpo_main(["train", "erpo/FrozenLake", "--base-layout", str(old), "--layout",
                      str(other), "--total-frames", "300", "--logger", "none",
                      "--log-dir", str(tmp_path / "runs")]) == 2
    assert "a layout must have the size of its base level" in capsys.readouterr().err
    assert erpo_main(["train", "erpo/FrozenLake", "--base-layout", str(old)]) == 2
    assert "--base-layout (the old map) needs --layout" in capsys.readouterr().err


def test_deep_policies_become_tables_state_by_state(tmp_path):
    from stable_baselines3 import DQN, PPO
    from tensordict import TensorDict

    from erpo_torchrl.baselines.common import make_actor_critic
    from erpo_torchrl.builders import make_env_for
    from erpo_torchrl.modules import policy_table

    env = make_env_for("erpo/FrozenLake-L1-v0")
    actor, _ = make_actor_critic(env, hidden=[8])
    table = policy_table(actor, n_states=100, n_actions=4)
    for s in (0, 37, 99):  # each row is the actor's own distribution at that state
        one = actor.module[0](TensorDict({"observation": torch.eye(100, dtype=torch.int64)[s]}, []))
        torch.testing.assert_close(table[s], one["logits"].softmax(-1).float())
    gym_env = gym.make("FrozenLake-v1")
    sb3 = PPO("MlpPolicy", gym_env, seed=0)
    table = policy_table(sb3, n_states=16, n_actions=4)
    for s in (0, 5, 15):
        obs, _ = sb3.policy.obs_to_tensor(np.array([s]))
        probs = sb3.policy.get_distribution(obs).distribution.probs[0]
        torch.testing.assert_close(table[s], probs.detach().float())
    q = DQN("MlpPolicy", gym_env, seed=0)
    greedy = policy_table(q, n_states=16, n_actions=4)
    assert ((greedy == 1).sum(-1) == 1).all()  # one-hot: the greedy action of its Q-network
    assert int(greedy[3].argmax()) == int(q.predict(3, deterministic=True)[0])
    # a table as a callable, and refusals that say what was expected
    assert torch.equal(policy_table(lambda s: torch.full((len(s), 2), 0.5), n_states=3,
                                    n_actions=2), torch.full((3, 2), 0.5))
    with pytest.raises(ValueError, match=r"shape \[100, 4\], expected \[16, 4\]"):
        policy_table(lambda s: torch.full((100, 4), 0.25), n_states=16, n_actions=4)
    with pytest.raises(ValueError, match="must be a TorchRL module, a stable-baselines3 model"):
        policy_table(42, n_states=16, n_actions=4)


def test_saved_torchrl_policies_are_base_policies_read_without_pickle(tmp_path, capsys):
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.data import OneHot
    from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, QValueActor

    from erpo_torchrl.modules import save_torchrl_policy, torchrl_policy_table

    torch.manual_seed(0)
    q_actor = QValueActor(MLP(in_features=16, out_features=4, num_cells=[32, 32],
                              activation_class=torch.nn.ReLU), in_keys=["observation"],
                          spec=OneHot(4))
    logits = TensorDictModule(MLP(in_features=16, out_features=4, num_cells=[16]),
                              ["observation"], ["logits"])
    categorical = ProbabilisticActor(logits, in_keys=["logits"], spec=OneHot(4),
                                     distribution_class=OneHotCategorical)
    for actor, name in ((q_actor, "dqn.pt"), (categorical, "ppo.pt")):
        path = save_torchrl_policy(actor, tmp_path / name)
        table = torchrl_policy_table(path, n_states=16, n_actions=4)
        for s in range(16):  # against the actor itself, state by state (its MLP reads floats)
            out = actor(TensorDict({"observation": torch.eye(16)[s]}, []))
            expected = (torch.nn.functional.one_hot(out["action_value"].argmax(), 4).float()
                        if name == "dqn.pt" else out["logits"].softmax(-1))
            torch.testing.assert_close(table[s], expected.detach().float())
    assert torch.load(tmp_path / "dqn.pt", weights_only=True)["activation"] == "ReLU"
    # as --base-policy of erpo train: tabulated over the env's states, then adapted
    assert erpo_main(["train", "FrozenLake-v1", "--env-kwarg", "is_slippery=false",
                      "--base-policy", str(tmp_path / "dqn.pt"), "--total-frames", "600",
                      "--json", "--logger", "none", "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    pi_star = torch.load(result["policy_path"], weights_only=True)["pi_star"]
    torch.testing.assert_close(pi_star, torchrl_policy_table(tmp_path / "dqn.pt", n_states=16,
                                                             n_actions=4))
    # refusals that name the file and what was expected
    with pytest.raises(ValueError, match=r"dqn.pt: the network's layer sizes are \[16, 32, 32, "
                       r"4\]; the env has 100 states .* must run from 100 to 4"):
        torchrl_policy_table(tmp_path / "dqn.pt", n_states=100, n_actions=4)
    torch.save(q_actor.state_dict(), tmp_path / "bare.pt")  # the spec left out
    with pytest.raises(ValueError, match=r"bare.pt holds a network's state dict, not a table: "
                       r"save a TorchRL policy as \{'state_dict'"):
        load_table(tmp_path / "bare.pt", n_states=16, n_actions=4)
    torch.save({"state_dict": q_actor.state_dict(), "kind": "q-value", "activation": "Swish"},
               tmp_path / "odd.pt")
    with pytest.raises(ValueError, match=r"odd.pt: activation must be one of .*got 'Swish'"):
        torchrl_policy_table(tmp_path / "odd.pt", n_states=16, n_actions=4)
    with pytest.raises(ValueError, match=r"layers besides Linear are \['Dropout', 'Tanh'\]"):
        save_torchrl_policy(torch.nn.Sequential(torch.nn.Linear(16, 4), torch.nn.Tanh(),
                                                torch.nn.Dropout()), tmp_path / "x.pt",
                            kind="q-value")


class _Corridor(gym.Env):
    """A discrete env with no model: a corridor of ``length`` cells, the last pays 1 and ends."""

    action_space = gym.spaces.Discrete(2)  # 0 left, 1 right

    def __init__(self, length=4):
        super().__init__()
        self.length = length
        self.observation_space = gym.spaces.Discrete(length)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = 0
        return 0, {}

    def step(self, action):
        self.s = max(0, min(self.length - 1, self.s + (1 if action == 1 else -1)))
        end = self.s == self.length - 1
        return self.s, float(end), end, False, {}


def test_monte_carlo_estimates_agree_with_the_exact_value_where_both_exist():
    from erpo_torchrl.trainers.evaluation import monte_carlo_return

    model = TabularModel.from_toy_text(gym.make("FrozenLake-v1"), gamma=0.99)  # slippery
    table = torch.softmax(torch.randn(16, 4, generator=torch.Generator().manual_seed(1)), -1)
    table[:, 1:3] += 1.0  # mostly down and right
    table = table / table.sum(-1, keepdim=True)
    exact = evaluate_policy(model, table)
    mean, stderr = monte_carlo_return(lambda: gym.make("FrozenLake-v1"), table, episodes=4_000,
                                      gamma=0.99, seed=0)
    assert 0 < stderr < 0.02 and abs(mean - exact) < 4 * stderr


def test_an_env_without_a_model_is_trained_and_estimated_by_monte_carlo(tmp_path, capsys):
    if "Corridor-v0" not in gym.registry:
        gym.register("Corridor-v0", entry_point=_Corridor, max_episode_steps=20)
    uniform = tmp_path / "uniform.npy"
    np.save(uniform, np.full((4, 2), 0.5))
    assert erpo_main(["train", "Corridor-v0", "--base-policy", str(uniform), "--total-frames",
                      "3000", "--num-envs", "2", "--frames-per-batch", "100", "--json",
                      "--logger", "none", "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["evaluation"] == "monte-carlo" and result["mc_episodes"] == 1_000
    assert result["optimal_return"] is None and result["converged"] is None
    # the greedy policy walks right: three steps, exactly 0.99**2, with no spread
    assert result["greedy_return"] == pytest.approx(0.99**2)
    assert result["greedy_return_stderr"] == pytest.approx(0, abs=1e-12)
    assert 0 < result["base_return"] < 0.99**2
    with pytest.raises(SystemExit):
        erpo_main(["eval", "Corridor-v0"])  # --policy is required
    assert erpo_main(["eval", "Corridor-v0", "--policy", str(uniform), "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert evaluated["evaluation"] == "monte-carlo" and evaluated["optimal_return"] is None
    assert evaluated["return"] == pytest.approx(result["base_return"])  # the same 1,000 episodes
    if "EndlessCorridor-v0" not in gym.registry:
        gym.register("EndlessCorridor-v0", entry_point=_Corridor)  # no TimeLimit
    assert erpo_main(["train", "EndlessCorridor-v0", "--base-policy", str(uniform)]) == 2
    assert "has no model and no episode cap" in capsys.readouterr().err


def test_an_env_without_a_model_takes_make_kwargs_and_a_cap(tmp_path, capsys):
    if "EndlessCorridor-v0" not in gym.registry:
        gym.register("EndlessCorridor-v0", entry_point=_Corridor)  # no TimeLimit
    uniform = tmp_path / "uniform.npy"
    np.save(uniform, np.full((6, 2), 0.5))
    user_env = ["EndlessCorridor-v0", "--env-kwarg", "length=6", "--max-steps", "30"]
    assert erpo_main(["train", *user_env, "--base-policy", str(uniform), "--total-frames", "3000",
                      "--num-envs", "2", "--frames-per-batch", "100", "--json", "--logger",
                      "none", "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["evaluation"] == "monte-carlo" and result["max_steps"] == 30
    assert result["greedy_return"] == pytest.approx(0.99**4)  # five steps right: length 6
    assert erpo_main(["eval", *user_env, "--policy", result["policy_path"], "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert evaluated["greedy_return"] == pytest.approx(0.99**4) and evaluated["max_steps"] == 30
    assert erpo_main(["eval", *user_env, "--policy", str(tmp_path / "missing.npy")]) == 2
    assert "no policy file" in capsys.readouterr().err


def test_a_module_id_is_imported_from_the_working_directory(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "my_lakes.py").write_text(
        "import gymnasium as gym\n"
        "from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv\n"
        "gym.register('MyLake-v0', entry_point=FrozenLakeEnv, max_episode_steps=100,\n"
        "             kwargs={'is_slippery': False})\n"
    )
    erpo = Path(sys.executable).with_name("erpo")  # the console script, as a user runs it
    done = subprocess.run([str(erpo), "eval", "my_lakes:MyLake-v0", "--policy",
                           str(_stock_optimum(tmp_path)), "--json"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["evaluation"] == "exact" and result["converged"] is True


def test_export_writes_a_torchrl_actor_that_is_a_base_policy_again(tmp_path, capsys):
    from erpo_torchrl.export import is_actor_file, load_actor
    from erpo_torchrl.modules import policy_table

    model = tabular_model("erpo/FrozenLake-L2-v0")
    optimum = save_table(tmp_path / "optimum.pt", value_iteration(model).policy.float())
    actor_path = tmp_path / "actor.pt"
    assert erpo_main(["export", "erpo/FrozenLake-L2-v0", "--policy", str(optimum), "--out",
                      str(actor_path), "--json"]) == 0
    exported = json.loads(capsys.readouterr().out.strip())
    assert exported["actor_return"] == pytest.approx(exported["optimal_return"], rel=0.01)
    assert is_actor_file(actor_path) and not is_actor_file(optimum)
    table = policy_table(load_actor(actor_path), n_states=100, n_actions=4)
    assert evaluate_policy(model, table) == pytest.approx(exported["actor_return"])
    # the actor as the base policy of a run: tabulated, so the base return is the actor's
    assert erpo_main(["train", "erpo/FrozenLake-L2-v0", "--base-policy", str(actor_path),
                      "--total-frames", "300", "--json", "--logger", "none",
                      "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["base_return"] == pytest.approx(exported["actor_return"], rel=1e-5)
    # an actor file of another version is refused, naming it
    content = torch.load(actor_path, weights_only=True)
    torch.save({**content, "version": 99}, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="future.pt is an actor file of version 99"):
        load_actor(tmp_path / "future.pt")


def test_a_stable_baselines3_model_file_is_a_base_policy_read_without_pickle(tmp_path, capsys):
    import base64
    import zipfile

    from stable_baselines3 import PPO

    from erpo_torchrl.modules import policy_table
    from erpo_torchrl.modules.sb3_file import sb3_table

    env = ["FrozenLake-v1", "--env-kwarg", "is_slippery=false",
           "--env-kwarg", "desc=" + json.dumps(CHANGED)]
    sb3 = PPO("MlpPolicy", gym.make("FrozenLake-v1", is_slippery=False), seed=0, n_steps=64,
              batch_size=32)
    sb3.learn(128)
    sb3.save(tmp_path / "ppo.zip")
    expected = policy_table(sb3, n_states=16, n_actions=4)
    torch.testing.assert_close(sb3_table(tmp_path / "ppo.zip", n_states=16, n_actions=4),
                               expected)
    assert erpo_main(["train", *env, "--base-policy", str(tmp_path / "ppo.zip"), "--total-frames",
                      "300", "--json", "--logger", "none", "--log-dir", str(tmp_path / "runs")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model = tabular_model(register_gym_env("FrozenLake-v1",
                                           kwargs={"is_slippery": False, "desc": CHANGED}))
    assert result["base_return"] == pytest.approx(evaluate_policy(model, expected), rel=1e-5)
    # the pickled entries of the file are never unpickled: a planted one does not run
    marker = tmp_path / "ran"
    planted = tmp_path / "planted.zip"
    with zipfile.ZipFile(tmp_path / "ppo.zip") as src, zipfile.ZipFile(planted, "w") as dst:
        for name in src.namelist():
            content = src.read(name)
            if name == "data":
                data = json.loads(content)
                payload = base64.b64encode(pickle.dumps(_Planted(str(marker)))).decode()
                data["policy_class"][":serialized:"] = payload
                content = json.dumps(data).encode()
            dst.writestr(name, content)
    torch.testing.assert_close(sb3_table(planted, n_states=16, n_actions=4), expected)
    assert not marker.exists()
    with pytest.raises(ValueError, match=r"observation_space is Discrete\(16\), the env's Discrete\(9\)"):
        sb3_table(tmp_path / "ppo.zip", n_states=9, n_actions=4)
    (tmp_path / "garbage.zip").write_bytes(b"PK not a zip")
    with pytest.raises(ValueError, match="garbage.zip is not a stable-baselines3 model file"):
        sb3_table(tmp_path / "garbage.zip", n_states=16, n_actions=4)


def test_export_to_stable_baselines3_gives_a_model_that_reads_back_and_loads(tmp_path, capsys):
    from stable_baselines3 import PPO

    model = tabular_model("erpo/FrozenLake-L2-v0")
    optimum = save_table(tmp_path / "optimum.pt", value_iteration(model).policy.float())
    out = tmp_path / "model.zip"
    assert erpo_main(["export", "erpo/FrozenLake-L2-v0", "--policy", str(optimum), "--to", "sb3",
                      "--out", str(out), "--json"]) == 0
    exported = json.loads(capsys.readouterr().out.strip())
    assert exported["actor_return"] == pytest.approx(exported["optimal_return"], rel=0.01)
    loaded = PPO.load(out)  # stable-baselines3's own reader takes it too (a file of ours)
    assert int(loaded.predict(0, deterministic=True)[0]) == model_action(model, 0)


def model_action(model, state):
    """The optimal action at ``state`` of a model (value iteration's greedy policy)."""
    return int(value_iteration(model).policy[state].argmax())


class _Loop(gym.Env):
    """A discrete env whose episodes never end: two states, no terminal one."""

    observation_space = gym.spaces.Discrete(2)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, **make_kwargs):
        super().__init__()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        return int(action), 0.0, False, False, {}


def test_a_run_whose_episodes_never_end_stops_with_the_reason():
    from erpo_torchrl.builders import EnvMaker
    from erpo_torchrl.options import ERPOConfig
    from erpo_torchrl.run import build_run
    from erpo_torchrl.trainers.evaluation import NoEpisodeEndedError

    if "Loop-v0" not in gym.registry:
        gym.register("Loop-v0", entry_point=_Loop)  # no TimeLimit, no model
    run = build_run(EnvMaker("Loop-v0", backend="gym", num_envs=2), pi_star="uniform",
                    config=ERPOConfig(total_frames=30_000, num_envs=2, frames_per_batch=1_000))
    with pytest.raises(NoEpisodeEndedError, match=r"no episode ended in 10000 steps of any env "
                       r"copy: the env has no episode cap"):
        run.train()


def test_a_cap_longer_than_the_run_is_refused_when_no_episode_ended(tmp_path, capsys):
    if "LongLoop-v0" not in gym.registry:
        gym.register("LongLoop-v0", entry_point=_Loop, max_episode_steps=5_000)
    assert erpo_main(["train", "LongLoop-v0", "--base-policy", "uniform", "--total-frames",
                      "2000", "--num-envs", "2", "--frames-per-batch", "200", "--logger", "none",
                      "--log-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert "no episode ended in the whole run (1000 steps of each env copy; the env's episode " \
           "cap is 5000 steps)" in err and "--max-steps" in err
