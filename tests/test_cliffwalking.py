"""The CliffWalking family: registration, layouts, model/env agreement, levels that cut the base path."""

import gymnasium as gym
import pytest

import erpo_torchrl  # noqa: F401  (registers the environments)
from erpo_torchrl.envs import LayoutError, base_policy, get_level, level_ids, tabular_model
from erpo_torchrl.envs.cliffwalking import (
    CLIFF_REWARD,
    CLIFFWALKING_MAX_STEPS,
    CliffWalkingGrid,
    make_cliffwalking,
    read_cliffwalking_layout,
)
from erpo_torchrl.tabular import evaluate_policy, value_iteration

from helpers import (
    assert_gymnasium_check_env_passes,
    assert_model_matches_env,
    assert_torchrl_check_env_specs_passes,
    write_layout,
)

LEVEL_IDS = [f"erpo/CliffWalking-L{k}-v0" for k in range(4)]


def test_every_level_is_registered_with_its_cap():
    assert set(LEVEL_IDS) <= set(level_ids())
    assert 5_000 <= CLIFFWALKING_MAX_STEPS <= 10_000
    for env_id in LEVEL_IDS:
        spec = get_level(env_id)
        env = gym.make(env_id)
        assert env.spec.max_episode_steps == spec.max_steps == CLIFFWALKING_MAX_STEPS
        assert spec.gamma == 0.99 and spec.family == "CliffWalking"
        assert spec.base_id == "erpo/CliffWalking-L0-v0"
        assert env.unwrapped.shape == (6, 12)  # larger than gymnasium's 4x12
        assert env.observation_space.n == 72 and env.action_space.n == 4


def test_base_level_is_the_standard_cliff_walk():
    env = gym.make(LEVEL_IDS[0]).unwrapped
    assert env.layout[-1] == "S" + "C" * 10 + "G"
    assert all(set(row) == {"."} for row in env.layout[:-1])
    model = tabular_model(LEVEL_IDS[0])
    vi = value_iteration(model)
    # 13 steps of -1: up, 11 right along the cliff edge, down into the goal
    assert vi.optimal_return == pytest.approx(-sum(0.99**t for t in range(13)), rel=1e-12)
    assert evaluate_policy(model, base_policy(LEVEL_IDS[0])) == pytest.approx(
        vi.optimal_return, rel=1e-12)


@pytest.mark.parametrize("env_id", LEVEL_IDS[1:])
def test_each_level_cuts_the_base_policy_below_the_optimum(env_id):
    model = tabular_model(env_id)
    optimal = value_iteration(model).optimal_return
    base = evaluate_policy(model, base_policy(env_id))
    # V* is a safe walk of 15..21 steps (about -14..-19); the base policy falls into the cliff
    # again and again, which costs on the order of -100 / (1 - gamma)
    assert optimal > -25
    assert base < optimal - 1_000


def test_levels_add_cliff_cells():
    cliffs = [sum(row.count("C") for row in gym.make(i).unwrapped.layout) for i in LEVEL_IDS]
    assert cliffs == sorted(cliffs) and len(set(cliffs)) == 4
    # every level keeps the cliff of the ones before it
    for lower, higher in zip(LEVEL_IDS, LEVEL_IDS[1:]):
        low, high = gym.make(lower).unwrapped.desc, gym.make(higher).unwrapped.desc
        assert ((low == b"C") <= (high == b"C")).all()
    # level 3 leaves only a strip one cell wide: the left edge, the top row and the right edge
    walkable = sum(row.count(".") for row in gym.make(LEVEL_IDS[3]).unwrapped.layout)
    assert walkable == 12 + 2 * 4


@pytest.mark.parametrize("env_id", LEVEL_IDS)
def test_model_matches_the_env_step_by_step(env_id):
    assert_model_matches_env(env_id)


def test_the_cliff_sends_the_agent_back_to_the_start_without_ending():
    env = gym.make(LEVEL_IDS[0])
    start, _ = env.reset(seed=0)
    assert start == 5 * 12 + 0
    s, reward, terminated, truncated, _ = env.step(1)  # right, off the start into the cliff
    assert (s, reward, terminated, truncated) == (start, CLIFF_REWARD, False, False)
    s, reward, terminated, _, _ = env.step(3)  # left into the west edge: stay put, -1
    assert (s, reward, terminated) == (start, -1.0, False)
    for action in [0] + [1] * 11:
        s, reward, terminated, _, _ = env.step(action)
        assert reward == -1.0 and not terminated
    s, reward, terminated, _, _ = env.step(2)
    assert (s, reward, terminated) == (5 * 12 + 11, -1.0, True)


def test_the_episode_is_cut_at_the_cap():
    env = gym.make(LEVEL_IDS[0])
    env.reset(seed=0)
    for t in range(1, CLIFFWALKING_MAX_STEPS + 1):
        _, _, terminated, truncated, _ = env.step(1)  # the cliff forever
        assert not terminated and truncated == (t == CLIFFWALKING_MAX_STEPS)


def test_env_checkers_pass():
    from torchrl.envs import GymEnv

    assert_gymnasium_check_env_passes(gym.make(LEVEL_IDS[1]).unwrapped)
    assert_gymnasium_check_env_passes(gym.make(LEVEL_IDS[1], render_mode="ansi").unwrapped,
                                      skip_render_check=False)
    assert_torchrl_check_env_specs_passes(GymEnv(LEVEL_IDS[1]))


def test_ansi_render_marks_the_agent():
    env = gym.make(LEVEL_IDS[3], render_mode="ansi")
    env.reset(seed=0)
    assert env.render().splitlines()[-1] == "x" + "C" * 10 + "G"


@pytest.mark.parametrize(
    "text, message",
    [
        ("...\n.X.\nSCG\n", r"layout.txt:2:2: unknown character 'X'"),
        ("# comment\n...\n..\nSCG\n", r"layout.txt:3:3: the layout is not rectangular"),
        ("...\n...\n.CG\n", r"exactly one start 'S' \(none found\)"),
        ("# c\nS.S\n...\n.CG\n",
         r"exactly one start 'S' \(line 2 column 1, line 2 column 3\)"),
        ("...\n...\nSCC\n", r"at least one goal 'G'"),
        ("# c\n\nS..\nCCC\n..G\n",
         r"no goal 'G' can be reached from the start at line 3 column 1 without crossing"),
        ("# only a comment\n\n", r"no rows"),
    ],
)
def test_malformed_layouts_are_refused_with_line_and_column(tmp_path, text, message):
    with pytest.raises(LayoutError, match=message):
        read_cliffwalking_layout(write_layout(tmp_path, text))


def test_a_user_layout_builds_an_env(tmp_path):
    env = make_cliffwalking(layout=write_layout(tmp_path, "....\nSCCG\n"))
    assert isinstance(env, CliffWalkingGrid) and env.observation_space.n == 8
    with pytest.raises(ValueError, match="exactly one of level"):
        make_cliffwalking(level=1, layout="x.txt")
    with pytest.raises(ValueError, match=r"level must be one of 0..3, got 7"):
        make_cliffwalking(level=7)
