"""The examples of docs/examples run and reach what they claim."""

import importlib.util
from pathlib import Path

import pytest

# the system tier (scripts/test.sh --system; .ci/run runs both tiers)
pytestmark = pytest.mark.system

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_deep_to_erpo_adapts_a_ppo_policy_and_distils_it_back(capsys, monkeypatch):
    # PPO's budget, the example's own knob: 12 batches of 4,096 frames, not its 100,000 (the
    # seeded run's greedy policy is optimal on the old lake from 24,576 frames)
    monkeypatch.setenv("PPO_FRAMES", "49152")
    lines = {line["stage"]: line for line in _load("deep_to_erpo").main()}
    assert lines["ppo"]["converged"]  # PPO solved the old lake
    assert lines["tabulate"]["greedy_return"] == 0.0  # and walks into the new holes
    assert lines["erpo"]["converged"]  # ERPO adapted its table to the changed lake
    # the distilled MLP acts as the adapted table's greedy policy: within 1% of it
    assert lines["distil"]["return"] == pytest.approx(lines["erpo"]["greedy_return"], rel=0.01)
    assert lines["distil"]["converged"]
    assert len(capsys.readouterr().out.strip().splitlines()) == 4  # one JSON line per stage
