"""The command line answers --help and refuses a wrong argument before it imports torch, TorchRL
or gymnasium (each takes seconds), and importing the package still registers the levels."""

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


def test_importing_the_package_still_registers_the_levels():
    code = ("import erpo_torchrl, sys\nassert 'gymnasium' not in sys.modules\n"
            "import gymnasium as gym\nassert 'erpo/FrozenLake-L1-v0' in gym.registry\n"
            "gym.make('erpo/FrozenLake-L1-v0').close()\n")
    assert "gymnasium" in _imported(code)
    # gymnasium imported first: registered at once
    _imported("import gymnasium as gym, erpo_torchrl\nassert 'erpo/Taxi-L1-v0' in gym.registry\n")
