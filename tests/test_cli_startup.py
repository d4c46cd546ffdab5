"""The command line answers --help and refuses a wrong argument before it imports torch, TorchRL
or gymnasium (each takes seconds), and the levels are registered by an explicit call."""

import subprocess
import sys

import pytest

HEAVY = ("torch", "torchrl", "gymnasium", "minigrid")


def _imported(code: str) -> list[str]:
    """The heavy modules imported once ``code`` has run, in a fresh interpreter."""
    out = subprocess.run(
        [sys.executable, "-c", code + f"\nimport sys\nprint([m for m in {HEAVY!r} "
         "if m in sys.modules])"],
        capture_output=True, text=True, check=True, timeout=120,
    )
    return eval(out.stdout.strip().splitlines()[-1])  # noqa: S307  (our own print)


def test_options_import_neither_torch_nor_gymnasium():
    assert _imported("import erpo_torchrl.options") == []


@pytest.mark.parametrize("argv", [["--help"], ["train", "--help"], ["show", "--help"],
                                  ["train", "erpo/FrozenLake-L1-v0", "--w", "nope"]])
def test_help_and_a_wrong_argument_import_no_torch(argv):
    code = ("import contextlib, io\nfrom erpo_torchrl.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()), "
            "contextlib.redirect_stderr(io.StringIO()):\n"
            "    try:\n"
            f"        main({argv!r})\n"
            "    except SystemExit:\n"
            "        pass\n")
    assert _imported(code) == []


def test_a_refused_value_is_refused_before_torch_is_imported():
    """--w 7 passes argparse and is refused by the schema: the level is looked up (gymnasium),
    but neither torch nor TorchRL is imported."""
    code = ("from erpo_torchrl.cli import main\n"
            "assert main(['train', 'erpo/FrozenLake-L1-v0', '--w', '7']) == 2\n")
    assert not {"torch", "torchrl"} & set(_imported(code))


def test_registering_the_levels_is_an_explicit_call():
    """Importing the package registers nothing and imports no gymnasium; register_envs() (or
    importing erpo_torchrl.envs) registers every level, and again after gymnasium's registry
    lost them."""
    code = ("import erpo_torchrl, sys\nassert 'gymnasium' not in sys.modules\n"
            "import gymnasium as gym\nassert 'erpo/FrozenLake-L1-v0' not in gym.registry\n"
            "ids = erpo_torchrl.register_envs()\nassert 'erpo/Taxi-L3-v0' in ids\n"
            "assert erpo_torchrl.register_envs() == ids\n"
            "gym.make('erpo/FrozenLake-L1-v0').close()\n"
            "del gym.registry['erpo/FrozenLake-L1-v0']\nerpo_torchrl.register_envs()\n"
            "gym.make('erpo/FrozenLake-L1-v0').close()\n")
    assert "gymnasium" in _imported(code)
    _imported("import erpo_torchrl.envs, gymnasium as gym\n"
              "gym.make('erpo/WallsLava-L2-v0').close()\n")


def test_solve_runs_on_torch_without_importing_torchrl(tmp_path):
    """erpo solve is value iteration on torch: TorchRL's import (seconds) is left out."""
    out = tmp_path / "pi.npy"
    code = ("import contextlib, io\nfrom erpo_torchrl.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    assert main(['solve', 'erpo/FrozenLake-L1-v0', '--out', {str(out)!r}]) == 0\n")
    imported = _imported(code)
    assert "torch" in imported and "torchrl" not in imported
    assert out.is_file()
