"""The sparse tabular model: successor lists that give the numbers the dense tensors gave, scale
with S * A * K, and are refused by memory, not by a count of states."""

import gymnasium as gym
import pytest
import torch

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.envs import level_ids, tabular_model
from erpo_torchrl.memory_budget import ModelTooLarge, check_model_size, model_memory_budget
from erpo_torchrl.tabular import TabularModel, evaluate_policy, value_iteration
from erpo_torchrl.tabular import policy_evaluation as evaluation_module
from erpo_torchrl.tabular import model as model_module


def _dense_tables(env):
    """The dense [S, A, S] tables of a toy-text env's P, written entry by entry."""
    base = env.unwrapped
    S, A = base.observation_space.n, base.action_space.n
    P = torch.zeros(S, A, S, dtype=torch.float64)
    R, T = torch.zeros_like(P), torch.zeros_like(P, dtype=torch.bool)
    for s, by_action in base.P.items():
        for a, outcomes in by_action.items():
            for prob, s_next, reward, done in outcomes:
                if prob:
                    P[s, a, s_next] += prob
                    R[s, a, s_next], T[s, a, s_next] = reward, done
    return P, R, T


@pytest.mark.parametrize("make", [
    lambda: gym.make("FrozenLake8x8-v1", is_slippery=True),
    lambda: gym.make("CliffWalking-v1", is_slippery=True),
    lambda: gym.make("Taxi-v4"),
])
def test_a_toy_text_model_is_its_dense_tables_successor_by_successor(make):
    env = make()
    model = TabularModel.from_toy_text(env, gamma=0.99)
    P, R, T = _dense_tables(env)
    dense = TabularModel.from_dense(P, R, T, model.start, 0.99, model.max_steps)
    for name in ("next_states", "next_probs", "next_rewards", "next_terminated"):
        assert torch.equal(getattr(model, name), getattr(dense, name)), name
    assert torch.equal(model.transitions, P) and torch.equal(model.terminated, T)
    assert torch.equal(model.rewards, torch.where(P > 0, R, 0.0))


def _on_both_paths(monkeypatch, compute):
    """``compute()`` with the dense backups, then with the successor lists."""
    results = []
    for limit in (10**9, 0):
        monkeypatch.setattr(model_module, "DENSE_BACKUP_MAX_STATES", limit)
        results.append(compute())
    return results


@pytest.mark.parametrize("env_id", level_ids())
def test_every_shipped_level_gives_the_same_optimum_and_returns_dense_and_sparse(
        env_id, monkeypatch):
    def compute():
        model = tabular_model(env_id)
        model.__dict__.pop("_derived_cache", None)  # the cached backups of the other path
        vi = value_iteration(model)
        uniform = torch.full((model.n_states, model.n_actions), 1.0 / model.n_actions)
        return vi, evaluate_policy(model, vi.policy), evaluate_policy(model, uniform)
    (dense, dense_opt, dense_uniform), (sparse, sparse_opt, sparse_uniform) = _on_both_paths(
        monkeypatch, compute)
    torch.testing.assert_close(sparse.values, dense.values, rtol=0, atol=1e-12)
    torch.testing.assert_close(sparse.q_values, dense.q_values, rtol=0, atol=1e-12)
    assert sparse.iterations == dense.iterations
    # where actions tie, rounding may pick another optimal one: it is worth the same
    assert sparse_opt == pytest.approx(dense_opt, abs=1e-12)
    assert sparse_uniform == pytest.approx(dense_uniform, abs=1e-9)
    if bool((tabular_model(env_id).next_probs.amax(-1) == 1).all()):  # one successor a pair
        # a sum of one term: the same to the bit (evaluate_policy's dense path backs up 8 steps
        # at a time on small models, so its returns differ in the last bits)
        assert torch.equal(sparse.q_values, dense.q_values)
        assert torch.equal(sparse.policy, dense.policy)


def _corridor(n: int, gamma: float = 0.9) -> TabularModel:
    """``n`` states in a row; action 1 moves right (the last state's move ends the episode with
    reward 1), action 0 stays (reward 0); moves right slip back one state with probability
    0.25 (state 0 slips onto itself). Episodes start 10 states before the end."""
    s = torch.arange(n)
    right = torch.stack([torch.clamp(s + 1, max=n - 1), torch.clamp(s - 1, min=0)], -1)
    stay = torch.stack([s, s], -1)
    next_states = torch.stack([stay, right], 1)  # [n, 2, 2]
    probs = torch.tensor([[1.0, 0.0], [0.75, 0.25]], dtype=torch.float64).expand(n, 2, 2)
    ends = torch.zeros(n, 2, 2, dtype=torch.bool)
    ends[n - 1, 1, 0] = True
    rewards = ends.double()
    start = torch.zeros(n, dtype=torch.float64)
    start[max(n - 10, 0)] = 1.0
    return TabularModel.from_successors(next_states, probs.clone(), rewards, ends, start, gamma)


def test_value_iteration_and_evaluation_on_successor_lists_match_hand_values():
    n = 5_000  # past the dense backups and the dense tie order
    model = _corridor(n)
    assert model.n_successors == 2 and not model._dense_backups()
    vi = value_iteration(model)
    # the last state: V = 0.75 * 1 + 0.25 * 0.9 V(n - 2); a state far from both ends solves
    # V = 0.9 (0.75 V(s + 1) + 0.25 V(s - 1)) with V(s) = x^(n - 1 - s) V(n - 1), where
    # 0.225 x^2 - x + 0.675 = 0
    x = (1 - (1 - 4 * 0.225 * 0.675) ** 0.5) / (2 * 0.225)
    far = vi.values[n - 21] / vi.values[n - 20]  # converged to 1e-12 there
    assert float(far) == pytest.approx(x, rel=1e-9)
    # moving right wherever a value is left to gain (far away every value underflows to 0)
    assert torch.equal(vi.policy[-100:].argmax(-1), torch.ones(100, dtype=torch.int64))
    assert vi.optimal_return == pytest.approx(float(vi.values[n - 1]) * x**9, rel=1e-9)
    assert evaluate_policy(model, vi.policy) == pytest.approx(vi.optimal_return, rel=1e-9)
    stay = torch.zeros(n, 2)
    stay[:, 0] = 1
    assert evaluate_policy(model, stay) == 0.0


def test_ties_of_a_large_model_are_ordered_by_next_state():
    n = 3_000
    next_states = torch.tensor([5, 3]).expand(n, 1, 2).clone()
    probs = torch.full((n, 1, 2), 0.5, dtype=torch.float64)
    model = TabularModel.from_successors(next_states, probs, torch.zeros(n, 1, 2),
                                         torch.zeros(n, 1, 2, dtype=torch.bool),
                                         torch.full((n,), 1.0 / n, dtype=torch.float64), 0.9)
    assert model.next_states[0, 0].tolist() == [3, 5]
    assert model.most_likely_successor(0, 0) == 0  # the lowest next state of the likeliest


def test_dense_views_of_a_large_model_are_refused_naming_the_successor_lists():
    model = _corridor(5_000)
    with pytest.raises(ValueError, match="the dense view transitions of a model of 5000 states "
                                         "would have 50000000 entries .*read the successor lists"):
        model.transitions


def test_bad_successor_lists_are_refused_naming_what_is_wrong():
    good = _corridor(4)
    fields = dict(next_states=good.next_states, next_probs=good.next_probs,
                  next_rewards=good.next_rewards, next_terminated=good.next_terminated,
                  start=good.start, gamma=0.9)
    P = torch.full((4, 2, 4), 0.25, dtype=torch.float64)
    with pytest.raises(ValueError, match="next_states must be int64, got torch.float64 .dense "
                                         r"\[S, A, S\] .*TabularModel.from_dense"):
        TabularModel(P, P, P > 0, good.start, 0.9, 100)  # the dense tensors of before
    for change, message in [
        ({"next_states": good.next_states + 4}, r"every next state must be in 0..3, got 4..7"),
        ({"next_states": good.next_states.int()}, "next_states must be int64"),
        ({"next_probs": good.next_probs * 2}, "must sum to 1"),
        ({"next_probs": -good.next_probs}, "every probability must be at least 0"),
        ({"next_rewards": good.next_rewards[:, :, :1]}, r"next_rewards must have the shape of "
                                                        r"next_states \(4, 2, 2\)"),
    ]:
        with pytest.raises(ValueError, match=message):
            TabularModel(**{**fields, **change})


def test_the_memory_budget_is_read_from_its_variable_and_refuses_with_the_sizes(monkeypatch):
    assert model_memory_budget() == 4 * 2**30
    monkeypatch.setenv("ERPO_MODEL_MEMORY_GIB", "0.001")
    assert model_memory_budget() == pytest.approx(2**20 * 1.024)
    check_model_size(1_000, 4, 3, what="a small lake")  # 0.5 MB
    with pytest.raises(ModelTooLarge, match=r"the exact model of a lake would take about 0.00466 "
                                            r"GiB \(10000 states x 4 actions x 3 successors\), "
                                            r"over the budget of 0.001 GiB; set "
                                            r"ERPO_MODEL_MEMORY_GIB to raise it"):
        check_model_size(10_000, 4, 3, what="a lake")
    with pytest.raises(ModelTooLarge, match="FrozenLakeEnv would take"):
        TabularModel.from_toy_text(gym.make("FrozenLake-v1", desc=["S" + "F" * 99] * 99
                                            + ["F" * 99 + "G"]), gamma=0.99)
    for bad in ("0", "-1", "lots", "nan", "inf"):
        monkeypatch.setenv("ERPO_MODEL_MEMORY_GIB", bad)
        with pytest.raises(ValueError, match=f"ERPO_MODEL_MEMORY_GIB must be a positive number "
                                             f"of GiB, got '{bad}'"):
            model_memory_budget()


def test_a_deterministic_policy_on_a_large_map_is_evaluated_on_the_states_it_reaches(
        monkeypatch):
    n = 60  # 3,600 states: past the dense backups
    desc = ["S" + "F" * (n - 1)] + ["F" * n] * (n - 2) + ["F" * (n - 1) + "G"]
    model = TabularModel.from_toy_text(gym.make("FrozenLake-v1", desc=desc, is_slippery=False),
                                       gamma=0.99, max_steps=500)
    vi = value_iteration(model)
    on_its_path = evaluate_policy(model, vi.policy)
    assert on_its_path == vi.optimal_return == pytest.approx(0.99 ** (2 * n - 3), rel=1e-12)
    reached = []
    monkeypatch.setattr(evaluation_module, "_reachable",
                        lambda *args, **kwargs: reached.append(True))  # every state, as before
    assert evaluate_policy(model, vi.policy) == pytest.approx(on_its_path, abs=1e-15)
    assert reached == [True]
