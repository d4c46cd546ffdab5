"""The TorchRL baselines in Hydra configs (trainers/ppo, trainers/a2c, trainers/dqn): every
config composes and instantiates, the hyperparameters are the files', and a run equals
``erpo train --algo`` with the same seed and settings, in this process and as a subprocess."""

import dataclasses
import functools
import json
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torchrl.record.loggers.csv import CSVLogger

from erpo_torchrl.baselines import train_baseline
from erpo_torchrl.baselines.common import HPARAM_FILES, load_hparams
from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl import hydra_configs as C

ROOT = Path(__file__).resolve().parents[1]
ALGOS = C.BASELINE_ALGOS
CONFIGS = {
    "ppo": C.PPOBaselineConfig,
    "a2c": C.A2CBaselineConfig,
    "dqn": C.DQNBaselineConfig,
}


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Every run here on one torch thread, as ``erpo train`` runs (``--num-threads 1``): the
    runs compared with the command's would otherwise sum their floats in other splits."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

# a few thousand frames that are several updates of each algorithm
SMALL = {
    "ppo": {"num_envs": 2, "n_steps": 128, "n_epochs": 2, "total_frames": 1024},
    "a2c": {"num_envs": 2, "n_steps": 50, "total_frames": 1000},
    "dqn": {"learning_starts": 256, "total_frames": 1024},
}
# the settings of `erpo train --algo` (--num-envs and --total-frames) that make a short run
SMALL_CLI = {
    "ppo": {"num_envs": 1, "total_frames": 512},
    "a2c": {"num_envs": 2, "total_frames": 1000},
    "dqn": {"total_frames": 1024},
}


def _overrides(hparams: dict) -> list[str]:
    """Hydra overrides of hyperparameters: ``num_envs`` is the env node's, the others the
    trainer's."""
    return [
        f"env.num_envs={value}" if name == "num_envs" else f"trainer.{name}={value}"
        for name, value in hparams.items()
    ]


def _compose(algo: str, overrides=()):
    config_dir = ROOT / "trainers" / algo / "config"
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        return compose(config_name="config", overrides=["trainer.progress_bar=false", *overrides])


def _run(algo: str, overrides=()) -> C.BaselineRun:
    return instantiate(_compose(algo, ["trainer.logger=null", *overrides]).trainer)


def _without(result: dict) -> dict:
    return {k: v for k, v in result.items() if k not in {"wall_s", "policy", "initial_policy", "policy_path", "curve"}}


def _file(algo: str) -> dict:
    text = resources.files("erpo_torchrl.baselines.hparams").joinpath(HPARAM_FILES[algo])
    return yaml.safe_load(text.read_text())


def test_baseline_configs_are_stored_beside_torchrl_and_erpo_ones():
    trainers = ConfigStore.instance().repo["trainer"]
    for name in ("erpo", "ppo", "a2c", "dqn", "baseline_ppo", "baseline_a2c", "baseline_dqn"):
        assert f"{name}.yaml" in trainers, name
    assert [C.baseline_config_name(a) for a in ALGOS] == [
        "baseline_ppo", "baseline_a2c", "baseline_dqn"]


def test_help_lists_the_groups_of_every_baseline():
    """What ``train.py --help`` lists per group, asked of Hydra's config loader (the help itself
    takes about 20 s: tried by hand, see docs/configs.md)."""
    for algo in ALGOS:
        config_dir = ROOT / "trainers" / algo / "config"
        with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
            loader = GlobalHydra.instance().config_loader()
            groups = {g: set(loader.get_group_options(g, config_name="config"))
                      for g in ("trainer", "env", "logger")}
        assert {f"baseline_{algo}", algo, "erpo"} <= groups["trainer"]
        assert {C.env_config_name(f) for f in C.families()} | {"erpo_gym"} <= groups["env"]
        assert {"csv", "tensorboard"} <= groups["logger"]


@pytest.mark.parametrize("algo", ALGOS)
def test_every_hyperparameter_of_the_file_is_a_config_field(algo):
    """No value is written twice, and none is unreachable: the trainer config has a field, with
    default ``None``, for every key of the file but num_envs (env.num_envs) and the -B
    variants' pretrain_frames."""
    content = _file(algo)
    names = {f.name for f in dataclasses.fields(CONFIGS[algo]) if not f.name.startswith("_")}
    common = {"create_env_fn", "logger", "seed", "progress_bar"}
    assert names - common == set(content["defaults"]) - {"num_envs", "pretrain_frames"}
    for family in content.get("families", {}).values():
        assert set(family) <= set(content["defaults"])
    node = OmegaConf.structured(CONFIGS[algo])
    assert all(node[name] is None for name in names - common)


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("family", C.families())
def test_every_family_composes_with_the_files_values(algo, family):
    run = _run(algo, [f"env={C.env_config_name(family)}", "env.level=2"])
    assert isinstance(run, C.BaselineRun)
    assert (run.env_id, run.algo, run.seed, run.backend) == (
        f"erpo/{family}-L2-v0", algo, 0, "tabular")
    assert run.hparams == {} and run.config == load_hparams(algo, family)
    assert run.total_frames == load_hparams(algo, family)["total_frames"]


@pytest.mark.parametrize("algo", ALGOS)
def test_set_fields_replace_the_files_values(algo):
    run = _run(algo, ["env=erpo_taxi", "env.num_envs=4", "trainer.learning_rate=0.001",
                      "trainer.hidden=[16,16]", "trainer.seed=5", "env.backend=gym"])
    expected = {"num_envs": 4, "learning_rate": 0.001, "hidden": [16, 16]}
    assert run.hparams == expected and type(run.hparams["hidden"]) is list
    assert run.config == load_hparams(algo, "Taxi", overrides=expected)
    assert (run.seed, run.backend) == (5, "gym")


@pytest.mark.parametrize("algo", ALGOS)
def test_train_py_config_equals_erpo_train(algo, capsys):
    """One code path: the config and ``erpo train --algo`` give the same result."""
    hparams = SMALL_CLI[algo]
    result = _run(algo, ["env=erpo_cliffwalking", "trainer.seed=2", *_overrides(hparams)]).train()
    flags = ["--seed", "2"]
    for name, value in hparams.items():
        flags += ["--" + name.replace("_", "-"), str(value)]
    assert erpo_main(["train", "erpo/CliffWalking-L1-v0", "--algo", algo, *flags,
                      "--json", "--logger", "none"]) == 0
    cli = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert _without(result) == _without(cli)
    assert result["updates"] > 0 and result["algo"] == algo


def test_gym_backend_equals_erpo_train(capsys):
    result = _run("a2c", ["env=erpo_cliffwalking", "env.backend=gym", "env.num_envs=2",
                          "trainer.total_frames=500"]).train()
    assert erpo_main(["train", "erpo/CliffWalking-L1-v0", "--algo", "a2c", "--backend", "gym",
                      "--num-envs", "2", "--total-frames", "500", "--json", "--logger",
                      "none"]) == 0
    cli = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert _without(result) == _without(cli) and result["backend"] == "gym"


@pytest.mark.parametrize("algo", ALGOS)
def test_train_py_config_equals_train_baseline(algo):
    """Every hyperparameter field reaches the baseline: a run with several of them set equals
    ``train_baseline`` with the same ``hparams``, adapted table included."""
    hparams = {**SMALL[algo], "hidden": [32], "learning_rate": 0.002, "gamma": 0.95}
    run = _run(algo, ["env=erpo_cliffwalking", "trainer.seed=1", *_overrides(hparams)])
    result = run.train()
    direct = train_baseline("erpo/CliffWalking-L1-v0", algo, seed=1, hparams=hparams)
    assert _without(result) == _without(direct)
    assert torch.equal(result["policy"], direct["policy"])
    assert result["config"] == run.config and run.result is result


def test_dataclasses_without_yaml():
    """The env dataclass is taken as a partial, so num_envs is the file's, not ERPO's."""
    node = C.A2CBaselineConfig(create_env_fn=C.ERPOEnvConfig(family="Taxi", level=2), seed=4)
    run = instantiate(node)
    assert run.env_id == "erpo/Taxi-L2-v0" and run.seed == 4 and run.hparams == {}
    assert run.config["num_envs"] == load_hparams("a2c", "Taxi")["num_envs"]


def test_clear_errors():
    taxi = functools.partial(C.make_erpo_env, family="Taxi")
    with pytest.raises(ValueError, match=r"algo must be one of ppo, a2c, dqn, got 'sac'"):
        C.make_baseline_run(algo="sac", create_env_fn=taxi)
    with pytest.raises(TypeError, match=r"instantiated as a partial \(_partial_: true\)"):
        C.make_baseline_run(algo="ppo", create_env_fn=C.make_erpo_env(family="Taxi"))
    with pytest.raises(ValueError, match=r"'n_step' is not a hyperparameter of ppo; known: .*n_st"):
        C.make_baseline_run(algo="ppo", create_env_fn=taxi, n_step=3)
    with pytest.raises(ValueError, match=r"pretrain_frames: not settings of the dqn trainer"):
        C.make_baseline_run(algo="dqn", create_env_fn=taxi, pretrain_frames=10)
    with pytest.raises(InstantiationException, match=r"'FrozenLake-v1' is not a level of an ERPO"):
        _run("ppo", ["env=erpo_gym", "env.env_id=FrozenLake-v1"])
    with pytest.raises(InstantiationException, match=r"FrozenLake has levels \[0, 1, 2, 3\]"):
        _run("ppo", ["env.level=9"])
    # a bad value is the baseline's own error, before anything is built
    with pytest.raises(ValueError, match=r"batch_size must divide num_envs \* n_steps = 4096"):
        _run("ppo", ["trainer.batch_size=100"]).train()
    with pytest.raises(TypeError, match=r"must instantiate to an ERPO trainer .* or a baseline"):
        C.train_from_config(OmegaConf.create({"trainer": {"_target_": "builtins.dict"}}))


def test_train_from_config_runs_erpo_too(tmp_path, monkeypatch):
    """The entry points' helper also runs ERPO's config (trainers/erpo), as trainers/erpo/train.py
    does."""
    monkeypatch.chdir(tmp_path)
    config_dir = ROOT / "trainers" / "erpo" / "config"
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[
            "trainer.progress_bar=false", "trainer.logger=null", "trainer.total_frames=600"])
    result = C.train_from_config(cfg)
    assert result == json.loads((tmp_path / "result.json").read_text())
    assert result["algo"] == "erpo" and result["frames"] == 600 and "policy" not in result


# --------------------------------------------------------------------------------------------
# each train.py as a user runs it: a --multirun sweep over two levels, started together
# --------------------------------------------------------------------------------------------

LEVELS = (1, 2)


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    """Starts every train.py at once (each in its own process) and yields their processes and
    sweep folders; each test waits for its own."""
    base = tmp_path_factory.mktemp("train_py")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    started = {}
    for algo in ALGOS:
        cwd = base / algo
        cwd.mkdir()
        command = [sys.executable, str(ROOT / "trainers" / algo / "train.py"), "--multirun",
                   "env=erpo_cliffwalking", f"env.level={','.join(map(str, LEVELS))}",
                   "trainer.seed=3", *_overrides(SMALL[algo]), f"hydra.sweep.dir={cwd / 'sweep'}"]
        process = subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
        started[algo] = (process, cwd / "sweep")
    yield started
    for process, _ in started.values():
        if process.poll() is None:
            process.kill()
            process.wait()


@pytest.mark.parametrize("algo", ALGOS)
def test_train_py_sweep_logs_results_equal_to_train_baseline(algo, sweeps):
    process, sweep = sweeps[algo]
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr
    assert (sweep / "multirun.yaml").is_file()
    for job, level in enumerate(LEVELS):
        run_dir = sweep / str(job)
        lines = (run_dir / "train.log").read_text().splitlines()
        result_line = next(text for text in lines if " - result: " in text)
        logged = json.loads(result_line.split(" - result: ")[1])
        assert logged == json.loads((run_dir / "result.json").read_text())
        assert logged["algo"] == algo and logged["env"] == f"erpo/CliffWalking-L{level}-v0"
        # TorchRL's CSV logger, named as erpo train --algo names its runs
        scalars = run_dir / "runs" / f"{algo}_CliffWalking_L{level}_seed3" / "scalars"
        assert any(scalars.glob("*.csv")), sorted(scalars.parent.rglob("*"))
        # the same run in this process: another process, so floats may differ in the last bits
        direct = _without(train_baseline(f"erpo/CliffWalking-L{level}-v0", algo, seed=3,
                                         hparams=SMALL[algo]))
        logged = _without(logged)
        assert logged.keys() == direct.keys()
        for key, value in direct.items():
            expected = pytest.approx(value, rel=1e-9) if isinstance(value, float) else value
            assert logged[key] == expected, key


def test_csv_logger_node_is_torchrls(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = _compose("dqn", ["trainer.seed=7", "env=erpo_taxi", "env.level=3"])
    assert cfg.logger.exp_name == "dqn_Taxi_L3_seed7"
    logger = instantiate(cfg.logger)
    assert isinstance(logger, CSVLogger)
