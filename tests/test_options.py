"""One schema: erpo train, the Hydra nodes and ERPOLoss expose the options of
erpo_torchrl/options.py, with its defaults; and the package's layers only point down."""

import argparse
import ast
import dataclasses
import inspect
import subprocess
import sys
from pathlib import Path

import pytest
from torchrl.trainers.algorithms.configs.collectors import CollectorConfig

from erpo_torchrl import hydra_configs
from erpo_torchrl.cli import build_parser
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.options import (
    FAMILY_DEFAULTS,
    ERPOConfig,
    LossOptions,
    check_option,
    default_config,
    options,
)

PACKAGE = Path(__file__).resolve().parents[1] / "erpo_torchrl"


def _train_actions() -> dict[str, argparse.Action]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a for a in sub.choices["train"]._actions}


def _policy() -> TabularPolicy:
    return TabularPolicy(5, 3, observation_encoding="categorical", action_encoding="categorical")


def test_erpo_train_has_an_option_per_field_with_its_type_help_and_default():
    actions = _train_actions()
    for option in options():
        action = actions[option.name]
        assert action.option_strings == ["--" + option.name.replace("_", "-")]
        assert action.default is None  # unset: the family's default, then the preset's
        assert f"default: {option.default}" in action.help or f"erpo {option.default}" in action.help
        if option.type is bool:
            assert action.const is True
        else:
            assert action.type is option.type and action.choices == option.choices
    # every option of every subcommand explains itself
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in sub.choices.items():
        for action in command._actions:
            assert action.help, (name, action.dest)


def test_erpo_train_help_gives_the_families_and_the_baselines_defaults():
    actions = _train_actions()
    assert "FrozenLakeSlippery 2000000" in actions["total_frames"].help
    assert "ppo, a2c, dqn" in actions["num_envs"].help and " 8" in actions["num_envs"].help
    assert "Taxi 0.5" in actions["w"].help


def test_erpo_loss_takes_the_loss_options_with_the_schemas_defaults():
    parameters = inspect.signature(ERPOLoss).parameters
    loss_options = options("loss")
    assert list(parameters) == ["actor_network", "gamma", *(o.name for o in loss_options)]
    loss = ERPOLoss(_policy())
    for option in loss_options:
        assert parameters[option.name].default == option.default
        assert getattr(loss.options, option.name) == option.default
        assert option.name in ERPOLoss.__doc__ and option.help[:30] in " ".join(
            ERPOLoss.__doc__.split())
    assert ERPOConfig().loss_kwargs() == {o.name: o.default for o in loss_options}


def test_every_option_is_a_field_of_the_hydra_node_the_schema_names():
    nodes = {
        "loss": hydra_configs.ERPOLossConfig,
        "trainer": hydra_configs.ERPOTrainerConfig,
        "env": hydra_configs.ERPOEnvConfig,
        "model": hydra_configs.TabularPolicyConfig,
        "collector": CollectorConfig,  # TorchRL's own collector nodes
    }
    fields = {node: {f.name: f for f in dataclasses.fields(cls)} for node, cls in nodes.items()}
    for option in options():
        assert option.name in fields[option.node], (option.name, option.node)
        if option.node != "collector":
            assert fields[option.node][option.name].default is None  # None: the default
    # and the loss node holds nothing else but the discount
    loss_fields = {n for n in fields["loss"] if not n.startswith("_")}
    assert loss_fields == {o.name for o in options("loss")} | {"gamma"}


def test_the_loss_node_left_unset_builds_erpoloss_with_the_schemas_defaults():
    loss = hydra_configs.make_erpo_loss(_policy())
    for option in options("loss"):
        assert getattr(loss.options, option.name) == option.default


@pytest.mark.parametrize(
    ("name", "value", "error", "message"),
    [
        ("nu", 1.5, ValueError, r"nu must be in \(0, 1\), got 1.5"),
        ("sweeps", 0, ValueError, "sweeps must be a positive integer, got 0"),
        ("credit", "returns", ValueError, r"credit must be one of \('episode', 'model'\)"),
        ("eta", "fast", TypeError, "eta must be a number, got 'fast'"),
        ("stop_at_optimum", 1, TypeError, "stop_at_optimum must be True or False"),
        ("colour", 1, TypeError, "unknown ERPO option 'colour'"),
    ],
)
def test_bad_values_are_refused_naming_the_option_and_what_is_allowed(name, value, error, message):
    with pytest.raises(error, match=message):
        check_option(name, value)
    if name != "colour":
        with pytest.raises(error, match=message):
            ERPOConfig(**{name: value})


def test_erpo_loss_refuses_an_unknown_option_and_a_bad_value_naming_them():
    with pytest.raises(TypeError, match="unexpected keyword argument 'colour'"):
        ERPOLoss(_policy(), colour=1)
    with pytest.raises(ValueError, match=r"credit must be one of \('episode', 'model'\), got 'returns'"):
        ERPOLoss(_policy(), credit="returns")


def test_the_options_written_out_from_the_schema_are_in_sync_with_it():
    # ERPOLoss's keywords and their docs, LossOptions and the Hydra nodes' fields are written
    # into the source by scripts/write_option_code.py; --check fails on any that is stale
    script = Path(__file__).resolve().parents[1] / "scripts" / "write_option_code.py"
    done = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_erpo_loss_keeps_its_options_checked_and_frozen():
    loss = ERPOLoss(_policy(), alpha=2, credit="episode")
    assert isinstance(loss.options, LossOptions)
    assert loss.options.alpha == 2.0 and isinstance(loss.options.alpha, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        loss.options.alpha = 3.0
    assert dataclasses.asdict(loss.options) == {**ERPOConfig().loss_kwargs(), "alpha": 2.0,
                                                "credit": "episode"}


def test_family_defaults_pass_the_schemas_checks_and_hold_the_family_values():
    for family, values in FAMILY_DEFAULTS.items():
        config = default_config(family)  # the constructor checks every field
        assert {name: getattr(config, name) for name in values} == values, family
        assert ERPOConfig(**dataclasses.asdict(config)) == config
    assert default_config(None) == ERPOConfig()


# ---- the layers ------------------------------------------------------------------------------
# Bottom to top. A module may import its own layer or lower ones only.
LAYERS = [
    {"compat", "distributed", "options", "paths", "memory_budget", "families", "tabular", "envs",
     "modules", "objectives"},
    {"collectors", "trainers", "baselines.hparams", "run_logs", "run_result", "watchdog"},
    {"builders"},
    {"run", "baselines"},
    {"sweep", "benchmark", "export"},
    {"hydra_configs"},
    {"cli", "collector_options", "policy_commands", "train_output", "train_command", "show",
     "level_commands"},
    {"entry"},
]


def _layer(module: str) -> int:
    """The layer of ``erpo_torchrl.<module>`` (its longest listed prefix)."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        name = ".".join(parts[:n])
        for i, layer in enumerate(LAYERS):
            if name in layer:
                return i
    raise AssertionError(f"erpo_torchrl.{module} is on no layer of LAYERS")


def _imports(path: Path) -> set[str]:
    """The erpo_torchrl modules a file imports (at any place in it), without the prefix."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
            if node.module == "erpo_torchrl":
                names = [f"erpo_torchrl.{a.name}" for a in node.names]
            found.update(n for n in names if n.startswith("erpo_torchrl."))
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("erpo_torchrl."))
    return {n.removeprefix("erpo_torchrl.") for n in found}


def test_no_module_imports_one_on_a_higher_layer():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(path.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__")
        if module == "__init__":
            continue  # the package root re-exports (lazily)
        for imported in _imports(path):
            if _layer(imported) > _layer(module):
                upward.append(f"{module} imports {imported}")
    assert not upward


def test_no_file_of_the_package_is_over_600_lines():
    long = {str(p.relative_to(PACKAGE)): n for p in PACKAGE.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 600}
    assert not long


def test_the_command_line_help_imports_neither_torch_nor_torchrl():
    code = ("import sys; from erpo_torchrl.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'torchrl', 'tensordict') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
