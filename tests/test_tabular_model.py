"""Tabular model tools: construction from toy-text P, value iteration, exact policy evaluation."""

import gymnasium as gym
import pytest
import torch

from erpo_torchrl.tabular import TabularModel, evaluate_policy, greedy_policy, value_iteration


def chain(gamma=0.9, max_steps=None):
    """States 0 -> 1 -> 2(goal). Action 0 moves right (reward 1 on reaching 2, which ends the
    episode), action 1 stays put with reward 0.1."""
    P = torch.zeros(3, 2, 3, dtype=torch.float64)
    R = torch.zeros_like(P)
    T = torch.zeros_like(P, dtype=torch.bool)
    P[0, 0, 1] = P[1, 0, 2] = P[2, 0, 2] = 1.0
    P[0, 1, 0] = P[1, 1, 1] = P[2, 1, 2] = 1.0
    R[1, 0, 2] = 1.0
    R[0, 1, 0] = R[1, 1, 1] = 0.1
    T[1, 0, 2] = T[2, :, 2] = True
    return TabularModel.from_dense(P, R, T, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), gamma, max_steps)


def test_value_iteration_on_a_chain_matches_hand_values():
    vi = value_iteration(chain(gamma=0.9))
    # V(1) = max(1, 0.1 / (1 - 0.9)) = 1; V(0) = max(0.9 * V(1), 0.1 / (1 - 0.9)) = 1
    torch.testing.assert_close(vi.values, torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64))
    assert vi.optimal_return == pytest.approx(1.0)
    vi = value_iteration(chain(gamma=0.5))
    # gamma 0.5: staying pays 0.2 forever; V(1) = 1, V(0) = max(0.5, 0.1 + 0.5 V(0)) = 0.5
    torch.testing.assert_close(vi.values, torch.tensor([0.5, 1.0, 0.0], dtype=torch.float64))
    assert vi.policy[0].tolist() == [1.0, 0.0]


def test_policy_evaluation_matches_hand_values_and_respects_the_cap():
    model = chain(gamma=0.5)
    stay = torch.tensor([[0.0, 1.0]] * 3, dtype=torch.float64)
    assert evaluate_policy(model, stay) == pytest.approx(0.1 / (1 - 0.5))
    half = torch.full((3, 2), 0.5, dtype=torch.float64)
    # V1 = 0.5*1 + 0.5*(0.1 + 0.5 V1) -> V1 = 0.55/0.75; V0 = 0.5*(0.5 V1) + 0.5*(0.1 + 0.5 V0)
    v1 = 0.55 / 0.75
    v0 = (0.25 * v1 + 0.05) / 0.75
    assert evaluate_policy(model, half) == pytest.approx(v0)
    capped = chain(gamma=0.5, max_steps=2)
    assert evaluate_policy(capped, stay) == pytest.approx(0.1 + 0.5 * 0.1)  # two steps only


@pytest.mark.parametrize("n_states", [6, 200])  # backups in blocks of 8, and one at a time
def test_policy_evaluation_equals_the_sum_of_its_horizon_steps(n_states):
    g = torch.Generator().manual_seed(n_states)
    P = torch.rand(n_states, 3, n_states, generator=g, dtype=torch.float64) ** 4
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(n_states, 3, n_states, generator=g, dtype=torch.float64)
    T = torch.rand(n_states, 3, n_states, generator=g) < 0.05
    start = torch.softmax(torch.randn(n_states, generator=g, dtype=torch.float64), 0)
    pi = torch.rand(n_states, 3, generator=g, dtype=torch.float64)
    pi = pi / pi.sum(-1, keepdim=True)
    for horizon in [*range(1, 20), 64, 101]:
        model = TabularModel.from_dense(P, R, T, start, 0.97, horizon)
        # sum over t < horizon of the expected reward at step t, from the start distribution
        reward = (pi.unsqueeze(-1) * P * R).sum((1, 2))
        moves = torch.einsum("sa,sat->st", pi, P * ~T)
        expected, d = 0.0, start.clone()
        for t in range(horizon):
            expected += 0.97**t * float(d @ reward)
            d = d @ moves
        assert evaluate_policy(model, pi, tol=0.0) == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_deterministic_frozenlake_optimum_is_gamma_to_the_path_length():
    model = TabularModel.from_toy_text(gym.make("FrozenLake-v1", is_slippery=False), gamma=0.99)
    assert model.max_steps == 100 and model.n_states == 16
    vi = value_iteration(model)
    assert vi.optimal_return == pytest.approx(0.99**5)  # 6 steps, reward on the 6th
    assert evaluate_policy(model, vi.policy) == pytest.approx(vi.optimal_return)


def test_slippery_frozenlake_value_depends_on_the_cap():
    env = gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True)
    m100 = TabularModel.from_toy_text(env, gamma=1.0, max_steps=100)
    m200 = TabularModel.from_toy_text(env, gamma=1.0, max_steps=200)
    # success probabilities of the best policy within the cap (known figures for 8x8)
    assert value_iteration(m100).optimal_return == pytest.approx(0.641, abs=0.005)
    assert value_iteration(m200).optimal_return == pytest.approx(0.913, abs=0.005)


def test_model_from_p_agrees_with_the_env_it_came_from():
    env = gym.make("FrozenLake-v1", is_slippery=True)
    model = TabularModel.from_toy_text(env, gamma=0.99)
    base = env.unwrapped
    for s, by_action in base.P.items():
        for a, outcomes in by_action.items():
            for prob, s_next, reward, done in outcomes:
                assert model.transitions[s, a, s_next] >= prob - 1e-12
                assert model.rewards[s, a, s_next] == reward
                assert bool(model.terminated[s, a, s_next]) == done
    torch.testing.assert_close(model.transitions.sum(-1), torch.ones(16, 4, dtype=torch.float64))


def test_greedy_policy_is_one_hot_argmax():
    table = torch.tensor([[0.2, 0.5, 0.3], [0.4, 0.4, 0.2]])
    assert greedy_policy(table).tolist() == [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]


def test_invalid_models_are_refused():
    good = chain()
    with pytest.raises(ValueError, match="sum to 1"):
        TabularModel.from_dense(good.transitions * 2, good.rewards, good.terminated, good.start, 0.9)
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\], got 1.5"):
        TabularModel.from_dense(good.transitions, good.rewards, good.terminated, good.start, 1.5)
    with pytest.raises(ValueError, match="gamma = 1 needs a finite max_steps"):
        TabularModel.from_dense(good.transitions, good.rewards, good.terminated, good.start, 1.0)
    with pytest.raises(ValueError, match=r"policy must have shape \[3, 2\]"):
        evaluate_policy(good, torch.ones(2, 2))
    with pytest.raises(TypeError, match="not a toy-text env"):
        TabularModel.from_toy_text(gym.make("CartPole-v1"), gamma=0.99)
