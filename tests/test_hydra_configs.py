"""ERPO's Hydra configs beside TorchRL's, and the trainers/ entry points, as a user runs them."""

import dataclasses
import functools
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from torchrl.collectors import Collector, MultiSyncCollector

from erpo_torchrl.baselines.common import load_hparams
from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl.trainers.checkpoint import checkpoint_frames
from erpo_torchrl.options import ERPOConfig, default_config
from erpo_torchrl.envs import base_policy
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.builders import EnvMaker
from erpo_torchrl.run import adapt
from erpo_torchrl.trainers import ERPOTrainer
from erpo_torchrl import hydra_configs as C
from erpo_torchrl.hydra_configs import erpo as CE

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "trainers" / "erpo" / "train.py"
SHIPPED = sorted((ROOT / "trainers").glob("*/config/*.yaml"))


def _compose(config_dir: Path, overrides=(), name: str = "config"):
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


def _erpo(overrides=()):
    return _compose(TRAIN.parent / "config", ["trainer.progress_bar=false", *overrides])


def _without(result: dict, *keys) -> dict:
    return {k: v for k, v in result.items() if k not in {"wall_s", "policy", "policy_path", "curve_path", "curve", *keys}}


def test_erpo_configs_are_stored_beside_torchrl_ones():
    repo = ConfigStore.instance().repo
    for group, names in {
        "trainer": ["erpo", "ppo", "dqn", "a2c"],
        "loss": ["erpo", "ppo", "dqn"],
        "model": ["tabular_policy"],
        "env": ["erpo_gym", "gym", *(C.env_config_name(f) for f in C.families())],
        "collector": ["sync", "multi_sync"],
        "logger": ["csv", "tensorboard"],
    }.items():
        for name in names:
            assert f"{name}.yaml" in repo[group], (group, name)
    # the env configs follow the registry's families
    assert {"FrozenLake", "FrozenLakeSlippery", "CliffWalking", "Taxi"} <= set(C.families())
    assert C.env_config_name("FrozenLake") == "erpo_frozenlake"


def test_every_erpo_hyperparameter_is_a_config_field():
    """No default is written twice, and none is unreachable: every ERPOConfig field is a field
    of exactly one node, and every loss option of ERPOConfig is one of the loss node."""
    names = {
        "loss": {f.name for f in dataclasses.fields(C.ERPOLossConfig)} - {"gamma"},
        "model": {"w"},
        "env": {"num_envs"},
        "collector": {"frames_per_batch"},
        "trainer": {"total_frames", "eval_interval", "stop_at_optimum"},
    }
    names["loss"] = {n for n in names["loss"] if not n.startswith("_")}
    assert names["loss"] == set(ERPOConfig().loss_kwargs())
    reachable = set().union(*names.values())
    assert reachable == {f.name for f in dataclasses.fields(ERPOConfig)}
    for node, fields in (
        (C.TabularPolicyConfig, names["model"]),
        (C.ERPOEnvConfig, names["env"]),
        (C.ERPOTrainerConfig, names["trainer"]),
    ):
        assert fields <= {f.name for f in dataclasses.fields(node)}


@pytest.mark.parametrize("config", SHIPPED, ids=lambda p: f"{p.parts[-3]}/{p.name}")
def test_every_shipped_config_composes_and_instantiates(config, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the CSV logger writes under runs/
    cfg = _compose(config.parent, ["trainer.progress_bar=false"], name=config.stem)
    trainer = instantiate(cfg.trainer)
    assert trainer.total_frames > 0
    if isinstance(trainer, ERPOTrainer):
        run = trainer.erpo_run
        assert isinstance(trainer.collector, Collector)
        assert isinstance(trainer.loss_module, ERPOLoss) and trainer.policy is run.policy
        assert run.config == default_config(run.spec.family)  # nothing set: the family's defaults
    else:  # a baseline (trainers/ppo, a2c, dqn): nothing set, the hyperparameter file's values
        assert isinstance(trainer, C.BaselineRun) and trainer.algo == config.parts[-3]
        assert trainer.hparams == {}
        assert trainer.config == load_hparams(trainer.algo, "FrozenLake")


@pytest.mark.parametrize("family", C.families())
def test_every_family_env_config_composes_and_instantiates(family):
    cfg = _erpo([f"env={C.env_config_name(family)}", "env.level=2", "env.num_envs=3"])
    make_env = instantiate(cfg.env)
    assert isinstance(make_env, EnvMaker)
    assert make_env.env_id == f"erpo/{family}-L2-v0" and make_env.family == family
    env = make_env()
    assert env.batch_size == torch.Size([3])
    # the loss node is plain settings (nothing to instantiate), which the trainer reads
    assert instantiate(cfg.loss) == cfg.loss
    loss = C.make_erpo_loss(TabularPolicy.from_env(env), create_env_fn=make_env, **cfg.loss)
    assert isinstance(loss, ERPOLoss) and loss.options.alpha == default_config(family).alpha


def test_model_and_loss_nodes_build_what_build_run_builds():
    cfg = _erpo(["model.w=0.5", "loss.alpha=2", "loss.counting=occurrence"])
    make_env = instantiate(cfg.env)
    policy = C.make_tabular_policy(make_env, **cfg.model)
    assert float(policy.w) == 0.5 and policy.n_states == 100
    assert torch.equal(policy.pi_star, base_policy(make_env.env_id))
    loss = C.make_erpo_loss(policy, create_env_fn=make_env, **cfg.loss)
    assert (loss.options.alpha, loss.options.counting, loss.gamma) == (2.0, "occurrence", make_env.spec.gamma)
    assert loss.options.nu == default_config("FrozenLake").nu


def _hydra_result(overrides):
    trainer = instantiate(_erpo(["trainer.logger=null", *overrides]).trainer)
    return trainer.erpo_run.train()


@pytest.mark.parametrize(
    "overrides, flags",
    [
        (["env.level=1", "trainer.seed=3", "trainer.total_frames=3000"],
         ["erpo/FrozenLake-L1-v0", "--seed", "3", "--total-frames", "3000"]),
        (["env=erpo_taxi", "env.level=2", "trainer.seed=1", "trainer.total_frames=3000",
          "model.w=0.5", "loss.alpha=2.5", "loss.counting=occurrence", "env.num_envs=10",
          "collector.frames_per_batch=200", "loss.episodes_per_batch=5"],
         ["erpo/Taxi-L2-v0", "--seed", "1", "--total-frames", "3000", "--w", "0.5",
          "--alpha", "2.5", "--counting", "occurrence", "--num-envs", "10",
          "--frames-per-batch", "200", "--episodes-per-batch", "5"]),
    ],
    ids=["frozenlake-defaults", "taxi-options"],
)
def test_train_py_config_equals_erpo_train(overrides, flags, capsys):
    """One code path: the Hydra trainer and ``erpo train`` (adapt) build the same run."""
    result = _hydra_result(overrides)
    assert erpo_main(["train", *flags, "--json", "--logger", "none"]) == 0
    cli = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert _without(result) == _without(cli)
    assert result["updates"] > 0
    # and the adapted tables are the same
    direct = adapt(result["env"], seed=result["seed"], config=ERPOConfig(**cli["config"]))
    assert torch.equal(direct["policy"].pi_new, result["policy"].pi_new)


def test_train_py_multirun_sweep_logs_results_and_checkpoints(tmp_path, capsys):
    """train.py as a user runs it: a --multirun sweep over two levels, CSV logs, a checkpoint,
    and each job's result equal to erpo train's with the same seed and settings."""
    sweep = tmp_path / "sweep"
    subprocess.run(
        [sys.executable, str(TRAIN), "--multirun", "env.level=1,2", "trainer.seed=3",
         "trainer.total_frames=3000", "trainer.save_trainer_file=checkpoint",
         f"hydra.sweep.dir={sweep}"],
        capture_output=True, text=True, check=True, timeout=300, cwd=tmp_path,
    )
    assert (sweep / "multirun.yaml").is_file()
    for job, level in enumerate((1, 2)):
        run_dir = sweep / str(job)
        lines = (run_dir / "train.log").read_text().splitlines()
        result_line = next(text for text in lines if " - result: " in text)
        logged = json.loads(result_line.split(" - result: ")[1])
        assert logged == json.loads((run_dir / "result.json").read_text())
        assert erpo_main(["train", f"erpo/FrozenLake-L{level}-v0", "--seed", "3",
                          "--total-frames", "3000", "--json", "--logger", "none"]) == 0
        cli = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        # another process: exact evaluations may differ in the last bits
        logged, cli = _without(logged), _without(cli)
        assert logged.keys() == cli.keys()
        for key, value in cli.items():
            expected = pytest.approx(value, rel=1e-9) if isinstance(value, float) else value
            assert logged[key] == expected
        scalars = run_dir / "runs" / f"erpo_FrozenLake_L{level}_seed3" / "scalars"
        assert (scalars / "eval" / "greedy_return.csv").is_file()
        assert checkpoint_frames(run_dir / "checkpoint") == 3000


def test_help_lists_erpo_beside_torchrl_trainers():
    """What ``train.py --help`` lists per group, asked of Hydra's config loader (the help itself
    asks it once per group of TorchRL's large store: about 20 s, so it is not run here)."""
    with initialize_config_dir(config_dir=str(TRAIN.parent / "config"), version_base="1.3"):
        loader = GlobalHydra.instance().config_loader()
        groups = {g: set(loader.get_group_options(g, config_name="config"))
                  for g in ("trainer", "loss", "model", "env")}
    assert {"erpo", "ppo", "dqn", "a2c"} <= groups["trainer"]
    assert {"erpo", "ppo"} <= groups["loss"] and "tabular_policy" in groups["model"]
    assert {"erpo_frozenlake", "erpo_taxi", "erpo_cliffwalking", "erpo_gym", "gym"} <= groups["env"]


class _NoModelEnv(gym.Env):
    """A discrete env that exposes no model: two states, the second pays and ends."""

    observation_space = gym.spaces.Discrete(2)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, **make_kwargs):  # GymEnv passes frameskip
        super().__init__()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        return int(action), float(action), bool(action), False, {}


def test_users_gym_env_with_discrete_spaces(tmp_path, caplog):
    # an env with a model (a toy-text P table) is evaluated exactly, its make kwargs given
    cfg = ["env=erpo_gym", "env.env_id=FrozenLake-v1", "env.num_envs=2", "trainer.total_frames=600",
           "+env.kwargs.is_slippery=false"]
    with pytest.raises(InstantiationException, match=r"no base policy: set model.pi_star=uniform"):
        instantiate(_erpo(cfg).trainer)
    result = _hydra_result([*cfg, "model.pi_star=uniform"])
    assert result["frames"] >= 600 and result["optimal_return"] == pytest.approx(0.99**5)
    # a base policy from a file
    table = torch.zeros(16, 4)
    table[:, 2] = 1.0
    torch.save(table, tmp_path / "pi_star.pt")
    result = _hydra_result([*cfg, f"model.pi_star={tmp_path / 'pi_star.pt'}"])
    assert torch.equal(result["policy"].pi_star, table)
    torch.save(torch.ones(3, 4) / 4, tmp_path / "small.pt")
    with pytest.raises(InstantiationException, match=r"holds a table of shape \[3, 4\].*must be \[16, 4\]"):
        instantiate(_erpo([*cfg, f"model.pi_star={tmp_path / 'small.pt'}"]).trainer)
    # an env without a model runs, but is not evaluated exactly
    if "NoModel-v0" not in gym.registry:
        gym.register("NoModel-v0", entry_point=_NoModelEnv, max_episode_steps=10)
    plain = ["env=erpo_gym", "env.env_id=NoModel-v0", "env.num_envs=2", "trainer.total_frames=600",
             "model.pi_star=uniform"]
    result = _hydra_result(plain)
    assert result["frames"] >= 600 and result["optimal_return"] is None
    # its returns are Monte-Carlo estimates, never null
    assert result["evaluation"] == "monte-carlo" and result["final_return"] is not None
    assert "NoModel-v0 has no tabular model: exact evaluation skipped" in caplog.text
    # its cap and make kwargs are given as for an env with a model; its discount is the loss's
    result = _hydra_result([*plain, "env.max_steps=5", "+env.kwargs.frameskip=1"])
    assert result["max_steps"] == 5 and result["evaluation"] == "monte-carlo"
    with pytest.raises(InstantiationException, match=r"env.gamma: .* its discount is the loss's"):
        instantiate(_erpo([*plain, "env.gamma=0.9"]).trainer)


def test_clear_errors_for_bad_envs_and_nodes():
    with pytest.raises(ValueError, match=r"'CartPole-v1' has observation space Box.*Discrete"):
        C.make_erpo_gym_env(env_id="CartPole-v1")
    with pytest.raises(ValueError, match=r"FrozenLake has levels \[0, 1, 2, 3\], got level=7"):
        C.make_erpo_env(family="FrozenLake", level=7)
    with pytest.raises(ValueError, match=r"unknown family 'Nope'; the families are: .*Taxi"):
        C.make_erpo_env(family="Nope")
    make_env = C.make_erpo_env(family="Taxi")
    with pytest.raises(TypeError, match=r"trainer.loss_module must be the settings of ERPOLossConfig"):
        C.make_erpo_run(create_env_fn=make_env, loss_module=functools.partial(print))
    with pytest.raises(TypeError, match=r"trainer.loss_module: unknown settings \['colour'\]"):
        C.make_erpo_run(create_env_fn=make_env, loss_module={"colour": 1})
    with pytest.raises(TypeError, match=r"trainer: unknown settings \['colour'\]"):
        C.make_erpo_run(create_env_fn=make_env, colour=1)
    with pytest.raises(ValueError, match=r"collector.policy must be unset"):
        C.make_erpo_run(create_env_fn=make_env, collector=functools.partial(Collector, policy=abs))


def test_collector_nodes_give_the_class_workers_and_changed_fields():
    cfg = _erpo(["collector=multi_sync", "collector.num_workers=2"])
    make_env = instantiate(cfg.env)
    settings = CE._collector_settings(instantiate(cfg.collector), make_env)
    assert settings == (MultiSyncCollector, 2, None, {})
    # ERPO's own node for TorchRL's RayCollector (tests/test_ray.py runs it)
    from torchrl.collectors.distributed import RayCollector

    cfg = _erpo(["collector=ray", "collector.num_workers=2", "collector.ray_address=auto"])
    settings = CE._collector_settings(instantiate(cfg.collector), make_env)
    assert settings == (RayCollector, 2, None, {"ray_address": "auto"})
    cfg = _erpo(["collector.frames_per_batch=600", "collector.max_frames_per_traj=50"])
    settings = CE._collector_settings(instantiate(cfg.collector), make_env)
    assert settings == (Collector, 1, 600, {"max_frames_per_traj": 50})
