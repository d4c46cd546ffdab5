"""Bad input, generated: every option of the schema with values out of its range or of the wrong
type, every path a command writes set to where it cannot be written, bad seeds, env kwargs and
tables, given to the command line, to the Hydra entry and to the API. Each must be refused
before any work with one line (the command line) or one exception (the API) that names the bad
value: no traceback, no hang, nothing rewritten silently."""

import math
import time

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException, InstantiationException
from omegaconf.errors import OmegaConfBaseException

from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl.hydra_configs import train_from_config
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.options import ERPOConfig, options

LEVEL = "erpo/FrozenLake-L1-v0"
# a refusal comes before any model is built: well under a second here, 15 s on a loaded machine
LIMIT_S = 15


def _bad_values(option) -> list:
    """Values ``option`` must refuse, as Python values (the API, Hydra) and as text (CLI)."""
    if option.choices is not None:
        return ["bogus", "", option.choices[0].upper() + "x"]
    if option.type is bool:
        return []  # a flag on the command line; Python's True/False are its only values
    if option.type is int:
        least = option.least_int()
        bad = [least - 1, -1, 2.5, "x", float("nan")]
        return bad + ([option.high + 1] if option.high is not None else [])
    bad = [float("nan"), float("inf"), "x", True]
    if option.low is not None:
        bad.append(option.low - 1)
    if option.high is not None:
        bad.append(option.high + 1)
    return bad


SCHEMA_CASES = [(o.name, v) for o in options() for v in _bad_values(o)]


def _one_line_refusal(capsys, argv: list[str]) -> str:
    """Runs ``erpo ARGV`` in this process; asserts it is refused in time with one message line
    (argparse's usage lines aside) and no traceback; returns the line."""
    start = time.monotonic()
    try:
        status = erpo_main(argv)
    except SystemExit as exit_:  # argparse's refusal
        status = exit_.code
    elapsed = time.monotonic() - start
    err = capsys.readouterr().err
    assert status not in (0, None), (argv, err)
    assert "Traceback" not in err, (argv, err)
    lines = [line for line in err.splitlines()
             if line.startswith("erpo") and not line.startswith("erpo_torchrl")]
    assert len(lines) == 1, (argv, err)
    assert elapsed < LIMIT_S, (argv, elapsed)
    return lines[0]


@pytest.mark.parametrize(("name", "value"), SCHEMA_CASES)
def test_every_bad_option_value_is_refused_by_the_command_line_naming_it(
        tmp_path, capsys, name, value):
    flag = "--" + name.replace("_", "-")
    text = str(value)
    line = _one_line_refusal(capsys, ["train", LEVEL, flag, text, "--logger", "none",
                                      "--log-dir", str(tmp_path / "runs")])
    assert flag in line or name in line, line
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


@pytest.mark.parametrize(("name", "value"), SCHEMA_CASES)
def test_every_bad_option_value_is_refused_by_the_api_naming_it(name, value):
    with pytest.raises((TypeError, ValueError), match=name):
        ERPOConfig(**{name: value})
    option = next(o for o in options() if o.name == name)
    if option.scope == "loss":
        with pytest.raises((TypeError, ValueError), match=name):
            ERPOLoss(TabularPolicy(4, 2), **{name: value})


def _path_cases(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    folder = tmp_path / "a_folder"
    folder.mkdir()
    sub = str(afile / "sub")
    train = ["train", LEVEL, "--logger", "none", "--total-frames", "600"]
    return [
        (train + ["--checkpoint", str(afile)], "is a file, not a directory"),
        (train + ["--checkpoint", sub], "is a file, not a directory"),
        (train + ["--log-dir", str(afile)], "is a file, not a directory"),
        (train + ["--log-dir", sub], "is a file, not a directory"),
        (train + ["--out", str(afile)], "is a file, not a directory"),
        (train + ["--out", sub], "is a file, not a directory"),
        (train + ["--save-torchrl", str(folder)], "Is a directory"),
        (train + ["--save-torchrl", sub + "/actor.pt"], "is a file, not a directory"),
        (train + ["--save-sb3", sub + "/model.zip"], "is a file, not a directory"),
        (["solve", LEVEL, "--out", str(folder)], "is a directory, not a file"),
        (["solve", LEVEL, "--out", sub + "/pi.npy"], "is a file, not a directory"),
        (["solve", LEVEL, "--out", str(tmp_path / "new") + "/"], "names a directory"),
        (["export", LEVEL, "--policy", "uniform", "--out", sub + "/a.pt"], "not a directory"),
        (["envs", "--draw", str(afile)], "is a file, not a directory"),
        (["show", LEVEL, "--policy", "x.npy", "--png", sub + "/p.png"], "not a directory"),
        (["bench", "run", "--out", str(afile)], "is a file, not a directory"),
    ]


def test_every_path_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys):
    cases = _path_cases(tmp_path)
    for argv, message in cases:
        line = _one_line_refusal(capsys, argv)
        assert message in line, (argv, line)
    assert (tmp_path / "afile").read_text() == "x"  # nothing written over the file


def test_a_read_only_folder_is_refused_naming_it(tmp_path, capsys, monkeypatch):
    import os

    # the file system is not read-only here (and root writes anywhere): the OS's answer mocked
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode, **kw: False if str(path) == str(
        tmp_path) else real_access(path, mode, **kw))
    line = _one_line_refusal(capsys, ["train", LEVEL, "--log-dir", str(tmp_path / "runs")])
    assert f"{tmp_path} is not writable" in line or "read-only" in line, line


def test_a_file_system_fault_mid_run_ends_it_with_one_line(tmp_path, capsys, monkeypatch):
    import errno

    from erpo_torchrl import run as run_module

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "policy.pt"))

    monkeypatch.setattr(run_module, "save_policy", disk_full)
    line = _one_line_refusal(capsys, ["train", LEVEL, "--total-frames", "600", "--logger",
                                      "none", "--out", str(tmp_path / "run")])
    assert "No space left on device (errno 28)" in line and "policy.pt" in line, line


BAD_SEEDS = [
    (["train", LEVEL, "--seed", "-1"], "--seed"),
    (["train", LEVEL, "--seed", str(2**63)], "--seed"),
    (["train", LEVEL, "--seed", "1.5"], "--seed"),
    (["sweep", LEVEL, "--seeds", "5-1"], "is empty"),
    (["sweep", LEVEL, "--seeds", "a-b"], "seeds must look like"),
    (["sweep", LEVEL, "--seeds", "1-"], "seeds must look like"),
    (["sweep", LEVEL, "--seeds", "0-1000000"], "more than 100,000"),
    (["sweep", "--generated", "RandomLake:size=8", "--instances", "9-0"], "is empty"),
    (["bench", "run", "--seeds", "-1", "--out", "b"], "--seeds"),
    (["bench", "run", "--jobs", "0", "--out", "b"], "--jobs"),
    (["train", LEVEL, "--num-threads", "0"], "--num-threads"),
    (["train", LEVEL, "--num-envs", "7"], "not a multiple of num_envs=7"),
    (["train", LEVEL, "--frames-per-batch", "7"], "not a multiple of num_envs=30"),
    (["train", "erpo/FrozenLak-L2-v0"], "unknown environment id"),
]

BAD_ENV_KWARGS = [
    ("is_slippery=maybe", "takes a bool"),
    ('desc=["SFX","FFG"]', "row 0, column 2"),
    ('desc=["SF","FFG"]', "unequal lengths"),
    ('desc=["FF","FG"]', "exactly one 'S'"),
    ("desc=5", "is a list of rows"),
    ("colour=1", "takes no keyword argument 'colour'"),
    ("is_slippery", "must be KEY=VALUE"),
]


@pytest.mark.parametrize(("argv", "message"), BAD_SEEDS)
def test_bad_seeds_counts_and_ids_are_refused_with_one_line(tmp_path, capsys, argv, message):
    assert message in _one_line_refusal(capsys, argv)


@pytest.mark.parametrize(("kwarg", "message"), BAD_ENV_KWARGS)
def test_bad_env_kwargs_are_refused_with_one_line(capsys, kwarg, message):
    line = _one_line_refusal(capsys, ["train", "FrozenLake-v1", "--env-kwarg", kwarg,
                                      "--base-policy", "uniform", "--logger", "none"])
    assert message in line, line


def _hydra_override(option, value) -> str:
    return f"{option.node}.{option.name}={value}"


# one value per option: each case composes a config (about 0.3 s), the others cost milliseconds
HYDRA_CASES = [(o, v) for o in options() for v in _bad_values(o)[:1]]


@pytest.fixture(scope="module")
def hydra_config_dir():
    from pathlib import Path

    return str(Path(__file__).resolve().parents[1] / "trainers" / "erpo" / "config")


@pytest.mark.parametrize(("option", "value"), HYDRA_CASES, ids=lambda x: getattr(x, "name", str(x)))
def test_every_bad_option_value_is_refused_by_the_hydra_entry(
        tmp_path, monkeypatch, hydra_config_dir, option, value):
    monkeypatch.chdir(tmp_path)
    refused = (ValueError, TypeError, InstantiationException, ConfigCompositionException,
               OmegaConfBaseException)
    start = time.monotonic()
    with pytest.raises(refused) as caught:
        with initialize_config_dir(config_dir=hydra_config_dir, version_base="1.3"):
            cfg = compose("config", overrides=["env.level=1", "trainer.total_frames=600",
                                               "trainer.progress_bar=false",
                                               _hydra_override(option, value)])
        train_from_config(cfg, result_file=None)
    assert time.monotonic() - start < LIMIT_S
    text = str(caught.value) + str(caught.value.__cause__ or "")
    assert option.name in text, text
    assert not (tmp_path / "policy.pt").exists()


TOP_LEVEL_OVERRIDES = ["+bogus=1", "num_threads=0", "num_threads=-2", "+trainer.bogus=1",
                       "+loss.bogus=1", "+model.bogus=1", "+env.bogus=1", "+collector.bogus=1"]


@pytest.mark.parametrize("override", TOP_LEVEL_OVERRIDES)
def test_unknown_and_bad_top_level_hydra_settings_are_refused(tmp_path, monkeypatch,
                                                             hydra_config_dir, override):
    monkeypatch.chdir(tmp_path)
    with initialize_config_dir(config_dir=hydra_config_dir, version_base="1.3"):
        cfg = compose("config", overrides=["env.level=1", "trainer.total_frames=600",
                                               "trainer.progress_bar=false", override])
    with pytest.raises((TypeError, ValueError, InstantiationException), match="bogus|num_threads"):
        train_from_config(cfg, result_file=None)


def _bad_tables(n: int, a: int) -> list[torch.Tensor]:
    """Tables a policy of ``n`` states and ``a`` actions must refuse: NaN, rows not summing to
    one, negative, of another shape, complex, bool."""
    return [torch.full((n, a), math.nan), torch.full((n, a), 1.4 / a), -torch.full((n, a), 1 / a),
            torch.full((n, a + 1), 1 / (a + 1)), torch.full((n, a), 1 / a, dtype=torch.complex64),
            torch.ones(n, a, dtype=torch.bool)]


BAD_TABLES = _bad_tables(4, 2)


@pytest.mark.parametrize("table", BAD_TABLES, ids=lambda t: f"{t.dtype}{list(t.shape)}")
@pytest.mark.parametrize("entry", ["pi_star", "pi_new"])
def test_a_bad_table_never_enters_a_policy_by_constructor_or_state_dict(table, entry):
    with pytest.raises(ValueError, match=entry):
        TabularPolicy(4, 2, **{entry: table})
    policy = TabularPolicy(4, 2)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    state = dict(before, **{entry: table})
    with pytest.raises((ValueError, RuntimeError), match=entry):
        policy.load_state_dict(state)
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in before.items())


BAD_WEIGHTS = [5.0, -0.1, math.nan, math.inf]


@pytest.mark.parametrize("w", BAD_WEIGHTS)
def test_a_weight_outside_0_1_never_enters_a_policy(w):
    policy = TabularPolicy(4, 2)
    with pytest.raises(ValueError, match="w must be"):
        policy.load_state_dict(dict(policy.state_dict(), w=torch.tensor(w)))
    with pytest.raises(ValueError, match="w must be"):
        TabularPolicy(4, 2, w=w)
    assert float(policy.w) == 0.0


def test_there_are_at_least_200_generated_bad_inputs(tmp_path):
    # the command line and the API each take every schema case; each table goes to the
    # constructor, to load_state_dict (both entries) and, as a file, to --base-policy
    total = (2 * len(SCHEMA_CASES) + len(BAD_SEEDS) + len(BAD_ENV_KWARGS) + len(HYDRA_CASES)
             + len(TOP_LEVEL_OVERRIDES) + 5 * len(BAD_TABLES) + 2 * len(BAD_WEIGHTS)
             + len(_path_cases(tmp_path)))
    assert total >= 200, total


def test_a_batch_size_that_is_given_is_the_one_run(capsys, tmp_path):
    """Honoured, not rewritten: 60 frames per batch with 30 copies is two steps of each."""
    import json

    assert erpo_main(["train", LEVEL, "--total-frames", "120", "--frames-per-batch", "60",
                      "--logger", "none", "--out", str(tmp_path / "run"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (result["frames"], result["updates"]) == (120, 2)
    assert result["config"]["frames_per_batch"] == 60


@pytest.mark.parametrize("table", _bad_tables(16, 4), ids=lambda t: f"{t.dtype}{list(t.shape)}")
def test_a_bad_table_file_is_refused_as_a_base_policy_with_one_line(tmp_path, capsys, table):
    import numpy as np

    path = tmp_path / "bad.npy"
    np.save(path, table.numpy())
    # FrozenLake-v1's 4x4 lake: 16 states, 4 actions
    line = _one_line_refusal(capsys, ["train", "FrozenLake-v1", "--env-kwarg",
                                      "is_slippery=false", "--base-policy", str(path),
                                      "--logger", "none"])
    assert str(path) in line, line
