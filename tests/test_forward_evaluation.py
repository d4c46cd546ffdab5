"""The forward evaluation of large models (erpo_torchrl.tabular.policy_evaluation): the state
distribution carried from the start, against hand values and against the backups."""

import gymnasium as gym
import pytest
import torch

from erpo_torchrl.tabular import TabularModel, evaluate_policy, value_iteration
from erpo_torchrl.tabular import policy_evaluation as evaluation


def corridor(n: int, *, gamma: float, max_steps: int | None = None) -> TabularModel:
    """``n`` states in a row: action 0 moves one state on, action 1 stays; reaching the last
    state pays 1 and ends the episode."""
    states = torch.arange(n)
    ahead = torch.stack([(states + 1).clamp_max(n - 1), states], -1).unsqueeze(-1)
    rewards = torch.zeros(n, 2, 1)
    rewards[n - 2, 0] = 1.0
    ends = torch.zeros(n, 2, 1, dtype=torch.bool)
    ends[n - 2, 0] = True
    ends[n - 1] = True
    start = torch.zeros(n, dtype=torch.float64)
    start[0] = 1.0
    return TabularModel.from_successors(ahead, torch.ones(n, 2, 1, dtype=torch.float64), rewards,
                                        ends, start, gamma, max_steps)


def backups_only(model, policy, **kwargs):
    old = evaluation.FORWARD_MIN_STATES
    evaluation.FORWARD_MIN_STATES = model.n_states + 1
    try:
        return evaluate_policy(model, policy, **kwargs)
    finally:
        evaluation.FORWARD_MIN_STATES = old


def forward(model, policy, tol=1e-12):
    pi = policy.double() / policy.double().sum(-1, keepdim=True)
    r_pi = (pi * model.expected_rewards()).sum(-1)
    return evaluation._evaluate_forward(model, pi, r_pi, model.max_steps or 10**6, tol)


def test_a_lazy_walk_down_a_corridor_is_worth_its_hand_value():
    # each step moves on with probability p and stays otherwise: n - 1 geometric waits, the
    # reward paid at the last step, so the return is E[gamma^(T - 1)] with T their sum
    n, p, gamma = 10_000, 0.99, 0.9999
    model = corridor(n, gamma=gamma)
    policy = torch.tensor([[p, 1 - p]]).expand(n, 2).contiguous()
    by_hand = (p * gamma / (1 - (1 - p) * gamma)) ** (n - 1) / gamma
    assert forward(model, policy) == pytest.approx(by_hand, rel=1e-9, abs=0)
    assert evaluate_policy(model, policy) == pytest.approx(by_hand, rel=1e-9, abs=0)


def test_an_episode_cap_cuts_the_walk_where_the_backups_cut_it():
    n, gamma = 10_000, 0.9999
    model = corridor(n, gamma=gamma, max_steps=n + 50)  # a few late arrivals are cut off
    policy = torch.tensor([[0.995, 0.005]]).expand(n, 2).contiguous()
    assert forward(model, policy) == pytest.approx(backups_only(model, policy, tol=0.0),
                                                   rel=1e-10, abs=0)


def big_lake(n: int, *, slippery: bool = False) -> TabularModel:
    desc = ["S" + "F" * (n - 1)] + ["F" * n] * (n - 2) + ["F" * (n - 1) + "G"]
    desc[5] = "H" + desc[5][1:]
    env = gym.make("FrozenLake-v1", desc=desc, is_slippery=slippery)
    return TabularModel.from_toy_text(env, gamma=0.999, max_steps=4 * n)


def test_an_adapted_table_on_a_large_lake_is_evaluated_forward_as_the_full_backups_give():
    model = big_lake(150)  # 22,500 states
    table = value_iteration(model).policy * 0.996 + 0.001  # the best action, and a floor
    ahead = forward(model, table)
    assert ahead is not None
    assert evaluate_policy(model, table) == ahead
    assert ahead == pytest.approx(backups_only(model, table, tol=0.0), abs=1e-12)


@pytest.mark.parametrize("slippery", [False, True])
def test_a_policy_that_spreads_over_the_map_is_left_to_the_backups(slippery):
    model = big_lake(100, slippery=slippery)
    uniform = torch.ones(model.n_states, model.n_actions)
    assert forward(model, uniform) is None
    assert evaluate_policy(model, uniform) == backups_only(model, uniform)


def test_mass_dropped_beyond_the_tolerance_hands_over_to_the_backups():
    model = big_lake(100)
    table = value_iteration(model).policy * 0.996 + 0.001
    assert forward(model, table, tol=1e-12) is not None
    assert forward(model, table, tol=0.0) is None  # some mass is always dropped here
    assert evaluate_policy(model, table, tol=0.0) == backups_only(model, table, tol=0.0)


def test_small_models_keep_the_backups():
    model = big_lake(60)  # 3,600 states: under FORWARD_MIN_STATES
    assert model.n_states < evaluation.FORWARD_MIN_STATES
    table = value_iteration(model).policy * 0.996 + 0.001
    assert evaluate_policy(model, table) == backups_only(model, table)
