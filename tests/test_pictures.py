"""Pictures of the levels (``erpo envs --draw``) and the paths traced on them."""

import erpo_torchrl  # noqa: F401  (registers the families)
import pytest
import torch

from erpo_torchrl.cli import main
from erpo_torchrl.envs import base_policy, level_ids, tabular_model
from erpo_torchrl.envs.pictures import draw_level, most_likely_path
from erpo_torchrl.tabular import value_iteration

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _changed_grid_levels():
    return [
        env_id for env_id in level_ids()
        if not env_id.endswith("L0-v0") and "Taxi" not in env_id and "Slippery" not in env_id
    ]


@pytest.mark.parametrize("env_id", _changed_grid_levels())
def test_on_every_changed_grid_level_the_optimal_path_reaches_a_goal_and_the_base_path_does_not(env_id):
    model = tabular_model(env_id)
    optimal, reached = most_likely_path(model, value_iteration(model).policy, model.max_steps)
    assert reached and len(optimal) >= 2
    _, base_reached = most_likely_path(model, base_policy(env_id), model.max_steps)
    assert not base_reached


def test_the_traced_path_follows_the_model_step_by_step():
    model = tabular_model("erpo/FrozenLake-L1-v0")
    policy = value_iteration(model).policy
    path, reached = most_likely_path(model, policy, model.max_steps)
    assert reached and path[0] == int(model.start.argmax())
    for state, next_state in zip(path, path[1:]):
        assert model.transitions[state, int(policy[state].argmax()), next_state] == 1.0
    # gamma ** (steps - 1) for a reward of 1 on the last step: the path is an optimal one
    assert model.gamma ** (len(path) - 2) == pytest.approx(value_iteration(model).optimal_return)


def test_a_path_that_loops_stops_at_the_first_repeat():
    model = tabular_model("erpo/CliffWalking-L1-v0")
    up = torch.zeros(model.n_states, model.n_actions)
    up[:, 0] = 1.0  # always up: the agent ends pressed against the top edge
    path, reached = most_likely_path(model, up, model.max_steps)
    assert not reached and len(path) == len(set(path))


@pytest.mark.parametrize(
    "env_id",
    ["erpo/FrozenLake-L2-v0", "erpo/CliffWalking-L3-v0", "erpo/Taxi-L1-v0",
     "erpo/DistributionShift-L1-v0", "erpo/WallsLava-L3-v0"],
)
def test_every_family_draws_as_a_png(env_id, tmp_path):
    path = draw_level(env_id, tmp_path / "sub" / "level.png")
    assert path.read_bytes()[:8] == PNG_SIGNATURE and path.stat().st_size > 2000


def test_erpo_envs_draw_writes_one_picture_per_level(tmp_path, capsys, monkeypatch):
    # drawing all levels is slow-ish: check the command on two of them
    import erpo_torchrl.envs

    keep = ["erpo/FrozenLake-L0-v0", "erpo/Taxi-L3-v0"]
    monkeypatch.setattr(erpo_torchrl.envs, "level_ids", lambda: keep)
    assert main(["envs", "--draw", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FrozenLake-L0.png", "Taxi-L3.png"]
    assert "erpo/Taxi-L3-v0" in capsys.readouterr().out
