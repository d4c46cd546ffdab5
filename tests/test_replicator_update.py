"""The update rule of Algorithm 1 against values computed by hand, for every option, and the
fast implementation against the reference one written beside the paper."""

import math

import pytest
import torch

from erpo_torchrl.objectives import episode_returns, replicator_update, replicator_update_reference

# A fixed batch over 3 states and 2 actions (state, action per step; one list per episode):
#   episode 0: (s0,a0) (s1,a1)          fitness 3
#   episode 1: (s0,a1) (s1,a1) (s1,a1)  fitness 1
#   episode 2: (s0,a0)                  fitness 2
#   episode 3: (s2,a0)                  fitness 0
# By hand: E[f(tau_s0)] = (3+1+2)/3 = 2; E[f(tau_s0,a0)] = 2.5; E[f(tau_s0,a1)] = 1;
#          E[f(tau_s1)] = 2; E[f(tau_s1,a1)] = 2; (s1,a0) unvisited; E[f(tau_s2)] = 0.
STATES = torch.tensor([0, 1, 0, 1, 1, 0, 2])
ACTIONS = torch.tensor([0, 1, 1, 1, 1, 0, 0])
EPISODES = torch.tensor([0, 0, 1, 1, 1, 2, 3])
FITNESS = torch.tensor([3.0, 1.0, 2.0, 0.0], dtype=torch.float64)
UNIFORM = torch.full((3, 2), 0.5, dtype=torch.float64)


def update(**kwargs):
    return replicator_update(UNIFORM, STATES, ACTIONS, EPISODES, FITNESS, **kwargs)


@pytest.mark.parametrize("implementation", [replicator_update, replicator_update_reference])
def test_both_implementations_give_the_hand_values(implementation):
    pi, n_pairs = implementation(UNIFORM, STATES, ACTIONS, EPISODES, FITNESS, alpha=2.0)
    expected = torch.tensor([[1.25 / 1.75, 0.5 / 1.75], [0.5 / 1.5, 1.0 / 1.5], [0.5, 0.5]])
    torch.testing.assert_close(pi, expected.double())
    assert n_pairs == 3


def _random_case(gen: torch.Generator) -> tuple[tuple, dict]:
    """A random table and batch: some steps of no finished episode, zero entries in the table,
    fitness with zeros and extreme magnitudes, every option."""
    def draw(high):
        return int(torch.randint(1, high + 1, (1,), generator=gen))

    n_states, n_actions, n_episodes, n_steps = draw(12), draw(6), draw(8), draw(60) - 1
    pi = torch.rand(n_states, n_actions, generator=gen, dtype=torch.float64)
    pi[torch.rand(n_states, n_actions, generator=gen) < 0.2] = 0.0
    pi[:, 0] += 1e-3  # every row keeps some mass
    pi = pi / pi.sum(-1, keepdim=True)
    states = torch.randint(0, n_states, (n_steps,), generator=gen)
    actions = torch.randint(0, n_actions, (n_steps,), generator=gen)
    episodes = torch.randint(0, n_episodes + 1, (n_steps,), generator=gen)  # n_episodes: none
    scale = 10.0 ** float(torch.randint(-30, 30, (1,), generator=gen))
    fitness = torch.rand(n_episodes, generator=gen, dtype=torch.float64) * scale
    fitness[torch.rand(n_episodes, generator=gen) < 0.3] = 0.0
    options = {
        "alpha": [0.5, 1.0, 2.0, 3.0][draw(4) - 1],
        "counting": ["unique", "occurrence"][draw(2) - 1],
        "alpha_scope": ["informative", "visited"][draw(2) - 1],
        "min_prob": [0.0, 1e-3, 0.9 / n_actions][draw(3) - 1],
    }
    return (pi, states, actions, episodes, fitness), options


def test_the_fast_update_equals_the_reference_on_random_batches():
    gen = torch.Generator().manual_seed(0)
    for case in range(2_000):
        args, options = _random_case(gen)
        fast, fast_pairs = replicator_update(*args, **options)
        plain, plain_pairs = replicator_update_reference(*args, **options)
        assert fast_pairs == plain_pairs, (case, options)
        # equal up to the rounding of sums taken in another order
        torch.testing.assert_close(fast, plain, rtol=1e-9, atol=1e-12, msg=f"case {case}: {options}")


def test_unique_counting_matches_hand_values():
    pi, n_pairs = update(alpha=2.0)
    # s0: [0.5*2*1.25, 0.5*2*0.5] = [1.25, 0.5]; s1: a1 -> 0.5*2*1 = 1, a0 stays 0.5
    expected = torch.tensor([[1.25 / 1.75, 0.5 / 1.75], [0.5 / 1.5, 1.0 / 1.5], [0.5, 0.5]])
    torch.testing.assert_close(pi, expected.double())
    assert n_pairs == 3  # (s0,a0), (s0,a1), (s1,a1); s2 carries no information


def test_occurrence_counting_raises_the_factor_to_the_number_of_occurrences():
    pi, _ = update(alpha=2.0, counting="occurrence")
    # (s0,a0) twice: 0.5*(2*1.25)^2 = 3.125; (s0,a1) once: 0.5*(2*0.5) = 0.5
    # (s1,a1) three times: 0.5*(2*1)^3 = 4; (s1,a0) stays 0.5
    expected = torch.tensor([[3.125 / 3.625, 0.5 / 3.625], [0.5 / 4.5, 4.0 / 4.5], [0.5, 0.5]])
    torch.testing.assert_close(pi, expected.double())


def test_visited_scope_applies_alpha_where_fitness_is_uninformative():
    pi, n_pairs = update(alpha=2.0, alpha_scope="visited")
    # s2: E[f(tau_s2)] = 0, the 0/0 ratio read as 1, so (s2,a0) is multiplied by alpha alone
    torch.testing.assert_close(pi[2], torch.tensor([2 / 3, 1 / 3], dtype=torch.float64))
    torch.testing.assert_close(pi[:2], update(alpha=2.0)[0][:2])
    assert n_pairs == 4


def test_alpha_one_is_the_plain_ratio():
    pi, _ = update(alpha=1.0)
    # s0: [0.5*1.25, 0.5*0.5] -> [0.625, 0.25]; s1: [0.5, 0.5*1] -> [0.5, 0.5]
    expected = torch.tensor([[0.625 / 0.875, 0.25 / 0.875], [0.5, 0.5], [0.5, 0.5]])
    torch.testing.assert_close(pi, expected.double())


def test_min_prob_keeps_support_of_an_action_whose_ratio_is_zero():
    pi0 = torch.full((1, 2), 0.5, dtype=torch.float64)
    args = (torch.tensor([0, 0]), torch.tensor([0, 1]), torch.tensor([0, 1]))
    fitness = torch.tensor([1.0, 0.0], dtype=torch.float64)
    without, _ = replicator_update(pi0, *args, fitness, alpha=1.0)
    torch.testing.assert_close(without, torch.tensor([[1.0, 0.0]], dtype=torch.float64))
    with_floor, _ = replicator_update(pi0, *args, fitness, alpha=1.0, min_prob=0.1)
    torch.testing.assert_close(with_floor, torch.tensor([[1 / 1.1, 0.1 / 1.1]], dtype=torch.float64))


@pytest.mark.parametrize("counting", ["unique", "occurrence"])
@pytest.mark.parametrize("scope", ["informative", "visited"])
def test_all_zero_fitness_never_produces_nan(counting, scope):
    zero = torch.zeros(4, dtype=torch.float64)
    pi, _ = replicator_update(
        UNIFORM, STATES, ACTIONS, EPISODES, zero, alpha=3.0, counting=counting, alpha_scope=scope
    )
    assert torch.isfinite(pi).all()
    torch.testing.assert_close(pi.sum(-1), torch.ones(3, dtype=torch.float64))
    if scope == "informative":
        torch.testing.assert_close(pi, UNIFORM)  # nothing to learn from


def test_rows_stay_distributions_under_extreme_occurrence_counts():
    n = 5_000  # (alpha * ratio) ** 5000 overflows a float64 unless normalised in log space
    states = torch.zeros(n + 1, dtype=torch.long)
    actions = torch.cat([torch.zeros(n, dtype=torch.long), torch.ones(1, dtype=torch.long)])
    episodes = torch.cat([torch.zeros(n, dtype=torch.long), torch.ones(1, dtype=torch.long)])
    fitness = torch.tensor([1.0, 0.5], dtype=torch.float64)
    pi, _ = replicator_update(
        torch.full((1, 2), 0.5, dtype=torch.float64), states, actions, episodes, fitness,
        alpha=3.0, counting="occurrence", min_prob=1e-3,
    )
    assert torch.isfinite(pi).all()
    assert math.isclose(pi.sum().item(), 1.0)
    assert pi[0, 0] > pi[0, 1] > 0


def test_a_row_with_no_mass_left_keeps_its_values():
    # pi_new(s0, a0) = 0 exactly (no floor) but a0 was taken (through pi_star) in the only
    # successful episode: every visited entry ends at 0, the row is left as it was.
    pi0 = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    pi, n_pairs = replicator_update(
        pi0, torch.tensor([0, 0]), torch.tensor([0, 1]), torch.tensor([0, 1]),
        torch.tensor([1.0, 0.0], dtype=torch.float64), alpha=2.0,
    )
    torch.testing.assert_close(pi, pi0)
    assert n_pairs == 0


def test_episode_returns_are_discounted_per_episode():
    episode = torch.tensor([0, 1, 0, 0, 1])  # interleaved steps, time order within each episode
    reward = torch.tensor([0.0, 2.0, 0.0, 1.0, 3.0])
    returns = episode_returns(episode, reward, 2, gamma=0.9)
    torch.testing.assert_close(returns, torch.tensor([0.81, 2.0 + 0.9 * 3.0], dtype=torch.float64))
