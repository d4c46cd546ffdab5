"""ERPOLoss with the paper's episode credit: episode assembly across batches, fitness transforms,
schedule, stopping, validation. (The default, value credit on the transition model, is tested in
test_model_credit.py.)"""

from functools import partial

import pytest
import torch
from tensordict import TensorDict

from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.objectives import replicator_update

from helpers import batch


# the paper's rule: whole-episode returns as the fitness (credit="episode")
# the paper's credit, updating on every finished episode and stepping w by 0.05
EpisodeCreditLoss = partial(ERPOLoss, credit="episode", episodes_per_batch=1, nu=0.05)


def make_policy(n_states=3, n_actions=2, **kwargs):
    return TabularPolicy(
        n_states, n_actions, observation_encoding="categorical", action_encoding="categorical",
        **kwargs,
    )


def test_loss_has_no_trainable_parameters_and_returns_metrics_only():
    loss = EpisodeCreditLoss(make_policy())
    assert list(loss.parameters()) == []
    out = loss(batch([0, 1], [0, 1], [0.0, 1.0], [False, True], traj_ids=[0, 0]))
    assert not any(key.startswith("loss") for key in out.keys())
    for key in ("fitness_mean", "fitness_min", "fitness_max", "episodes", "pairs_updated", "w",
                "entropy", "change"):
        assert key in out.keys()
    assert not out["fitness_mean"].requires_grad


def test_cut_episode_is_carried_over_and_counted_once():
    policy = make_policy()
    loss = EpisodeCreditLoss(policy, alpha=1.0, fitness_transform="none", min_prob=0.0, gamma=0.5)
    # batch 1: episode 7 ends (state 0, action 0, reward 0), episode 8 is cut after one step
    first = loss(batch([0, 1], [0, 1], [0.0, 0.0], [True, False], traj_ids=[7, 8]))
    assert int(first["episodes"]) == 1
    assert loss.pending_steps == 1
    # batch 2: episode 8 ends with reward 1 at its second step -> return 0.5 * 1
    second = loss(batch([2, 0], [1, 0], [1.0, 0.0], [True, False], traj_ids=[8, 9]))
    assert int(second["episodes"]) == 1  # only episode 8: episode 7 was used already
    assert float(second["fitness_max"]) == pytest.approx(0.5)  # both halves, discounted once
    assert loss.pending_steps == 1  # episode 9 waits
    # the update saw the whole of episode 8: states 1 and 2 got ratio 1 (their only episode)
    assert int(second["pairs_updated"]) == 2


def test_carried_over_steps_survive_a_checkpoint_of_either_layout():
    first = EpisodeCreditLoss(make_policy())
    first(batch([0, 1], [0, 1], [0.0, 0.0], [True, False], traj_ids=[7, 8]))
    state = first.state_dict()
    # the layout before the credits were modules kept the carried-over steps on the loss
    older = {("_extra_state" if k == "credit._extra_state" else k): v for k, v in state.items()}
    for saved in (state, older):
        second = EpisodeCreditLoss(make_policy())
        second.load_state_dict(saved)
        assert second.pending_steps == 1
        out = second(batch([2, 0], [1, 0], [1.0, 0.0], [True, False], traj_ids=[8, 9]))
        # episode 8 whole: its reward 1 at its second step, discounted once
        assert int(out["episodes"]) == 1 and float(out["fitness_max"]) == pytest.approx(0.99)


def test_batch_in_n_by_t_layout_equals_its_flat_version():
    states = torch.tensor([[0, 1, 2], [0, 0, 1]])
    actions = torch.tensor([[1, 1, 0], [0, 1, 1]])
    rewards = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.5]])
    dones = torch.tensor([[False, False, True], [False, True, True]])
    traj = torch.tensor([[0, 0, 0], [1, 1, 2]])
    td = TensorDict({
        "observation": states, "action": actions, ("collector", "traj_ids"): traj,
        "next": {"reward": rewards.unsqueeze(-1), "done": dones.unsqueeze(-1),
                 "terminated": dones.unsqueeze(-1), "truncated": torch.zeros_like(dones).unsqueeze(-1)},
    }, [2, 3])
    a, b = make_policy(), make_policy()
    EpisodeCreditLoss(a, alpha=2.0)(td)
    EpisodeCreditLoss(b, alpha=2.0)(td.reshape(-1))
    torch.testing.assert_close(a.pi_new, b.pi_new)
    assert not torch.equal(a.pi_new, make_policy().pi_new)


def test_without_trajectory_ids_rows_continue_across_batches():
    td1 = TensorDict({
        "observation": torch.tensor([[0, 1], [1, 2]]), "action": torch.tensor([[0, 0], [1, 1]]),
        "next": {"reward": torch.tensor([[[0.0], [0.0]], [[0.0], [1.0]]]),
                 "done": torch.tensor([[[False], [False]], [[False], [True]]])},
    }, [2, 2])
    td2 = TensorDict({
        "observation": torch.tensor([[2], [0]]), "action": torch.tensor([[1], [0]]),
        "next": {"reward": torch.tensor([[[1.0]], [[0.0]]]),
                 "done": torch.tensor([[[True]], [[False]]])},
    }, [2, 1])
    loss = EpisodeCreditLoss(make_policy(), fitness_transform="none", gamma=1.0)
    assert int(loss(td1)["episodes"]) == 1  # row 1 ended; row 0 continues
    out = loss(td2)
    assert int(out["episodes"]) == 1 and float(out["fitness_max"]) == 1.0
    assert loss.pending_steps == 1


def test_update_waits_for_episodes_per_batch():
    loss = EpisodeCreditLoss(make_policy(), episodes_per_batch=2)
    out = loss(batch([0], [0], [1.0], [True], traj_ids=[0]))
    assert int(out["episodes"]) == 0 and not bool(out["updated"])
    assert loss.pending_steps == 1 and float(loss.actor_network.w) == 0.0
    out = loss(batch([1], [1], [0.0], [True], traj_ids=[1]))
    assert int(out["episodes"]) == 2 and bool(out["updated"]) and loss.pending_steps == 0


def test_update_equals_the_functional_rule_on_the_training_batch():
    policy = make_policy()
    loss = EpisodeCreditLoss(policy, alpha=2.0, fitness_transform="none", min_prob=0.0, gamma=1.0)
    loss(batch([0, 1, 0, 2], [0, 1, 1, 0], [0.0, 3.0, 1.0, 0.0], [False, True, True, True],
               traj_ids=[0, 0, 1, 2]))
    expected, _ = replicator_update(
        torch.full((3, 2), 0.5), torch.tensor([0, 1, 0, 2]), torch.tensor([0, 1, 1, 0]),
        torch.tensor([0, 0, 1, 2]), torch.tensor([3.0, 1.0, 0.0], dtype=torch.float64), alpha=2.0,
    )
    torch.testing.assert_close(policy.pi_new, expected)


def test_negative_rewards_are_shifted_and_refused_untransformed():
    data = batch([0, 0], [0, 1], [-1.0, -3.0], [True, True], traj_ids=[0, 1])
    policy = make_policy()
    out = EpisodeCreditLoss(policy, alpha=1.0, min_prob=0.0)(data)  # shift: fitness [2, 0]
    assert float(out["fitness_min"]) == -3.0
    torch.testing.assert_close(policy.pi_new[0], torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"non-negative returns.*-3"):
        EpisodeCreditLoss(make_policy(), fitness_transform="none")(data)


@pytest.mark.parametrize("rewards", [[0.0, 0.0, 0.0], [-2.0, -2.0, -2.0], [-5.0, 0.0, -100.0]])
def test_rows_stay_distributions_under_zero_and_negative_fitness(rewards):
    policy = make_policy()
    loss = EpisodeCreditLoss(policy, alpha=3.0)
    for _ in range(3):
        loss(batch([0, 1, 2], [0, 1, 1], rewards, [True, True, True], traj_ids=[0, 1, 2]))
        loss.pending.empty()
    assert torch.isfinite(policy.pi_new).all()
    torch.testing.assert_close(policy.pi_new.sum(-1), torch.ones(3))


def test_w_decreases_by_nu_and_stops_at_zero():
    policy = make_policy(w=0.12)
    loss = EpisodeCreditLoss(policy, nu=0.05)
    seen = []
    for i in range(4):
        loss(batch([0], [0], [1.0], [True], traj_ids=[i]))
        seen.append(round(float(policy.w), 6))
    assert seen == [0.07, 0.02, 0.0, 0.0]


def test_paper_stopping_rule_stops_when_w_is_low_and_returns_stall():
    loss = EpisodeCreditLoss(make_policy(w=0.1), nu=0.05, epsilon=0.01, stopping="paper", delta=0.0)
    stops = []
    for i, r in enumerate([0.0, 1.0, 1.0, 1.0]):
        loss(batch([0], [0], [r], [True], traj_ids=[i]))
        stops.append(loss.should_stop)
    # w: 0.05, 0.0, 0.0, 0.0; returns 0 -> 1 improves, then 1 -> 1 does not
    assert stops == [False, False, True, True]


def test_patience_rule_waits_for_a_stale_moving_average():
    def informative(i):  # one success and one failure: the update changes the table
        return batch([0, 0], [0, 1], [1.0, 0.0], [True, True], traj_ids=[2 * i, 2 * i + 1])

    loss = EpisodeCreditLoss(make_policy(w=0.0), stopping="patience", window=2, patience=3, delta=0.0)
    stops = []
    for i in range(6):
        loss(informative(i))
        stops.append(loss.should_stop)
    assert stops == [False, False, False, True, True, True]
    never = EpisodeCreditLoss(make_policy(w=0.0), stopping="never")
    for i in range(6):
        never(informative(i))
    assert not never.should_stop


def test_patience_rule_keeps_searching_while_batches_teach_nothing():
    loss = EpisodeCreditLoss(make_policy(w=0.0), stopping="patience", window=2, patience=3, delta=0.0)
    for i in range(20):  # no episode is fitter than another: nothing to learn, nothing stalls
        loss(batch([0, 0], [0, 1], [0.0, 0.0], [True, True], traj_ids=[2 * i, 2 * i + 1]))
    assert not loss.should_stop and int(loss.stale_updates) == 0


def test_update_from_stored_episodes():
    policy = make_policy()
    loss = EpisodeCreditLoss(policy, alpha=1.0, min_prob=0.0)
    out = loss.update_from_episodes(
        batch([0, 0], [0, 1], [1.0, 0.0], [True, True], traj_ids=[3, 4])
    )
    assert int(out["episodes"]) == 2
    torch.testing.assert_close(policy.pi_new[0], torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="complete episodes"):
        loss.update_from_episodes(batch([0, 1], [0, 0], [0.0, 0.0], [True, False], traj_ids=[5, 6]))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(alpha=0.0), r"alpha must be in \(0, inf\), got 0.0"),
        (dict(alpha=-1.0), r"alpha must be in \(0, inf\), got -1.0"),
        (dict(nu=0.0), r"nu must be in \(0, 1\), got 0.0"),
        (dict(nu=1.5), r"nu must be in \(0, 1\), got 1.5"),
        (dict(epsilon=0.0), r"epsilon must be in \(0, 1\), got 0.0"),
        (dict(epsilon=1.0), r"epsilon must be in \(0, 1\), got 1.0"),
        (dict(gamma=0.0), r"gamma must be in \(0, 1\], got 0.0"),
        (dict(min_prob=0.5), r"min_prob must be in \[0, 0.5\), got 0.5"),
        (dict(counting="twice"), r"counting must be one of \('unique', 'occurrence'\), got 'twice'"),
        (dict(fitness_transform="rank"), r"fitness_transform must be one of"),
        (dict(stopping="soon"), r"stopping must be one of"),
        (dict(episodes_per_batch=0), r"episodes_per_batch must be a positive integer, got 0"),
    ],
)
def test_bad_hyperparameters_are_refused_with_the_value_and_the_range(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EpisodeCreditLoss(make_policy(), **kwargs)


@pytest.mark.parametrize("w", [-0.1, 1.5])
def test_w_outside_the_unit_interval_is_refused(w):
    with pytest.raises(ValueError, match=rf"w must be in \[0, 1\], got {w}"):
        make_policy(w=w)


def test_keys_are_configurable():
    policy = TabularPolicy(2, 2, observation_encoding="categorical", action_encoding="categorical",
                           observation_key="obs", action_key="act")
    loss = EpisodeCreditLoss(policy, alpha=1.0, min_prob=0.0)
    loss.set_keys(observation="obs", action="act", traj_ids="episode")
    td = batch([0, 0], [0, 1], [1.0, 0.0], [True, True])
    td.rename_key_("observation", "obs")
    td.rename_key_("action", "act")
    td["episode"] = torch.tensor([0, 1])
    assert int(loss(td)["episodes"]) == 2
    torch.testing.assert_close(policy.pi_new[0], torch.tensor([1.0, 0.0]))


def test_carry_over_buffer_grows_and_refuses_beyond_its_limit():
    loss = EpisodeCreditLoss(make_policy(), max_pending_steps=200_000)
    n = 120_000  # more unfinished steps than the initial capacity
    steps = batch([0] * n, [0] * n, [0.0] * n, [False] * n, traj_ids=list(range(n)))
    loss(steps)
    assert loss.pending_steps == n
    with pytest.raises(RuntimeError, match="240000 steps of unfinished episodes exceed max_pending_steps=200000"):
        loss(steps)
    assert loss.pending_steps == n  # the refused batch left the carried-over steps intact


def _returns_by_sorting(episode, reward, n_episodes, gamma):
    """The discounted returns as a stable sort of the steps by episode gives them (reference)."""
    order = torch.argsort(episode, stable=True)
    ep_sorted = episode[order]
    lengths = torch.bincount(ep_sorted, minlength=n_episodes)
    t = torch.arange(ep_sorted.numel()) - (torch.cumsum(lengths, 0) - lengths)[ep_sorted]
    discounted = reward[order].double() * torch.pow(
        torch.tensor(gamma, dtype=torch.float64), t.double()
    )
    return torch.zeros(n_episodes, dtype=torch.float64).index_add_(0, ep_sorted, discounted)


@pytest.mark.parametrize("layout", ["shuffled", "runs"])
@pytest.mark.parametrize("gamma", [0.99, 0.9, 1.0])
def test_episode_returns_equal_a_sort_of_the_steps_bit_for_bit(layout, gamma):
    g = torch.Generator().manual_seed(0)
    n_episodes = 60
    episode = torch.repeat_interleave(
        torch.arange(n_episodes), torch.randint(1, 200, (n_episodes,), generator=g)
    )
    if layout == "shuffled":  # any interleaving: the k-th step of an episode is its k-th label
        episode = episode[torch.randperm(episode.numel(), generator=g)]
    else:  # carried-over parts first, then the rest of each episode (as ERPOLoss joins them)
        cut = torch.rand(episode.numel(), generator=g) < 0.3
        episode = torch.cat([episode[cut], episode[~cut]])
    reward = torch.randn(episode.numel(), generator=g).float()
    reward[torch.rand(episode.numel(), generator=g) < 0.9] = 0.0
    from erpo_torchrl.objectives import episode_returns

    returns = episode_returns(episode, reward, n_episodes + 1, gamma)  # the last one has no step
    assert torch.equal(returns, _returns_by_sorting(episode, reward, n_episodes + 1, gamma))
    assert returns[-1] == 0.0


def test_replicator_update_does_not_depend_on_the_layout_of_the_steps():
    g = torch.Generator().manual_seed(1)
    n = 5000
    states, actions = torch.randint(7, (n,), generator=g), torch.randint(3, (n,), generator=g)
    episodes = torch.randint(40, (n,), generator=g)
    fitness = torch.rand(40, generator=g, dtype=torch.float64)
    pi = torch.softmax(torch.randn(7, 3, generator=g, dtype=torch.float64), -1)
    perm = torch.randperm(n, generator=g)
    for kwargs in ({}, {"counting": "occurrence", "alpha_scope": "visited", "min_prob": 0.01}):
        a = replicator_update(pi, states, actions, episodes, fitness, alpha=2.0, **kwargs)
        b = replicator_update(
            pi, states[perm], actions[perm], episodes[perm], fitness, alpha=2.0, **kwargs
        )
        assert torch.equal(a[0], b[0]) and a[1] == b[1]


def test_dense_and_sparse_trajectory_ids_give_the_same_updates():
    # an episode (id 1) spans three batches; ids 10**12 apart take the sorting path
    batches = [
        ([0, 1, 2], [0, 1, 0], [0.0, 0.0, 1.0], [True, False, True], [0, 1, 2]),
        ([1, 2, 0], [1, 1, 0], [0.0, 0.0, 0.0], [False, False, True], [1, 3, 4]),
        ([2, 0, 1], [0, 0, 1], [1.0, 1.0, 0.0], [True, True, False], [1, 3, 5]),
    ]
    dense = EpisodeCreditLoss(make_policy(), alpha=2.0, min_prob=0.0, gamma=0.5)
    sparse = EpisodeCreditLoss(make_policy(), alpha=2.0, min_prob=0.0, gamma=0.5)
    for states, actions, rewards, dones, ids in batches:
        a = dense(batch(states, actions, rewards, dones, traj_ids=ids))
        b = sparse(batch(states, actions, rewards, dones, traj_ids=[i * 10**12 for i in ids]))
        assert torch.equal(dense.actor_network.pi_new, sparse.actor_network.pi_new)
        for key in ("fitness_mean", "fitness_max", "episodes", "pairs_updated", "change"):
            assert torch.equal(a[key], b[key])
        assert dense.pending_steps == sparse.pending_steps
    # the last batch finished episode 1 (rewarded at its third step: 0.5**2) and 3 (second: 0.5)
    assert int(a["episodes"]) == 2 and float(a["fitness_max"]) == pytest.approx(0.5)
    assert float(a["fitness_min"]) == pytest.approx(0.25)
    assert dense.pending_steps == 1  # episode 5 waits


def test_carry_over_buffer_is_a_replay_buffer_that_logs_nothing():
    import logging

    from torchrl.data import ReplayBuffer

    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("torchrl")
    logger.addHandler(handler)
    try:
        loss = EpisodeCreditLoss(make_policy(), max_pending_steps=200_000)
        n = 70_000  # more than the initial capacity: the buffer grows once
        for _ in range(2):
            loss(batch([0] * n, [0] * n, [0.0] * n, [False] * n, traj_ids=list(range(n))))
    finally:
        logger.removeHandler(handler)
    assert isinstance(loss.pending, ReplayBuffer) and loss.pending_steps == 2 * n
    assert loss.pending.storage.max_size == 200_000
    assert records == []
    # grown inside the update's inference mode, the buffer still holds ordinary tensors: a
    # user's own write to it, outside that mode, works
    loss.pending.extend(loss.pending[:][:1].clone())
    assert loss.pending_steps == 2 * n + 1


@pytest.mark.parametrize("env_id, episodes_per_batch", [
    ("erpo/FrozenLake-L1-v0", 10),
    # a reward on every step, and updates that wait over several batches (carried-over steps
    # that hold finished episodes)
    ("erpo/CliffWalking-L1-v0", 12),
])
def test_collector_batches_with_and_without_trajectory_ids_give_the_same_table(
    env_id, episodes_per_batch
):
    # the same collected steps, once with the collector's trajectory ids and once without (the
    # loss then finds the episodes from the done flags of each row): the same updates
    import erpo_torchrl  # noqa: F401
    from erpo_torchrl.envs import base_policy
    from erpo_torchrl.envs.tabular_env import make_tabular_env
    from erpo_torchrl.builders import make_collector

    env = make_tabular_env(env_id, num_envs=16, categorical_encoding=True, seed=0)
    collector = make_collector(env, TabularPolicy.from_env(env, pi_star=base_policy(env_id), w=0.5),
                               frames_per_batch=16 * 25, track_traj_ids=True)
    batches = [b.clone() for b, _ in zip(collector, range(12))]
    collector.shutdown()
    with_ids, without_ids = (
        EpisodeCreditLoss(TabularPolicy.from_env(env, pi_star=base_policy(env_id), w=0.5),
                 episodes_per_batch=episodes_per_batch)
        for _ in range(2)
    )
    assert len({int(b["collector", "traj_ids"].max()) for b in batches}) > 1
    waited = 0
    for b in batches:
        a = with_ids(b)
        c = without_ids(b.exclude(("collector", "traj_ids")))
        assert int(a["episodes"]) == int(c["episodes"])
        assert int(a["pending_steps"]) == int(c["pending_steps"])
        assert bool(a["updated"]) == bool(c["updated"])
        if bool(a["updated"]):
            for key in ("fitness_mean", "fitness_min", "fitness_max"):
                torch.testing.assert_close(a[key], c[key], rtol=1e-12, atol=1e-12)
        waited += not bool(a["updated"])
    assert int(with_ids.updates) >= 3
    if env_id.startswith("erpo/CliffWalking"):
        assert waited > 0
    torch.testing.assert_close(with_ids.actor_network.pi_new, without_ids.actor_network.pi_new,
                               rtol=1e-6, atol=1e-7)


def test_a_change_of_batch_layout_with_steps_carried_over_is_refused():
    loss = EpisodeCreditLoss(make_policy())
    rows = TensorDict({
        "observation": torch.zeros(2, 3, dtype=torch.long),
        "action": torch.zeros(2, 3, dtype=torch.long),
        "next": {"reward": torch.zeros(2, 3, 1), "done": torch.zeros(2, 3, 1, dtype=torch.bool)},
    }, [2, 3])
    loss(rows)
    assert loss.pending_steps == 6
    with pytest.raises(ValueError, match="this batch has 3 rows of steps, but the 6 carried-over "
                                         "steps continue 2 rows"):
        loss(rows.reshape(3, 2))
    with pytest.raises(ValueError, match="this batch has trajectory ids, but the 6 carried-over "
                                         "steps continue 2 rows"):
        loss(batch([0], [0], [1.0], [True], traj_ids=[0]))
    assert loss.pending_steps == 6  # refused batches leave the carried-over steps as they were
    loss(rows)
    assert loss.pending_steps == 12


def test_carried_over_steps_are_written_as_the_replay_buffer_would():
    # the loss writes its buffer's storage by slices; the buffer stays as extend leaves it
    loss = EpisodeCreditLoss(make_policy(), episodes_per_batch=5)
    rows = TensorDict({
        "observation": torch.tensor([[0, 1, 2], [2, 1, 0]]),
        "action": torch.tensor([[1, 0, 1], [0, 0, 1]]),
        "next": {"reward": torch.zeros(2, 3, 1), "done": torch.tensor([[False, True, False],
                                                                      [False, False, False]])
                 .unsqueeze(-1)},
    }, [2, 3])
    loss(rows)
    loss(rows)  # appended: two ends so far, fewer than five
    assert loss.pending_steps == 12 and len(loss.pending) == 12
    stored = loss.pending[:]
    assert stored["state"].tolist() == [0, 1, 2, 2, 1, 0] * 2
    assert stored["traj"].tolist() == [0, 0, 0, 1, 1, 1] * 2
    assert stored["done"].sum() == 2 and stored["reward"].dtype == torch.float64
    extra = stored[:1].clone()
    loss.pending.extend(extra)  # an extend after the loss's writes appends at the end
    assert len(loss.pending) == 13
    torch.testing.assert_close(loss.pending[:][12:], extra)
