"""What CONTRIBUTING.md promises: a new family and a new baseline each touch a few files, and are
picked up by every place that needs them; every file its "your room" table names exists.

The first two tests work on a copy of the package (with its layouts where the installed package
has them, ``erpo_torchrl/layouts``), add the family or baseline there, count the files that differ
from the original and run a fresh interpreter on the copy."""

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the package's files, and where each comes from in the repository
PACKAGE_SOURCES = {"erpo_torchrl": ROOT / "erpo_torchrl", "erpo_torchrl/layouts": ROOT / "envs"}


def _copy_package(destination: Path) -> Path:
    """A copy of the package under ``destination`` (importable with it on ``PYTHONPATH``)."""
    for relative, source in PACKAGE_SOURCES.items():
        shutil.copytree(source, destination / relative, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return destination


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}


def _changed_files(copy: Path) -> list[str]:
    """The files of the copy's package that were added or changed, or are missing, against the
    repository (a ``git diff --stat`` of the copy)."""
    original = _files(_copy_package(copy.parent / "original"))
    now = _files(copy)
    return sorted(name for name in original.keys() | now.keys()
                  if original.get(name) != now.get(name))


def _add_line_after(path: Path, anchor: str, line: str) -> None:
    text = path.read_text()
    assert anchor in text, f"{anchor!r} is not in {path}"
    path.write_text(text.replace(anchor, anchor + line, 1))


def _run(copy: Path, code: str) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter that imports the package from the copy (run outside the
    repository, so that its own checkout is not on the path)."""
    env = {**os.environ, "PYTHONPATH": str(copy), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=copy, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


TINY_FAMILY = '''\
"""TinyLake: a 4x4 frozen lake; level 1 opens a hole where its layout has an ``x``."""

from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

from erpo_torchrl.envs.layouts import layout_path
from erpo_torchrl.envs.registry import register_family
from erpo_torchrl.families import Picture, declare_family


def make_tinylake(*, level: int) -> FrozenLakeEnv:
    rows = layout_path("tinylake", "L0.txt").read_text().split()
    return FrozenLakeEnv(desc=[row.replace("x", "H" if level else "F") for row in rows],
                         is_slippery=False)


register_family("TinyLake", make_tinylake, gamma=0.99, max_steps=50, levels=2)
declare_family(
    name="TinyLake",
    erpo_defaults={"total_frames": 12_345, "w": 0.5},
    picture=Picture(scene="cells", colours={"S": "#ffffff", "F": "#ffffff", "H": "#000000",
                                            "G": "#ffd700"}),
    benchmark=True,
    budgets={"quick": {"erpo": 999}},
    baseline_hparams={"ppo": {"n_steps": 64}},
)
'''


def test_a_new_family_is_one_module_its_layout_and_one_line(tmp_path):
    copy = _copy_package(tmp_path / "copy")
    (copy / "erpo_torchrl/envs/tinylake.py").write_text(TINY_FAMILY)
    (copy / "erpo_torchrl/layouts/tinylake").mkdir()
    (copy / "erpo_torchrl/layouts/tinylake/L0.txt").write_text("SxFF\nFxFH\nFFFH\nHFFG\n")
    _add_line_after(copy / "erpo_torchrl/envs/__init__.py", "(registers the WallsLava family)\n",
                    "from erpo_torchrl.envs import tinylake  # noqa: F401\n")
    assert _changed_files(copy) == ["erpo_torchrl/envs/__init__.py",
                                    "erpo_torchrl/envs/tinylake.py",
                                    "erpo_torchrl/layouts/tinylake/L0.txt"]
    done = _run(copy, f"""
        import json, sys
        import erpo_torchrl
        from erpo_torchrl.options import ERPOConfig, default_config
        assert erpo_torchrl.__file__.startswith({str(copy)!r})
        # ERPO's defaults: the family's own, found without registering anything first
        config = default_config("TinyLake")
        assert (config.total_frames, config.w, config.nu) == (12_345, 0.5, ERPOConfig().nu)
        import gymnasium as gym
        assert "erpo/TinyLake-L1-v0" in erpo_torchrl.register_envs()
        assert gym.make("erpo/TinyLake-L1-v0").unwrapped.desc[0, 1] == b"H"
        from erpo_torchrl.benchmark.cells import FAMILIES, benchmark_families, make_cells
        assert benchmark_families() == (*FAMILIES, "TinyLake")
        quick = make_cells("quick", families=["TinyLake"], levels=[1], algos=["erpo", "ppo"],
                           seeds=[0])
        standard = make_cells("standard", families=["TinyLake"], levels=[1], algos=["erpo"],
                              seeds=[0])
        from erpo_torchrl.baselines.hparams import load_hparams
        assert load_hparams("ppo", "TinyLake")["n_steps"] == 64
        assert load_hparams("a2c", "TinyLake") == load_hparams("a2c", None)
        from erpo_torchrl.envs.pictures import draw_level
        picture = draw_level("erpo/TinyLake-L1-v0", "TinyLake-L1.png")
        print(json.dumps({{"cells": [[c.env_id, c.budget] for c in quick + standard],
                          "picture": picture.stat().st_size}}))
    """)
    found = json.loads(done.stdout.strip().splitlines()[-1])
    # the declared budget, then the profiles' generic ones
    assert found["cells"] == [["erpo/TinyLake-L1-v0", 999], ["erpo/TinyLake-L1-v0", 4096],
                              ["erpo/TinyLake-L1-v0", 500_000]]
    assert found["picture"] > 0


TINY_BASELINE = '''\
"""Tabular Q-learning from the base level's Q*, under a name of its own."""

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.qlearning import train_qlearning

register_baseline(train_qlearning, name="qlearning-star", summary="Q-learning started at Q*",
                  hparams="qlearning", keywords={"warm_start": True})
'''


def test_a_new_baseline_is_one_module_and_one_line(tmp_path):
    copy = _copy_package(tmp_path / "copy")
    (copy / "erpo_torchrl/baselines/qlearning_star.py").write_text(TINY_BASELINE)
    _add_line_after(copy / "erpo_torchrl/baselines/__init__.py", '    "sb3",\n',
                    '    "qlearning_star",\n')
    assert _changed_files(copy) == ["erpo_torchrl/baselines/__init__.py",
                                    "erpo_torchrl/baselines/qlearning_star.py"]
    done = _run(copy, """
        import contextlib, io, sys
        from erpo_torchrl.cli import main
        helps = []
        for argv in (["train", "--help"], ["train", "erpo/FrozenLake-L1-v0", "--algo",
                     "qlearning-star", "--help"], ["sweep", "--help"]):
            out = io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
                main(argv)
            helps.append(" ".join(out.getvalue().split()))
        assert all("qlearning-star" in text for text in helps), helps
        assert "qlearning-star (Q-learning started at Q*)" in helps[0]
        assert "torch" not in sys.modules  # the help read the declaration from the source
        from erpo_torchrl.baselines import BASELINES, REGISTRY
        from erpo_torchrl.baselines.qlearning import train_qlearning
        assert BASELINES[-1] == "qlearning-star"
        assert REGISTRY["qlearning-star"].train_function() is train_qlearning
    """)
    assert done.returncode == 0


def _your_room_rows() -> list[list[str]]:
    """The rows of CONTRIBUTING.md's "your room" table (its cells, stripped)."""
    text = (ROOT / "CONTRIBUTING.md").read_text()
    section = text.split("## Your room", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    return [[cell.strip() for cell in row.strip("|").split("|")] for row in rows[2:]]


def test_every_file_the_your_room_table_names_exists():
    rows = _your_room_rows()
    assert {row[0].lower() for row in rows} >= {"an option", "a family", "a baseline",
                                                "a logger", "a collector backend"}
    named = [path for row in rows for cell in row for path in re.findall(r"`([^`\s]+)`", cell)
             if re.search(r"\.(py|md|yaml|txt|toml)$", path)]
    assert len(named) > 15
    assert all(any(p.startswith("tests/") for p in re.findall(r"`([^`\s]+)`", " ".join(row)))
               for row in rows), "every row names the test that proves it"
    # placeholders (<family>) stand for the new file itself; the folder holding it must exist
    missing = [path for path in named
               if not (ROOT / (path.split("<")[0] if "<" in path else path)).exists()]
    assert not missing


def test_ci_runs_the_readme_test_command_and_then_the_system_tier():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    commands = [line.strip() for line in ci if line.strip() and not line.lstrip().startswith("#")]
    assert commands.index("scripts/test.sh") < commands.index("exec scripts/test.sh --system")
    assert "\nscripts/test.sh " in (ROOT / "README.md").read_text()
    # scripts/test.sh leaves out exactly the tier the second command runs
    script = (ROOT / "scripts" / "test.sh").read_text()
    assert 'TIER=(-m "not system")' in script and "--system) TIER=(-m system)" in script
    tier = sorted(p.name for p in (ROOT / "tests").glob("test_*.py")
                  if re.search(r"^pytestmark = .*pytest\.mark\.system", p.read_text(), re.M))
    assert tier == ["test_docs.py", "test_examples.py", "test_large_layouts.py", "test_ray.py",
                    "test_signals.py", "test_worker_faults.py"]
