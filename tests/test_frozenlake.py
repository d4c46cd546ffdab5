"""The FrozenLake family: registration, layouts, model/env agreement, levels that cut the base path."""

import collections

import gymnasium as gym
import pytest
from scipy import stats

import erpo_torchrl  # noqa: F401  (registers the environments)
from erpo_torchrl.envs import LayoutError, base_policy, get_level, level_ids, tabular_model
from erpo_torchrl.envs.frozenlake import make_frozenlake, read_frozenlake_layout
from erpo_torchrl.tabular import evaluate_policy, value_iteration

from helpers import assert_model_matches_env, write_layout

DETERMINISTIC = [f"erpo/FrozenLake-L{k}-v0" for k in range(4)]
SLIPPERY = [f"erpo/FrozenLakeSlippery-L{k}-v0" for k in range(4)]


def test_every_level_is_registered_with_its_cap():
    assert set(DETERMINISTIC + SLIPPERY) <= set(level_ids())
    for env_id in DETERMINISTIC + SLIPPERY:
        env = gym.make(env_id)
        assert env.spec.max_episode_steps == get_level(env_id).max_steps == 200
        assert env.observation_space.n == 100 and env.action_space.n == 4
        assert len(env.unwrapped.desc) == 10  # larger than 8x8


@pytest.mark.parametrize("env_id", DETERMINISTIC[1:] + SLIPPERY[1:])
def test_each_level_cuts_the_base_policy_below_the_optimum(env_id):
    model = tabular_model(env_id)
    optimal = value_iteration(model).optimal_return
    base = evaluate_policy(model, base_policy(env_id))
    assert base < 0.5 * optimal


def test_base_policy_is_optimal_on_the_base_level():
    model = tabular_model("erpo/FrozenLake-L0-v0")
    assert evaluate_policy(model, base_policy("erpo/FrozenLake-L0-v0")) == pytest.approx(
        value_iteration(model).optimal_return, rel=1e-12)
    # under the 200-step cap the slippery optimum is non-stationary; the (stationary) base policy
    # comes within a hair of it
    model = tabular_model("erpo/FrozenLakeSlippery-L0-v0")
    assert evaluate_policy(model, base_policy("erpo/FrozenLakeSlippery-L0-v0")) == pytest.approx(
        value_iteration(model).optimal_return, rel=1e-4)


def test_levels_add_holes():
    holes = [sum(row.count(b"H") for row in gym.make(i).unwrapped.desc.tolist()) for i in DETERMINISTIC]
    assert holes == sorted(holes) and len(set(holes)) == 4


@pytest.mark.parametrize("env_id", DETERMINISTIC)
def test_model_matches_the_env_step_by_step(env_id):
    assert_model_matches_env(env_id)


def test_slippery_model_matches_sampled_frequencies():
    env_id = SLIPPERY[2]
    model = tabular_model(env_id)
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    for s, a in ((11, 1), (34, 2), (56, 3)):  # frozen cells away from the edges
        counts = collections.Counter()
        for _ in range(3000):
            env.s = s
            counts[env.step(a)[0]] += 1
        support = model.transitions[s, a].nonzero().squeeze(-1).tolist()
        assert set(counts) <= set(support)
        assert len(support) == 3  # the intended direction and the two slips
        observed = [counts[t] for t in support]
        expected = [3000 * model.transitions[s, a, t].item() for t in support]
        assert stats.chisquare(observed, expected).pvalue > 1e-3


@pytest.mark.parametrize(
    "text, message",
    [
        ("SFF\nFXF\nFFG\n", r"layout.txt:2:2: unknown character 'X'"),
        ("# comment\nSFF\nFF\nFFG\n", r"layout.txt:3:3: the layout is not rectangular"),
        ("FFF\nFFF\nFFG\n", r"exactly one start 'S' \(none found\)"),
        ("#\nSFS\nFFF\nFFG\n", r"exactly one start 'S' \(line 2 column 1, line 2 column 3\)"),
        ("SFF\nFFF\nFFF\n", r"at least one goal 'G'"),
        ("SFF\nHHH\nFFG\n", r"no goal 'G' can be reached from the start at line 1 column 1 without crossing a hole 'H'"),
        ("# only a comment\n\n", r"no rows"),
    ],
)
def test_malformed_layouts_are_refused_with_line_and_column(tmp_path, text, message):
    with pytest.raises(LayoutError, match=message):
        read_frozenlake_layout(write_layout(tmp_path, text))


def test_a_user_layout_builds_an_env(tmp_path):
    env = make_frozenlake(layout=write_layout(tmp_path, "SFH\nFFF\nHFG\n"))
    assert env.observation_space.n == 9
    with pytest.raises(ValueError, match="exactly one of level"):
        make_frozenlake(level=1, layout="x.txt")
    with pytest.raises(ValueError, match=r"level must be one of 0..3, got 7"):
        make_frozenlake(level=7)


def test_unknown_ids_are_named():
    with pytest.raises(KeyError, match="unknown environment id 'erpo/Nope-v0'"):
        get_level("erpo/Nope-v0")
