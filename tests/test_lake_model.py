"""A large FrozenLake layout's model, built from the map, is gymnasium's P to the bit."""

import random

import gymnasium as gym
import pytest
import torch

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.envs import lake_model as lake_module
from erpo_torchrl.envs import register_layout, tabular_model
from erpo_torchrl.envs.lake_model import lake_model
from erpo_torchrl.tabular import TabularModel

FIELDS = ("next_states", "next_probs", "next_rewards", "next_terminated", "start")


def _random_map(n: int, seed: int, holes: float = 0.2) -> list[str]:
    rng = random.Random(seed)
    rows = [["H" if rng.random() < holes else "F" for _ in range(n)] for _ in range(n)]
    rows[0][0], rows[-1][-1] = "S", "G"
    rows[rng.randrange(n)][rng.randrange(n)] = "G"  # a second goal, anywhere
    return ["".join(row) for row in rows]


@pytest.mark.parametrize("slippery", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_large_lake_is_the_model_of_gymnasium_s_p(slippery, seed):
    desc = _random_map(53, seed)  # 2,809 states: past the maps read from P
    built = lake_model(desc, slippery=slippery, gamma=0.999, max_steps=400)
    read = TabularModel.from_toy_text(gym.make("FrozenLake-v1", desc=desc, is_slippery=slippery),
                                      gamma=0.999, max_steps=400)
    for name in FIELDS:
        assert torch.equal(getattr(built, name), getattr(read, name)), name
    assert built.n_successors == (3 if slippery else 1)


def test_small_maps_and_a_gymnasium_whose_lake_differs_are_read_from_p(monkeypatch, tmp_path):
    assert lake_model(_random_map(50, 0), slippery=False, gamma=0.99, max_steps=200) is None
    monkeypatch.setattr(lake_module, "_agrees_with_gymnasium", lambda: False)
    assert lake_model(_random_map(60, 0), slippery=False, gamma=0.99, max_steps=200) is None
    # a layout level then still has its exact model, through P
    (tmp_path / "old.txt").write_text("\n".join(_random_map(60, 1, holes=0.0)) + "\n")
    (tmp_path / "new.txt").write_text("\n".join(_random_map(60, 2, holes=0.05)) + "\n")
    env_id = register_layout("erpo/FrozenLake-L0-v0", tmp_path / "new.txt",
                             base_layout=tmp_path / "old.txt", gamma=0.999, max_steps=300)
    model = tabular_model(env_id)
    assert (model.n_states, model.gamma, model.max_steps) == (3600, 0.999, 300)


def test_a_layout_level_with_its_own_discount_and_cap_is_built_from_its_map(tmp_path):
    n = 70
    (tmp_path / "old.txt").write_text("\n".join(_random_map(n, 3, holes=0.0)) + "\n")
    (tmp_path / "new.txt").write_text("\n".join(_random_map(n, 4, holes=0.1)) + "\n")
    env_id = register_layout("erpo/FrozenLakeSlippery-L0-v0", tmp_path / "new.txt",
                             base_layout=tmp_path / "old.txt", gamma=0.995, max_steps=600)
    assert env_id.endswith("-g0.995-t600-v0")
    model = tabular_model(env_id)
    read = TabularModel.from_toy_text(
        gym.make("FrozenLake-v1", desc=(tmp_path / "new.txt").read_text().split(),
                 is_slippery=True), gamma=0.995, max_steps=600)
    for name in FIELDS:
        assert torch.equal(getattr(model, name), getattr(read, name)), name
    with pytest.raises(ValueError, match="gamma must be in \\(0, 1\\], got 1.5"):
        register_layout("erpo/FrozenLake-L0-v0", tmp_path / "new.txt",
                        base_layout=tmp_path / "old.txt", gamma=1.5)
    with pytest.raises(ValueError, match="needs the old map too"):
        register_layout("erpo/FrozenLake-L0-v0", tmp_path / "new.txt", max_steps=600)
