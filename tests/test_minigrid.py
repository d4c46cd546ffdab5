"""The minigrid families (DistributionShift, WallsLava): registration, layouts, model/env agreement,
levels that cut the base policy, parser errors and the gymnasium/TorchRL env checks."""

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch
from minigrid.minigrid_env import MiniGridEnv

import erpo_torchrl  # noqa: F401  (registers the environments)
from erpo_torchrl.envs import (
    LayoutError,
    base_policy,
    get_level,
    level_ids,
    make_tabular_env,
    register_layout,
    tabular_model,
)
from erpo_torchrl.envs.distributionshift import DISTRIBUTIONSHIFT_MAX_STEPS, make_distributionshift
from erpo_torchrl.envs.minigrid_grid import (
    FORWARD,
    LEFT,
    RIGHT,
    TabularMiniGrid,
    read_minigrid_layout,
)
from erpo_torchrl.envs.wallslava import WALLSLAVA_MAX_STEPS, make_wallslava
from erpo_torchrl.tabular import evaluate_policy, value_iteration

from helpers import assert_gymnasium_check_env_passes, step_every_pair

DISTRIBUTIONSHIFT = [f"erpo/DistributionShift-L{k}-v0" for k in range(4)]
WALLSLAVA = [f"erpo/WallsLava-L{k}-v0" for k in range(4)]
LEVELS = DISTRIBUTIONSHIFT + WALLSLAVA
# steps of the shortest path to the goal on each level (the layout files' comments say the same)
SHORTEST_PATH = dict(zip(LEVELS, [11, 13, 15, 17, 11, 12, 13, 14]))
GAMMA = 0.99


def write(tmp_path, text, name="layout.txt"):
    path = tmp_path / name
    path.write_text(text)
    return path


@functools.lru_cache(maxsize=None)
def layout_rows(env_id):
    """The rows of a level's layout (cached: building an env builds its model too)."""
    return gym.make(env_id).unwrapped.layout.rows


def cells(env_id, char):
    """How many cells of a level's layout hold ``char``."""
    return sum(row.count(char) for row in layout_rows(env_id))


def test_every_level_is_registered_with_its_size_and_cap():
    assert set(LEVELS) <= set(level_ids())
    for family, ids, size, cap in (
        ("DistributionShift", DISTRIBUTIONSHIFT, 9, DISTRIBUTIONSHIFT_MAX_STEPS),
        ("WallsLava", WALLSLAVA, 8, WALLSLAVA_MAX_STEPS),
    ):
        assert cap == 4 * size * size  # minigrid's default cap for the size
        for env_id in ids:
            spec = get_level(env_id)
            env = gym.make(env_id)
            assert env.spec.max_episode_steps == spec.max_steps == cap
            assert spec.gamma == GAMMA and spec.family == family and spec.base_id == ids[0]
            assert env.observation_space == gym.spaces.Discrete(size * size * 4)
            assert env.action_space == gym.spaces.Discrete(3)
            assert isinstance(env.unwrapped.minigrid, MiniGridEnv)


def test_levels_grow_the_lava_and_the_walls():
    lava = [cells(i, "L") for i in DISTRIBUTIONSHIFT]
    assert lava == sorted(lava) and len(set(lava)) == 4
    # every level keeps the lava of the ones before it
    for lower, higher in zip(DISTRIBUTIONSHIFT, DISTRIBUTIONSHIFT[1:]):
        low, high = (np.array([list(row) for row in layout_rows(i)]) for i in (lower, higher))
        assert ((low == "L") <= (high == "L")).all()
    border = 4 * 8 - 4
    # WallsLava: level 0 is empty, 1 adds lava, 2 walls, 3 both (exactly 1's lava and 2's walls)
    assert [cells(i, "L") for i in WALLSLAVA] == [0, 3, 0, 3]
    assert [cells(i, "W") - border for i in WALLSLAVA] == [0, 0, 5, 5]
    level1, level2, level3 = (layout_rows(i) for i in WALLSLAVA[1:])
    assert all(
        c3 == (c1 if c1 == "L" else c2) for r1, r2, r3 in zip(level1, level2, level3)
        for c1, c2, c3 in zip(r1, r2, r3)
    )


def step_every_state(env):
    """``(next_state, reward, terminated)`` of every ``(s, a)`` the agent can be in, stepping the
    real env (its minigrid agent put in ``s``)."""
    states = [s for s in range(env.observation_space.n) if not env.unwrapped.is_wall(s)]
    return step_every_pair(env, states, put=lambda e, s: setattr(e.unwrapped, "s", s))


@pytest.mark.parametrize("env_id", LEVELS)
def test_model_matches_the_env_step_by_step(env_id):
    model = tabular_model(env_id)
    # through gym.make's wrappers but the outermost, the TimeLimit: the loop outlasts the cap
    env = gym.make(env_id).env
    assert not isinstance(env, gym.wrappers.TimeLimit)
    outcomes = step_every_state(env)
    for (s, a), (s_next, reward, terminated) in outcomes.items():
        assert model.transitions[s, a, s_next] == 1.0
        assert model.rewards[s, a, s_next] == reward
        assert bool(model.terminated[s, a, s_next]) == terminated
        assert not env.unwrapped.is_wall(s_next)
    # states inside walls are never reached, and absorbing in the model
    walls = [s for s in range(model.n_states) if env.unwrapped.is_wall(s)]
    assert len(outcomes) == 3 * (model.n_states - len(walls))
    assert (model.transitions[walls, :, walls] == 1).all() and model.rewards[walls].eq(0).all()
    assert model.start[env.reset(seed=0)[0]] == 1.0


def test_turns_walls_lava_and_the_goal():
    env = gym.make(WALLSLAVA[3])
    s, _ = env.reset(seed=0)
    unwrapped = env.unwrapped
    assert unwrapped.decode(s) == (1, 1, 0)  # the top-left cell, facing east
    assert unwrapped.decode(env.step(LEFT)[0]) == (1, 1, 3)
    assert unwrapped.decode(env.step(RIGHT)[0]) == (1, 1, 0)
    env.step(FORWARD)
    assert unwrapped.decode(env.step(FORWARD)[0]) == (3, 1, 0)
    # the wall down the middle: forward leaves the agent where it is, the episode goes on
    assert env.step(FORWARD)[:3] == (unwrapped.encode(3, 1, 0), 0.0, False)
    # down to the door, through it, and down towards the lava beside the goal's column
    for action in [RIGHT, FORWARD, FORWARD, FORWARD, LEFT, FORWARD, FORWARD, FORWARD]:
        s, reward, terminated, _, _ = env.step(action)
        assert reward == 0.0 and not terminated
    assert unwrapped.decode(s) == (6, 4, 0)
    env.step(RIGHT)
    assert env.step(FORWARD)[:3] == (unwrapped.encode(6, 5, 1), 0.0, True)  # lava: the end, 0
    unwrapped.s = unwrapped.encode(5, 6, 0)
    assert env.step(FORWARD)[:3] == (unwrapped.encode(6, 6, 0), 1.0, True)  # the goal: 1


def test_actions_and_states_outside_the_env_are_refused():
    env = make_wallslava(level=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be one of 0 \(left\), .*, got 3"):
        env.step(3)  # minigrid's pickup: not an action here
    with pytest.raises(ValueError, match=r"state 0 is not one the agent can be in"):
        env.s = 0  # the top-left corner is a wall
    with pytest.raises(ValueError, match=r"state 256 is not one the agent can be in"):
        env.s = 256


def test_the_episode_is_cut_at_the_cap():
    env = gym.make(WALLSLAVA[2])
    env.reset(seed=0)
    for t in range(1, WALLSLAVA_MAX_STEPS + 1):
        _, _, terminated, truncated, _ = env.step(LEFT)  # turning on the spot forever
        assert not terminated and truncated == (t == WALLSLAVA_MAX_STEPS)


def test_base_policy_is_optimal_on_the_base_levels():
    for env_id in (DISTRIBUTIONSHIFT[0], WALLSLAVA[0]):
        model = tabular_model(env_id)
        optimal = value_iteration(model).optimal_return
        assert optimal == pytest.approx(GAMMA ** (SHORTEST_PATH[env_id] - 1), rel=1e-12)
        assert evaluate_policy(model, base_policy(env_id)) == pytest.approx(optimal, rel=1e-12)


@pytest.mark.parametrize("env_id", DISTRIBUTIONSHIFT[1:] + WALLSLAVA[1:])
def test_each_level_cuts_the_base_policy_below_the_optimum(env_id):
    model = tabular_model(env_id)
    optimal = value_iteration(model).optimal_return
    # the reward of reaching the goal after t steps is gamma ** (t - 1)
    assert optimal == pytest.approx(GAMMA ** (SHORTEST_PATH[env_id] - 1), rel=1e-12)
    # the base policy walks into lava or into a wall it then pushes against until the cap
    assert evaluate_policy(model, base_policy(env_id)) == 0.0


def test_levels_get_harder():
    for ids in (DISTRIBUTIONSHIFT, WALLSLAVA):
        optima = [value_iteration(tabular_model(i)).optimal_return for i in ids]
        assert optima == sorted(optima, reverse=True) and len(set(optima)) == 4


@pytest.mark.parametrize(
    "text, message",
    [
        ("WWWWW\nW>xGW\nWWWWW\n", r"layout.txt:2:3: unknown character 'x'"),
        ("# c\nWWWWW\nW>.GW\nWWWW\n", r"layout.txt:4:5: the layout is not rectangular"),
        ("# c\nWWWWW\nW>.G.\nWWWWW\n",
         r"outer border of a WallsLava layout must be all walls 'W'; line 3 column 5 holds '.'"),
        ("WWWWW\nW..GW\nWWWWW\n", r"exactly one start, .*'>' 'v' '<' '\^' \(none found\)"),
        ("# c\nWWWWWW\nW>.<GW\nWWWWWW\n",
         r"exactly one start.* \(line 3 column 2, line 3 column 4\)"),
        ("WWWWW\nW>..W\nWWWWW\n", r"at least one goal 'G'"),
        ("# c\n\nWWWWWW\nW>.LGW\nWWWWWW\n",
         r"no goal 'G' can be reached from the start at line 4 column 2 without crossing lava"),
        ("WWWWWW\nWv.WGW\nW..W.W\nWWWWWW\n", r"no goal 'G' can be reached from the start at "
         r"line 2 column 2"),
        ("# only a comment\n\n", r"no rows"),
    ],
)
def test_malformed_layouts_are_refused_with_line_and_column(tmp_path, text, message):
    with pytest.raises(LayoutError, match=message):
        read_minigrid_layout(write(tmp_path, text), family="WallsLava")


def test_a_user_layout_builds_an_env(tmp_path):
    layout = read_minigrid_layout(write(tmp_path, "WWWWW\nW.GWW\nW^..W\nWWWWW\n"), family="x")
    assert (layout.start, layout.start_dir, layout.width, layout.height) == ((1, 2), 3, 5, 4)
    env = TabularMiniGrid(layout)
    assert env.observation_space.n == 5 * 4 * 4 and env.minigrid.max_steps == 4 * 5 * 4
    assert env.reset(seed=0)[0] == env.encode(1, 2, 3)
    with pytest.raises(ValueError, match="exactly one of level"):
        make_wallslava(level=1, layout="x.txt")
    with pytest.raises(ValueError, match=r"level must be one of 0..3, got 7"):
        make_distributionshift(level=7)


def test_a_layout_file_registers_a_level_of_the_family(tmp_path):
    rows = list(layout_rows(WALLSLAVA[1]))
    rows[4] = "W.LLL.LW"  # more lava across the left-hand column's way round
    env_id = register_layout(WALLSLAVA[1], write(tmp_path, "\n".join(rows) + "\n", "mine.txt"))
    spec = get_level(env_id)
    assert env_id.startswith("erpo/WallsLava-mine-")
    assert (spec.level, spec.base_id, spec.max_steps) == (-1, WALLSLAVA[0], WALLSLAVA_MAX_STEPS)
    model = tabular_model(env_id)
    assert gym.make(env_id).unwrapped.layout.rows[4] == "W.LLL.LW"
    assert value_iteration(model).optimal_return == pytest.approx(GAMMA ** 11)
    assert evaluate_policy(model, base_policy(env_id)) == 0.0


@pytest.mark.parametrize("env_id", LEVELS)
def test_gymnasium_check_env_passes(env_id):
    assert_gymnasium_check_env_passes(gym.make(env_id).unwrapped, skip_render_check=True)


def test_renders():
    env = gym.make(DISTRIBUTIONSHIFT[1], render_mode="ansi")
    assert_gymnasium_check_env_passes(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    env.step(RIGHT)
    assert env.render().splitlines()[:3] == ["WWWWWWWWW", "Wv.LLL.GW", "W..LLL..W"]
    env = gym.make(WALLSLAVA[3], render_mode="rgb_array")
    assert_gymnasium_check_env_passes(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    assert env.render().shape == (8 * 32, 8 * 32, 3)  # minigrid's picture, 32 pixels a cell


def test_torchrl_envs_run_the_levels():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    for env_id in (DISTRIBUTIONSHIFT[2], WALLSLAVA[1]):
        env = GymEnv(env_id, categorical_action_encoding=True)
        check_env_specs(env)
        # the batched tabular env of the same level has the same specs
        batched = make_tabular_env(env_id, num_envs=4, seed=0, categorical_encoding=True)
        check_env_specs(batched)
    # the optimal policy of level 1 drives every copy of the batched env to the goal in 12 steps
    policy = value_iteration(tabular_model(WALLSLAVA[1])).policy.argmax(-1)
    td = batched.reset()
    for t in range(12):
        td["action"] = policy[td["observation"]]
        td = batched.step(td)
        assert td["next", "done"].all() == (t == 11)
        td = td["next"]
    assert torch.equal(td["reward"], torch.ones(4, 1))
