"""A 10^4-state layout pair, as a user gives one: through the command line, the Python API and
Hydra, the same exact model, V* and run."""

import json

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.run import adapt
from erpo_torchrl.benchmark.scale import lake_pair
from erpo_torchrl.cli import main as erpo_main
from erpo_torchrl.envs import register_layout, tabular_model
from erpo_torchrl.options import default_config

from test_hydra_configs import TRAIN

# the system tier (scripts/test.sh --system; .ci/run runs both tiers)
pytestmark = pytest.mark.system

N, FRAMES = 100, 3_000


@pytest.fixture
def maps(tmp_path):
    paths = []
    for name, desc in zip(("old", "new"), lake_pair(N)):
        paths.append(tmp_path / f"{name}.txt")
        paths[-1].write_text("\n".join(desc) + "\n")
    return paths


def test_a_ten_thousand_state_pair_runs_alike_through_the_cli_the_api_and_hydra(
        maps, capsys, tmp_path):
    old, new = maps
    code = erpo_main(["train", "erpo/FrozenLake", "--base-layout", str(old), "--layout", str(new),
                      "--gamma", "0.999", "--max-steps", "400", "--total-frames", str(FRAMES),
                      "--json", "--logger", "none", "--log-dir", str(tmp_path / "runs")])
    assert code == 0
    cli = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # the shortest path is 2 N - 2 steps, paid on the last: V* = 0.999^(2 N - 3); the base policy
    # walks into the new hole at its sixth step
    assert cli["optimal_return"] == pytest.approx(0.999 ** (2 * N - 3), rel=1e-12)
    assert (cli["base_return"], cli["gamma"], cli["max_steps"]) == (0.0, 0.999, 400)
    assert cli["frames"] == FRAMES and cli["greedy_return"] <= cli["optimal_return"]
    env_id = register_layout("erpo/FrozenLake-L0-v0", new, base_layout=old, gamma=0.999,
                             max_steps=400)
    assert tabular_model(env_id).n_states == N * N
    api = adapt(env_id, config=default_config("FrozenLake").replace(total_frames=FRAMES))
    with initialize_config_dir(config_dir=str(TRAIN.parent / "config"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[
            "env=erpo_frozenlake", f"env.layout={new}", f"+env.base_layout={old}",
            "+env.gamma=0.999", "+env.max_steps=400", f"trainer.total_frames={FRAMES}",
            "trainer.logger=null", "trainer.progress_bar=false"])
    hydra = instantiate(cfg.trainer).erpo_run.train()
    for other in (api, hydra):
        for key in ("optimal_return", "base_return", "greedy_return", "final_return", "frames",
                    "table_sha256"):
            assert other[key] == cli[key], key
    assert torch.equal(api["policy"].training_policy(), hydra["policy"].training_policy())


def test_bench_scale_measures_each_size_in_its_own_process(tmp_path, capsys):
    from erpo_torchrl.benchmark import scale

    assert scale.main(["--sides", "7", "12", "--frames", "3000", "--json",
                       "--figure", str(tmp_path / "scale.png")]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [row["states"] for row in rows] == [49, 144]
    for row in rows:
        n = row["side"]
        assert row["optimal_return"] == pytest.approx(0.999 ** (2 * n - 3), rel=1e-12)
        assert row["base_return"] == 0.0 and 0 < row["uniform_return"] < row["optimal_return"]
        assert row["vi_backups"] == 2 * n - 1  # the values reach the start; one more changes none
        assert row["erpo_frames"] <= 3000 and row["env_steps_per_s"] > 0
        assert row["peak_rss_mib"] > 100  # torch's own
        if row["erpo_converged"]:
            assert row["erpo_frames_to_converge"] <= row["erpo_frames"]
    assert (tmp_path / "scale.png").read_bytes()[:4] == b"\x89PNG"
    assert [row["preset"] for row in rows] == ["default", "default"]
    assert scale.main(["--sides", "7", "--frames", "3000", "--json", "--preset", "large"]) == 0
    (large,) = json.loads(capsys.readouterr().out)
    assert large["preset"] == "large" and large["optimal_return"] == rows[0]["optimal_return"]
    with pytest.raises(SystemExit):
        scale.main(["--sides", "3"])
    assert "a side must be an integer of at least 7, got 3" in capsys.readouterr().err
