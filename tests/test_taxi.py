"""The Taxi family: registration, layouts, model/env agreement, walls both ways, levels that cut the
base policy, parser errors and the gymnasium/TorchRL env checks."""

import functools

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.toy_text.taxi import TaxiEnv

import erpo_torchrl  # noqa: F401  (registers the environments)
import erpo_torchrl.envs.taxi  # noqa: F401  (registers the Taxi family)
from erpo_torchrl.envs import LayoutError, base_policy, get_level, level_ids, tabular_model
from erpo_torchrl.envs.taxi import (
    DROPOFF,
    EAST,
    NORTH,
    PICKUP,
    SOUTH,
    TAXI_MAX_STEPS,
    WEST,
    make_taxi,
    read_taxi_layout,
)
from erpo_torchrl.tabular import evaluate_policy, value_iteration

from helpers import (
    assert_gymnasium_check_env_passes,
    assert_torchrl_check_env_specs_passes,
    step_every_pair,
    write_layout,
)

LEVELS = [f"erpo/Taxi-L{k}-v0" for k in range(4)]

# gymnasium's Taxi map in this project's format (its walls between columns, none between rows)
GYMNASIUM_MAP = """\
# gymnasium's map
+-+-+-+-+-+
|R: | : :G|
+ + + + + +
| : | : : |
+ + + + + +
| : : : : |
+ + + + + +
| | : | : |
+ + + + + +
|Y| : |B: |
+-+-+-+-+-+
"""


@functools.lru_cache(maxsize=None)
def optimal_return(env_id):
    """V* of a level (cached: value iteration on 500 states is the slow part of these tests)."""
    return value_iteration(tabular_model(env_id)).optimal_return


def test_every_level_is_registered_with_its_cap():
    assert set(LEVELS) <= set(level_ids())
    for env_id in LEVELS:
        spec = get_level(env_id)
        env = gym.make(env_id)
        assert env.spec.max_episode_steps == spec.max_steps == TAXI_MAX_STEPS == 200
        assert spec.gamma == 0.99 and spec.family == "Taxi" and spec.base_id == LEVELS[0]
        assert env.observation_space.n == 500 and env.action_space.n == 6


def test_levels_add_walls():
    walls = [gym.make(i).unwrapped.layout.blocked for i in LEVELS]
    for fewer, more in zip(walls, walls[1:]):
        assert fewer < more  # strictly more blocked moves, and every earlier wall kept
    # the base level only has the border
    assert len(walls[0]) == 4 * 5  # five cells on each side of the border


def step_all(env, n_states):
    """``(next_state, reward, terminated)`` of every (s, a), stepping the env from a set state."""
    return step_every_pair(env, range(n_states), put=lambda e, s: setattr(e, "s", s))


@pytest.mark.parametrize("env_id", LEVELS)
def test_model_matches_the_env_step_by_step(env_id):
    model = tabular_model(env_id)
    env = gym.make(env_id).unwrapped
    for (s, a), (s_next, reward, terminated) in step_all(env, model.n_states).items():
        assert model.transitions[s, a, s_next] == 1.0
        assert model.rewards[s, a, s_next] == reward
        assert bool(model.terminated[s, a, s_next]) == terminated


def test_gymnasium_map_reproduces_gymnasiums_taxi(tmp_path):
    ours = make_taxi(layout=write_layout(tmp_path, GYMNASIUM_MAP))
    theirs = TaxiEnv()  # the class itself: gymnasium 1.4 moved the id on to Taxi-v4
    assert ours.observation_space == theirs.observation_space
    np.testing.assert_allclose(ours.initial_state_distrib, theirs.initial_state_distrib)
    assert step_all(ours, 500) == step_all(theirs, 500)


def test_walls_block_moves_both_ways():
    env = make_taxi(level=3)
    # level 3's wall between rows 2 and 3 (0-based), open only in the east column
    below = env.encode(3, 1, 0, 1)
    above = env.encode(2, 1, 0, 1)
    assert env.P[below][NORTH][0][1:] == (below, -1, False)
    assert env.P[above][SOUTH][0][1:] == (above, -1, False)
    assert env.P[env.encode(3, 4, 0, 1)][NORTH][0][1] == env.encode(2, 4, 0, 1)
    # gymnasium's wall between columns 1 and 2 of the top row
    west, east = env.encode(0, 1, 0, 1), env.encode(0, 2, 0, 1)
    assert env.P[west][EAST][0][1:] == (west, -1, False)
    assert env.P[east][WEST][0][1:] == (east, -1, False)
    assert env.P[env.encode(1, 1, 0, 1)][EAST][0][1] == env.encode(1, 2, 0, 1)
    # the border
    corner = env.encode(0, 0, 1, 2)
    assert env.P[corner][NORTH][0][1] == env.P[corner][WEST][0][1] == corner


def test_pickup_and_dropoff_rules():
    env = make_taxi(level=0)  # R (0, 0), G (0, 4), Y (4, 0), B (4, 3)
    assert env.P[env.encode(0, 0, 0, 1)][PICKUP][0][1:] == (env.encode(0, 0, 4, 1), -1, False)
    assert env.P[env.encode(0, 1, 0, 1)][PICKUP][0][1:] == (env.encode(0, 1, 0, 1), -10, False)
    assert env.P[env.encode(0, 4, 4, 1)][DROPOFF][0][1:] == (env.encode(0, 4, 1, 1), 20, True)
    # on board at another station: the passenger is set down there
    assert env.P[env.encode(4, 3, 4, 1)][DROPOFF][0][1:] == (env.encode(4, 3, 3, 1), -1, False)
    assert env.P[env.encode(2, 2, 4, 1)][DROPOFF][0][1:] == (env.encode(2, 2, 4, 1), -10, False)
    starts = env.initial_state_distrib.nonzero()[0]
    assert len(starts) == 25 * 4 * 3  # taxi anywhere, passenger at a station, another destination
    assert all(env.decode(s)[2] not in (4, env.decode(s)[3]) for s in starts)


def test_base_policy_is_optimal_on_the_base_level():
    model = tabular_model(LEVELS[0])
    assert evaluate_policy(model, base_policy(LEVELS[0])) == pytest.approx(
        optimal_return(LEVELS[0]), rel=1e-12)


@pytest.mark.parametrize("env_id", LEVELS[1:])
def test_each_level_cuts_the_base_policy_far_below_the_optimum(env_id):
    model = tabular_model(env_id)
    optimal = optimal_return(env_id)
    base = evaluate_policy(model, base_policy(env_id))
    # the base policy drives into a new wall from many starts and stays there until the cap
    assert base < optimal - 50


def test_levels_get_harder():
    optima = [optimal_return(i) for i in LEVELS]
    assert optima == sorted(optima, reverse=True) and len(set(optima)) == 4


@pytest.mark.parametrize(
    "text, message",
    [
        ("+-+-+\n|R:G|\n+ + +\n|YxB|\n+-+-+\n", r"layout.txt:4:3: unknown character 'x'"),
        ("# c\n+-+-+\n|R:G|\n+ +\n|Y:B|\n+-+-+\n",
         r"layout.txt:4:4: the layout is not rectangular"),
        ("+-+-+\n|R:G|\n+ + +\n|Y:B|\n", r"layout.txt:4:1: .*odd number"),
        ("+-+-+-\n|R:G:|\n+ + +-\n|Y:B:|\n+-+-+-\n", r"layout.txt:1:6: .*odd width"),
        ("+-+-+\n|R-G|\n+ + +\n|Y:B|\n+-+-+\n",
         r"layout.txt:2:3: '-' out of place: between columns"),
        ("+-+-+\n|R:G|\n+|+ +\n|Y:B|\n+-+-+\n", r"layout.txt:3:2: '\|' out of place: between rows"),
        ("+-+-+\n|R:G:\n+ + +\n|Y:B|\n+-+-+\n", r"layout.txt:2:5: ':' out of place: the border"),
        ("+-+ +\n|R:G|\n+ + +\n|Y:B|\n+-+-+\n", r"layout.txt:1:4: ' ' out of place: the border"),
        ("+-+-+\n|R:G|\n+ : +\n|Y:B|\n+-+-+\n", r"layout.txt:3:3: ':' out of place: a corner"),
        ("+-+-+\n|R|||\n+ + +\n|Y:B|\n+-+-+\n", r"layout.txt:2:4: '\|' out of place: a cell"),
        ("+-+-+\n|R:G|\n+ + +\n|Y: |\n+-+-+\n", r"missing 'B'"),
        ("+-+-+-+\n|R:G:R|\n+ + + +\n|Y:B: |\n+-+-+-+\n",
         r"layout.txt:2:6: duplicate station 'R' \(also at line 2 column 2\)"),
        ("# c\n+-+-+\n|R:G|\n+-+-+\n|Y:B|\n+-+-+\n",
         r"layout.txt:5:2: station 'Y' cannot be reached from station 'R'"),
        ("# only a comment\n\n", r"no rows"),
    ],
)
def test_malformed_layouts_are_refused_with_line_and_column(tmp_path, text, message):
    with pytest.raises(LayoutError, match=message):
        read_taxi_layout(write_layout(tmp_path, text))


def test_a_user_layout_builds_an_env(tmp_path):
    env = make_taxi(layout=write_layout(tmp_path, "+-+-+-+\n|R: :G|\n+ +-+ +\n|Y: :B|\n+-+-+-+\n"))
    assert env.observation_space.n == 2 * 3 * 5 * 4
    with pytest.raises(ValueError, match="exactly one of level"):
        make_taxi(level=1, layout="x.txt")
    with pytest.raises(ValueError, match=r"level must be one of 0..3, got 7"):
        make_taxi(level=7)


def test_render_ansi_marks_the_taxi():
    env = gym.make(LEVELS[1], render_mode="ansi")
    env.reset(seed=3)
    text = env.render()
    assert text.count("T") + text.count("@") == 1 and "+-+-+-+-+ +" in text


@pytest.mark.parametrize("env_id", LEVELS)
def test_gymnasium_check_env_passes(env_id):
    assert_gymnasium_check_env_passes(gym.make(env_id).unwrapped, skip_render_check=True)


def test_torchrl_check_env_specs_passes():
    from torchrl.envs import GymEnv

    assert_torchrl_check_env_specs_passes(GymEnv(LEVELS[1]))
