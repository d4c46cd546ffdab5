"""The pages that show runnable commands run them: every ``bash`` and ``python`` block of
``docs/own-problem.md``, as it stands, in order, from a copy of the repository's root."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# the system tier (scripts/test.sh --system; .ci/run runs both tiers)
pytestmark = pytest.mark.system

ROOT = Path(__file__).resolve().parents[1]


def _script(page: Path) -> str:
    """The page's ``bash`` blocks verbatim and its ``python`` blocks fed to python, in order."""
    parts = ["set -euo pipefail"]
    for chunk in page.read_text().split("```")[1::2]:
        lang, _, body = chunk.partition("\n")
        if lang == "bash":
            parts.append(body)
        elif lang == "python":
            parts.append(f"python - <<'PYTHON_BLOCK'\n{body}PYTHON_BLOCK")
    return "\n".join(parts) + "\n"


def _json_lines(out: str) -> list[dict]:
    lines = []
    for line in out.splitlines():
        try:
            lines.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return [line for line in lines if isinstance(line, dict)]


def test_own_problem_page_runs_as_written_and_its_numbers_hold(tmp_path):
    for name in ("docs", "trainers"):  # the repository's root, as the page's commands expect
        (tmp_path / name).symlink_to(ROOT / name)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    done = subprocess.run(["bash", "-c", _script(ROOT / "docs" / "own-problem.md")],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    solve, train, evaluated, export, export_sb3, evaluated_sb3, rmax_b, maps, from_dqn = (
        _json_lines(done.stdout))
    # the command line: the stock optimum scores 0 on the changed lake; ERPO reaches V*
    assert solve["optimal_return"] == pytest.approx(0.8775, abs=1e-4)
    assert train["base_return"] == 0.0 and train["converged"] is True
    assert train["optimal_return"] == pytest.approx(0.8775, abs=1e-4)
    assert train["frames_to_converge"] == 3_600
    assert evaluated["converged"] is True and evaluated["table_sha256"] == train["table_sha256"]
    assert evaluated["success_rate"] == pytest.approx(0.9801, abs=1e-4)
    assert evaluated["mean_ep_length"] == pytest.approx(14.09, abs=0.005)
    assert evaluated["greedy_success_rate"] == 1.0 and evaluated["greedy_mean_ep_length"] == 14.0
    # the greedy table written exactly, as a TorchRL actor and as a stable-baselines3 model
    for exported in (export, export_sb3):
        assert exported["table"] == "greedy" and exported["check"]["greedy_equal"] == 64
        assert exported["table_return"] == pytest.approx(train["greedy_return"], abs=1e-12)
        assert exported["actor_return"] == pytest.approx(train["greedy_return"], abs=1e-9)
        assert exported["seconds"] < 5
    assert (tmp_path / "actor.pt").is_file() and (tmp_path / "model.zip").is_file()
    # the model evaluated as a policy file: the greedy policy's figures, exact
    assert evaluated_sb3["policy_kind"] == "stable-baselines3 model"
    assert evaluated_sb3["episode_figures"] == "exact" and evaluated_sb3["converged"] is True
    assert evaluated_sb3["success_rate"] == pytest.approx(1.0)
    assert evaluated_sb3["return"] == pytest.approx(train["greedy_return"], abs=1e-9)
    # the classic explorer on the user's env, against the user's old policy
    assert (rmax_b["algo"], rmax_b["env"], rmax_b["base_return"]) == ("rmax-b",
                                                                       "FrozenLake8x8-v1", 0.0)
    assert rmax_b["converged"] is True and rmax_b["frames_to_converge"] == 45
    # the old 12x12 map and the new one
    assert maps["base_return"] == 0.0 and maps["converged"] is True
    assert maps["optimal_return"] == pytest.approx(0.8097, abs=1e-4)
    assert maps["frames_to_converge"] == 3_900
    assert from_dqn["converged"] is True
    # Python: the line the page quotes
    assert "True 0.0 0.9509900498999999 0.9509900498999999 runs/my_lake/policy.pt" in done.stdout
    # Hydra: the same 8x8 run, evaluated exactly on the tabular backend
    hydra = json.loads((tmp_path / "runs" / "hydra_lake" / "result.json").read_text())
    assert hydra["converged"] is True and hydra["backend"] == "tabular"
    assert hydra["optimal_return"] == pytest.approx(train["optimal_return"])
    assert (tmp_path / "runs" / "hydra_lake" / "policy.pt").is_file()
