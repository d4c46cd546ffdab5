"""The baselines: every one trains, is evaluated exactly, and runs from `erpo train --algo`."""

import json
import shutil

import pytest
import torch
from tensordict import TensorDict

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.baselines import BASELINES, train_baseline
from erpo_torchrl.baselines.common import epsilon_greedy_table, load_hparams
from erpo_torchrl.baselines.ppo_dr import make_mixture_env, mixture_model
from erpo_torchrl.baselines.qlearning import QTablePolicy
from erpo_torchrl.cli import main
from erpo_torchrl.envs import tabular_model
from erpo_torchrl.tabular import evaluate_policy, greedy_policy, value_iteration

FIELDS = {"env", "algo", "seed", "frames", "frames_to_converge", "wall_s", "final_return",
          "greedy_return", "optimal_return", "base_return", "converged"}
WITH_PRETRAINING = {"ppo-b", "a2c-b", "dqn-b", "ppo-dr", "ppo-bc", "qlearning-b"}


def small(algo: str, total_frames: int) -> dict:
    """Hyperparameters that make a few thousand frames several updates of ``algo``."""
    base = algo.removeprefix("sb3-").split("-")[0]
    hparams = {"total_frames": total_frames, "num_envs": 2, "eval_interval_frames": 256}
    hparams.update({
        "ppo": {"n_steps": 128, "n_epochs": 2},
        "a2c": {"n_steps": 16},
        "dqn": {"learning_starts": 256},
        "qlearning": {"frames_per_batch": 256},
        "rmax": {},
        "mbie": {},
    }[base])
    if algo == "ppo-bc":
        hparams["bc_steps"] = 100
    if algo.endswith("-b") and base not in ("qlearning", "rmax", "mbie"):
        hparams["pretrain_frames"] = 1024
    return hparams


# CliffWalking: 72 states, and a reward at every step, so that a few thousand frames change
# every learner's policy (FrozenLake pays nothing before the first success)
@pytest.mark.parametrize("algo", BASELINES)
def test_every_baseline_trains_and_is_evaluated_exactly(algo):
    env_id = "erpo/CliffWalking-L1-v0"
    result = train_baseline(env_id, algo, seed=1, hparams=small(algo, 2048))
    assert FIELDS <= set(result) and result["algo"] == algo and result["env"] == env_id
    assert result["frames"] >= 2048
    assert ("pretrain_frames" in result) == (algo in WITH_PRETRAINING)
    # training changed the policy
    assert (result["policy"] - result["initial_policy"]).abs().max() > 1e-4
    # the returns are the exact ones of the final table on the level's model
    model = tabular_model(env_id)
    table = result["policy"].double()
    assert result["final_return"] == pytest.approx(evaluate_policy(model, table), rel=1e-4)
    assert result["greedy_return"] == pytest.approx(
        evaluate_policy(model, greedy_policy(table)), rel=1e-4)
    assert result["optimal_return"] == value_iteration(model).optimal_return


def test_tabulated_tables_are_the_acting_policies():
    # PPO: the table is the actor's distribution at each state
    result = train_baseline("erpo/FrozenLake-L1-v0", "ppo", hparams=small("ppo", 256))
    assert result["policy"].shape == (100, 4)
    assert torch.allclose(result["policy"].sum(-1), torch.ones(100))
    # Q-learning: the acting frequencies are the epsilon-greedy table, ties shared
    policy = QTablePolicy(3, 4, q=torch.tensor([[1.0, 1.0, 0.0, 0.0]] * 3), epsilon=0.2)
    observation = torch.nn.functional.one_hot(torch.zeros(40_000, dtype=torch.int64), 3)
    actions = policy(TensorDict({"observation": observation}, [40_000]))["action"]
    frequencies = actions.double().mean(0)
    expected = policy.table()[0]
    assert torch.allclose(expected, torch.tensor([0.45, 0.45, 0.05, 0.05], dtype=torch.float64))
    assert torch.allclose(frequencies, expected, atol=0.01)
    assert torch.allclose(epsilon_greedy_table(torch.tensor([[0.0, 2.0]]), 0.0),
                          torch.tensor([[0.0, 1.0]], dtype=torch.float64))


def test_warm_start_that_is_already_optimal_converges_at_frame_zero():
    # Q* of level 0 on level 0 is a fixed point of Q-learning under deterministic dynamics
    result = train_baseline("erpo/FrozenLake-L0-v0", "qlearning-b", hparams={"total_frames": 2048})
    assert result["frames_to_converge"] == 0 and result["converged"]
    assert result["pretrain_frames"] == 0


@pytest.mark.parametrize("algo", ["ppo", "dqn", "qlearning", "ppo-dr"])
def test_gym_backend(algo):
    result = train_baseline("erpo/FrozenLake-L1-v0", algo, backend="gym",
                            hparams=dict(small(algo, 512), num_envs=1))
    assert result["backend"] == "gym" and result["frames"] >= 512


def test_ppo_dr_trains_on_a_mixture_and_reports_every_level():
    ids = [f"erpo/FrozenLake-L{k}-v0" for k in range(4)]
    model = mixture_model(ids)
    assert model.n_states == 400 and model.start.sum() == pytest.approx(1.0)
    assert model.start.reshape(4, 100).sum(-1).tolist() == pytest.approx([0.25] * 4)
    env = make_mixture_env(ids, backend="tabular", num_envs=3)
    assert env.reset()["observation"].shape == (3, 100)  # the level is hidden
    result = train_baseline("erpo/FrozenLake-L2-v0", "ppo-dr", hparams=small("ppo", 512))
    assert sorted(result["per_level"]) == ids
    assert result["per_level"]["erpo/FrozenLake-L2-v0"]["return"] == pytest.approx(
        result["final_return"], rel=1e-4)


def test_hyperparameter_files():
    # the appendix's per-family values over the defaults
    assert load_hparams("a2c", "FrozenLake")["n_steps"] == 250
    assert load_hparams("a2c", "Taxi")["n_steps"] == 5
    assert load_hparams("dqn", "CliffWalking")["learning_starts"] == 1000
    assert load_hparams("dqn", "SomethingElse")["learning_starts"] == 50000
    assert load_hparams("ppo", "Taxi")["n_steps"] == 4096
    assert load_hparams("ppo", "FrozenLake", variant="ppo-bc")["bc_smoothing"] == 0.1
    with pytest.raises(ValueError, match="'lr' is not a hyperparameter of ppo"):
        load_hparams("ppo", "FrozenLake", overrides={"lr": 1})
    with pytest.raises(ValueError, match="algo must be one of"):
        load_hparams("sac", "FrozenLake")


def test_bad_values_are_named():
    with pytest.raises(ValueError, match="learning_rate must be a finite number > 0, got -1"):
        train_baseline("erpo/FrozenLake-L1-v0", "ppo", hparams={"learning_rate": -1})
    with pytest.raises(ValueError, match="batch_size must divide num_envs \\* n_steps = 4096, got 100"):
        train_baseline("erpo/FrozenLake-L1-v0", "ppo", hparams={"batch_size": 100})
    with pytest.raises(ValueError, match="algo must be one of ppo, a2c"):
        train_baseline("erpo/FrozenLake-L1-v0", "sac")
    with pytest.raises(ValueError, match="compile must be true, false or 'auto', got 'yes'"):
        train_baseline("erpo/FrozenLake-L1-v0", "ppo", hparams={"compile": "yes"})
    for algo in ("qlearning", "ppo", "ppo-dr", "dqn-b"):
        with pytest.raises(ValueError, match="backend must be one of"):
            train_baseline("erpo/FrozenLake-L1-v0", algo, backend="ray")


def test_compile_auto_compiles_long_runs_only(monkeypatch):
    from erpo_torchrl.baselines.common import COMPILE_FROM_FRAMES, compiles

    assert compiles("auto", COMPILE_FROM_FRAMES) is (shutil.which("g++") is not None)
    assert not compiles("auto", COMPILE_FROM_FRAMES - 1)
    assert compiles(True, 1) and compiles("True", 1) and not compiles("false", 10**9)
    monkeypatch.setenv("CXX", "no-such-compiler")
    assert not compiles("auto", 10**9)


def test_compiled_ppo_makes_the_updates_of_eager_ppo():
    """torch.compile changes how the loss is computed, not what: the same minibatches give the
    same networks, up to float rounding."""
    tables = {}
    for compiled in (False, True):
        result = train_baseline("erpo/FrozenLake-L1-v0", "ppo", seed=0, hparams={
            "total_frames": 2048, "n_steps": 128, "n_epochs": 2, "compile": compiled})
        assert result["updates"] == 2 * 2 * 1024 // 64
        tables[compiled] = result["policy"]
        learned = (result["policy"] - result["initial_policy"]).abs().max()
        assert learned > 1e-3  # ten times the tolerance below
    assert torch.allclose(tables[True], tables[False], atol=1e-4)


def test_qlearning_pushes_its_table_and_epsilon_to_a_collector_with_its_own_copy():
    # the collector's policy is another module than the objective's: the trainer pushes the
    # table and the annealed epsilon after every batch (a collector sharing it needs no push)
    import copy

    from erpo_torchrl.baselines.qlearning import LinearEpsilon, QLearningLoss, QLearningTrainer
    from erpo_torchrl.builders import make_collector, make_env_for

    torch.manual_seed(0)
    policy = QTablePolicy(72, 4, epsilon=1.0)  # CliffWalking: a reward at every step
    own = copy.deepcopy(policy)
    collector = make_collector(make_env_for("erpo/CliffWalking-L1-v0", num_envs=4), own, 256)
    assert collector.policy is own
    schedule = LinearEpsilon(policy, initial=1.0, final=0.1, frames=512)
    trainer = QLearningTrainer(collector=collector, total_frames=1024,
                               loss_module=QLearningLoss(policy), epsilon_schedule=schedule, seed=0)
    trainer.train()
    assert policy.q.abs().sum() > 0 and torch.equal(own.q, policy.q)
    assert float(own.epsilon) == float(policy.epsilon) == pytest.approx(0.1)


@pytest.mark.parametrize("algo", BASELINES)
def test_cli_prints_the_json_of_every_algo(algo, capsys):
    code = main(["train", "erpo/FrozenLake-L1-v0", "--algo", algo, "--total-frames", "512",
                 "--num-envs", "1", "--json", "--logger", "none", "--seed", "2"])
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert FIELDS <= set(result) and result["algo"] == algo and result["seed"] == 2
    assert result["frames"] >= 512 and result["config"]["num_envs"] == 1
    assert result["optimal_return"] == pytest.approx(0.99**17)
    assert ("pretrain_frames" in result) == (algo in WITH_PRETRAINING)


def test_cli_rejects_erpo_options_for_a_baseline(capsys):
    assert main(["train", "erpo/FrozenLake-L1-v0", "--algo", "dqn", "--w", "0.3"]) == 2
    assert "--w: options of --algo erpo only, not of dqn" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: invalid choice
        main(["train", "erpo/FrozenLake-L1-v0", "--algo", "nope"])
