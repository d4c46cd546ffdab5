"""TabularEnv: specs against GymEnv, dynamics against gymnasium, resets, truncation, seeding."""

from collections import Counter

import gymnasium as gym
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical, OneHot, Unbounded
from torchrl.envs import EnvBase, GymEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import RandomPolicy, check_env_specs

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.envs import tabular_model
from erpo_torchrl.envs.tabular_env import TabularEnv, make_tabular_env
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.tabular import TabularModel, value_iteration

from helpers import assert_torchrl_check_env_specs_passes

DETERMINISTIC = "erpo/FrozenLake-L1-v0"
SLIPPERY = "erpo/FrozenLakeSlippery-L1-v0"
LEFT = 0
P_VALUE = 1e-3


def encode(actions, env):
    """Actions [N] in the env's action encoding."""
    if env.categorical_encoding:
        return actions
    return torch.nn.functional.one_hot(actions, env.n_actions)


def decode(observation, env):
    """State indices [N] of observations in the env's encoding."""
    if env.categorical_encoding:
        return observation
    return observation.argmax(-1)


@pytest.fixture
def stats():
    """scipy.stats for the goodness-of-fit tests (a dev dependency)."""
    return pytest.importorskip("scipy.stats")


def tiny_model(start=(1.0, 0.0, 0.0), max_steps=1):
    """3 states, 2 actions: action 0 ends the episode in state 2 with reward 1, action 1 moves
    to state 1 with reward 0.5 (from every state)."""
    P = torch.zeros(3, 2, 3, dtype=torch.float64)
    P[:, 0, 2] = 1.0
    P[:, 1, 1] = 1.0
    R = torch.zeros_like(P)
    R[:, 0, 2] = 1.0
    R[:, 1, 1] = 0.5
    T = torch.zeros_like(P, dtype=torch.bool)
    T[:, 0, 2] = True
    return TabularModel.from_dense(P, R, T, torch.tensor(start, dtype=torch.float64), 0.9, max_steps)


# --------------------------------------------------------------------------------- specs


@pytest.mark.parametrize("categorical", [False, True])
def test_specs_equal_gymenv_specs_with_a_batch_dimension(categorical):
    num_envs = 5
    ours = make_tabular_env(DETERMINISTIC, num_envs=num_envs, categorical_encoding=categorical)
    ref = GymEnv(DETERMINISTIC, categorical_action_encoding=categorical)
    assert ours.batch_size == torch.Size([num_envs])
    pairs = [
        (ours.observation_spec["observation"], ref.observation_spec["observation"]),
        (ours.action_spec, ref.action_spec),
        (ours.reward_spec, ref.reward_spec),
    ] + [(ours.full_done_spec[key], ref.full_done_spec[key]) for key in ref.full_done_spec.keys()]
    assert set(ours.full_done_spec.keys()) == set(ref.full_done_spec.keys())
    assert set(ours.observation_spec.keys()) == set(ref.observation_spec.keys())
    assert type(ref.observation_spec["observation"]) is (Categorical if categorical else OneHot)
    for mine, theirs in pairs:
        assert type(mine) is type(theirs)
        assert mine.shape == torch.Size([num_envs, *theirs.shape])
        assert mine.dtype == theirs.dtype
        if isinstance(theirs, (Categorical, OneHot)):
            assert mine.space.n == theirs.space.n
    assert isinstance(ours.reward_spec, Unbounded)


@pytest.mark.parametrize("categorical", [False, True])
@pytest.mark.parametrize("env_id", [DETERMINISTIC, SLIPPERY])
def test_check_env_specs_passes(env_id, categorical):
    for num_envs in (1, 4):
        env = make_tabular_env(env_id, num_envs=num_envs, categorical_encoding=categorical, seed=0)
        assert_torchrl_check_env_specs_passes(env, break_when_any_done="both")


@pytest.mark.parametrize("categorical", [False, True])
def test_a_policy_built_for_gymenv_runs_unchanged_on_the_batched_env(categorical):
    ref = GymEnv(DETERMINISTIC, categorical_action_encoding=categorical)
    ours = make_tabular_env(DETERMINISTIC, num_envs=6, categorical_encoding=categorical, seed=0)
    policy = TabularPolicy.from_env(ref)
    for env in (ref, ours):
        data = env.rollout(8, policy, break_when_any_done=False)
        assert data.shape == (*env.batch_size, 8)
        first = data[..., 0]
        assert env.action_spec.is_in(first["action"])
        assert env.observation_spec["observation"].is_in(first["next", "observation"])


# ------------------------------------------------------------------------------ dynamics


@pytest.mark.parametrize("categorical", [False, True])
def test_deterministic_level_matches_gymnasium_step_for_step(categorical):
    """Six copies, each driven by its own action source (greedy, epsilon-greedy, uniform random,
    always left), against six gymnasium envs fed the same actions."""
    greedy = value_iteration(tabular_model(DETERMINISTIC)).policy.argmax(-1)
    epsilons = [0.0, 0.05, 0.2, 0.5, 1.0, None]  # None: always left, which never terminates
    num_envs, steps = len(epsilons), 430
    env = make_tabular_env(DETERMINISTIC, num_envs=num_envs, categorical_encoding=categorical,
                           seed=0)
    refs = [gym.make(DETERMINISTIC) for _ in range(num_envs)]
    states = [ref.reset(seed=i)[0] for i, ref in enumerate(refs)]
    rng = torch.Generator().manual_seed(1234)
    td = env.reset()
    seen = Counter()
    for _ in range(steps):
        assert decode(td["observation"], env).tolist() == states
        actions = []
        for state, eps in zip(states, epsilons):
            if eps is None:
                actions.append(LEFT)
            elif torch.rand((), generator=rng) < eps:
                actions.append(int(torch.randint(4, (), generator=rng)))
            else:
                actions.append(int(greedy[state]))
        td["action"] = encode(torch.tensor(actions), env)
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
        for i, ref in enumerate(refs):
            obs, reward, terminated, truncated, _ = ref.step(actions[i])
            # gymnasium's TimeLimit also flags truncated on a terminating last step; TabularEnv
            # keeps the two exclusive (documented), so compare against that convention.
            truncated = truncated and not terminated
            assert int(decode(nxt["observation"][i], env)) == obs
            assert float(nxt["reward"][i, 0]) == reward
            assert bool(nxt["terminated"][i, 0]) == terminated
            assert bool(nxt["truncated"][i, 0]) == truncated
            assert bool(nxt["done"][i, 0]) == (terminated or truncated)
            if terminated or truncated:
                seen["goal" if reward > 0 else "hole" if terminated else "truncated"] += 1
                obs, _ = ref.reset()
            states[i] = obs
    # the action sources did exercise every way an episode ends
    assert seen["goal"] > 0 and seen["hole"] > 0 and seen["truncated"] >= 2


def _p_table(env_id, state, action):
    """{next_state: (probability, reward, terminated)} from gymnasium's P table."""
    table = {}
    for prob, nxt, reward, terminated in gym.make(env_id).unwrapped.P[state][action]:
        p, _, _ = table.get(nxt, (0.0, reward, terminated))
        table[nxt] = (p + prob, reward, terminated)
    return table


@pytest.mark.parametrize(
    "state, action",
    [
        (0, 0),  # two of the three slips hit the wall: two outcomes, padded in the table
        (13, 1),  # one slip falls into the hole below
        (98, 2),  # one slip reaches the goal (reward 1)
        (44, 3),  # an interior cell with three distinct outcomes
    ],
)
def test_slippery_transitions_match_the_p_table_and_gymnasium(state, action, stats):
    n = 6000
    env = make_tabular_env(SLIPPERY, num_envs=n, categorical_encoding=True, seed=100 + state)
    env.reset_to(state)
    td = TensorDict({"action": torch.full((n,), action)}, [n])
    nxt = env.step(td)["next"]
    table = _p_table(SLIPPERY, state, action)
    ours = Counter(nxt["observation"].tolist())
    assert set(ours) <= set(table)  # never a zero-probability outcome
    for s_next, (_, reward, terminated) in table.items():
        hit = nxt["observation"] == s_next
        assert (nxt["reward"][hit] == reward).all()
        assert (nxt["terminated"][hit] == terminated).all()
    support = sorted(table)
    expected = [table[s][0] * n for s in support]
    assert stats.chisquare([ours[s] for s in support], expected).pvalue > P_VALUE

    ref = gym.make(SLIPPERY).unwrapped
    ref.reset(seed=state)
    theirs = Counter()
    for _ in range(n):
        ref.s = state
        theirs[ref.step(action)[0]] += 1
    counts = [[ours[s] for s in support], [theirs[s] for s in support]]
    assert stats.chi2_contingency(counts).pvalue > P_VALUE


def test_no_draw_ever_lands_on_a_zero_probability_outcome():
    model = tabular_model(SLIPPERY)
    S, A = model.n_states, model.n_actions
    reps = 8
    env = TabularEnv(model, num_envs=S * A * reps, categorical_encoding=True, seed=3)
    states = torch.arange(S).repeat_interleave(A * reps)
    actions = torch.arange(A).repeat_interleave(reps).repeat(S)
    env.reset_to(states)
    nxt = env.step(TensorDict({"action": actions}, env.batch_size))["next"]
    s_next = nxt["observation"]
    assert (model.transitions[states, actions, s_next] > 0).all()
    assert torch.equal(nxt["terminated"].squeeze(-1), model.terminated[states, actions, s_next])
    assert torch.equal(nxt["reward"].squeeze(-1), model.rewards[states, actions, s_next].float())


def test_start_states_follow_the_start_distribution(stats):
    start = (0.2, 0.3, 0.5)
    n = 5000
    env = TabularEnv(tiny_model(start=start), num_envs=n, categorical_encoding=True, seed=5)
    counts = torch.bincount(env.reset()["observation"], minlength=3)
    assert stats.chisquare(counts.tolist(), [p * n for p in start]).pvalue > P_VALUE


# ----------------------------------------------------------------------- episode bounds


def test_truncation_at_max_steps_then_reset_to_a_start_state():
    env = make_tabular_env(DETERMINISTIC, num_envs=3, categorical_encoding=True)
    cap = env.max_steps
    td = env.reset()
    td["action"] = torch.full((3,), LEFT)  # bumps into the wall: never terminates
    for t in range(1, cap + 1):
        td = env.step(td)
        nxt = td["next"]
        assert not nxt["terminated"].any()
        assert bool(nxt["truncated"].all()) == (t == cap)
        assert torch.equal(nxt["done"], nxt["truncated"])
        assert env.step_counts.tolist() == [t] * 3
        if t < cap:
            td = env.step_mdp(td)
    _, td = env.step_and_maybe_reset(td)
    assert env.step_counts.tolist() == [0] * 3
    assert not td["done"].any() and not td["truncated"].any()
    assert td["observation"].tolist() == [0, 0, 0]


def test_terminating_on_the_last_allowed_step_is_terminated_not_truncated():
    env = TabularEnv(tiny_model(max_steps=1), num_envs=2, categorical_encoding=True)
    td = env.reset()
    td["action"] = torch.tensor([0, 1])
    nxt = env.step(td)["next"]
    assert nxt["terminated"].squeeze(-1).tolist() == [True, False]
    assert nxt["truncated"].squeeze(-1).tolist() == [False, True]
    assert nxt["done"].squeeze(-1).tolist() == [True, True]
    assert nxt["reward"].squeeze(-1).tolist() == [1.0, 0.5]


def test_partial_reset_restarts_only_the_masked_copies():
    env = make_tabular_env(DETERMINISTIC, num_envs=4, categorical_encoding=True, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([2, 2, 1, 1])  # right, right, down, down
    td = env.step_mdp(env.step(td))
    moved = td["observation"].clone()
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td)
    assert out["observation"].tolist() == [0, int(moved[1]), 0, int(moved[3])]
    assert env.states.tolist() == out["observation"].tolist()
    assert env.step_counts.tolist() == [0, 1, 0, 1]
    assert "_reset" not in out.keys()


def test_fused_auto_reset_equals_torchrl_generic_step_and_maybe_reset():
    """TabularEnv resets done copies inside step_and_maybe_reset; EnvBase's version goes through
    reset() with a "_reset" mask. Both must give the same data."""
    model = tabular_model(SLIPPERY)
    fused = TabularEnv(model, num_envs=32, seed=11)
    generic = TabularEnv(model, num_envs=32, seed=11)
    rng = torch.Generator().manual_seed(0)
    td_a, td_b = fused.reset(), generic.reset()
    for _ in range(120):
        action = encode(torch.randint(4, (32,), generator=rng), fused)
        td_a["action"], td_b["action"] = action, action.clone()
        out_a, td_a = fused.step_and_maybe_reset(td_a)
        out_b, td_b = EnvBase._step_and_maybe_reset(generic, td_b)
        assert (out_a == out_b).all()
        assert (td_a.exclude("action") == td_b.exclude("action")).all()


def test_collector_auto_resets_finished_copies():
    model = tabular_model(DETERMINISTIC)
    num_envs, T = 8, 300
    env = TabularEnv(model, num_envs=num_envs, seed=0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=num_envs * T,
                          total_frames=num_envs * T)
    data = next(iter(collector))
    collector.shutdown()
    assert data.shape == torch.Size([num_envs, T])
    s = data["observation"].argmax(-1)
    a = data["action"].argmax(-1)
    s_next = data["next", "observation"].argmax(-1)
    done = data["next", "done"].squeeze(-1)
    traj = data["collector", "traj_ids"]
    # every recorded step is a transition of the model, with its reward and terminated flag
    assert (model.transitions[s, a, s_next] > 0).all()
    assert torch.equal(data["next", "terminated"].squeeze(-1), model.terminated[s, a, s_next])
    assert torch.equal(data["next", "reward"].squeeze(-1), model.rewards[s, a, s_next].float())
    # after done a copy restarts at the start state in a new trajectory; otherwise it goes on
    assert done.any()
    ended, went_on = done[:, :-1], ~done[:, :-1]
    assert (s[:, 1:][ended] == 0).all()
    assert (traj[:, 1:] != traj[:, :-1])[ended].all()
    assert torch.equal(s[:, 1:][went_on], s_next[:, :-1][went_on])
    assert (traj[:, 1:] == traj[:, :-1])[went_on].all()


def test_collector_truncates_at_max_steps_and_starts_a_new_trajectory():
    num_envs, T = 3, 430
    env = make_tabular_env(DETERMINISTIC, num_envs=num_envs, categorical_encoding=True)
    left = torch.zeros(env.n_states, env.n_actions)
    left[:, LEFT] = 1.0
    policy = TabularPolicy(env.n_states, env.n_actions, pi_star=left, w=1.0,
                           observation_encoding="categorical", action_encoding="categorical")
    collector = Collector(env, policy, frames_per_batch=num_envs * T, total_frames=num_envs * T)
    data = next(iter(collector))
    collector.shutdown()
    truncated = data["next", "truncated"].squeeze(-1)
    cap = env.max_steps
    assert truncated.nonzero()[:, 1].tolist() == [cap - 1, 2 * cap - 1] * num_envs
    assert not data["next", "terminated"].any()
    traj = data["collector", "traj_ids"]
    assert (traj[:, cap] != traj[:, cap - 1]).all()
    assert (traj[:, 1:cap] == traj[:, :1]).all()


def test_torchrl_wrappers_take_the_generic_reset_path():
    """Under a TransformedEnv the collector resets through EnvBase.reset and TabularEnv._reset."""
    num_envs, T = 4, 300
    base = make_tabular_env(SLIPPERY, num_envs=num_envs, categorical_encoding=True, seed=2)
    env = TransformedEnv(base, StepCounter())
    check_env_specs(env)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=num_envs * T,
                          total_frames=num_envs * T)
    data = next(iter(collector))
    collector.shutdown()
    count = data["step_count"].squeeze(-1)
    done = data["next", "done"].squeeze(-1)
    assert done.any()
    assert torch.equal(count[:, 1:], torch.where(done[:, :-1], 0, count[:, :-1] + 1))
    assert (data["observation"][:, 1:][done[:, :-1]] == 0).all()
    check_env_specs(SerialEnv(2, lambda: make_tabular_env(DETERMINISTIC, num_envs=3, seed=0)))


# ---------------------------------------------------------------------------- seeding


def _trajectory(env, actions):
    td = env.reset()
    steps = []
    for action in actions:
        td["action"] = encode(action, env)
        out, td = env.step_and_maybe_reset(td)
        steps.append(out.clone())
    return torch.stack(steps, -1)


def test_same_seed_same_actions_give_the_same_trajectories():
    model = tabular_model(SLIPPERY)
    actions = torch.randint(4, (150, 16), generator=torch.Generator().manual_seed(0))
    a = _trajectory(TabularEnv(model, num_envs=16, seed=7), actions)
    b = _trajectory(TabularEnv(model, num_envs=16, seed=7), actions)
    c = _trajectory(TabularEnv(model, num_envs=16, seed=8), actions)
    assert (a == b).all()
    assert not torch.equal(a["next", "observation"], c["next", "observation"])
    # set_seed restarts the stream
    env = TabularEnv(model, num_envs=16)
    env.set_seed(7)
    assert (_trajectory(env, actions) == a).all()


def test_stepping_and_resetting_do_not_touch_the_global_torch_generator():
    env = make_tabular_env(SLIPPERY, num_envs=64, categorical_encoding=True, seed=0)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    td = env.reset()
    for _ in range(50):
        td["action"] = torch.ones(64, dtype=torch.int64)
        _, td = env.step_and_maybe_reset(td)
    assert torch.equal(torch.rand(3), expected)


# ------------------------------------------------------------------------- arguments


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_envs": 0}, "num_envs must be a positive integer, got 0"),
        ({"num_envs": -3}, "num_envs must be a positive integer, got -3"),
        ({"num_envs": 2.5}, "num_envs must be a positive integer, got 2.5"),
        ({"num_envs": True}, "num_envs must be a positive integer, got True"),
        ({"categorical_encoding": "yes"}, "categorical_encoding must be True or False"),
        ({"seed": 1.5}, "seed must be an integer or None, got 1.5"),
        ({"device": "gpu:x"}, "device must be a torch.device or a device string"),
    ],
)
def test_bad_arguments_are_refused_with_a_message(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_tabular_env(DETERMINISTIC, **kwargs)


def test_bad_model_and_unknown_id_are_refused():
    with pytest.raises(TypeError, match="model must be a TabularModel, got str"):
        TabularEnv("erpo/FrozenLake-L1-v0")
    with pytest.raises(KeyError, match="unknown environment id 'erpo/Nope-v0'"):
        make_tabular_env("erpo/Nope-v0")
    with pytest.raises(TypeError):
        TabularEnv(tabular_model(DETERMINISTIC), 4)  # num_envs is keyword-only


def test_reset_to_refuses_bad_states():
    env = make_tabular_env(DETERMINISTIC, num_envs=2)
    with pytest.raises(ValueError, match=r"state indices must be in \[0, 100\)"):
        env.reset_to(100)
    with pytest.raises(ValueError, match=r"states must be a scalar or have shape \[2\]"):
        env.reset_to([1, 2, 3])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_runs_on_cuda():
    env = make_tabular_env(SLIPPERY, num_envs=256, device="cuda", seed=0)
    check_env_specs(env)
    data = env.rollout(50, break_when_any_done=False)
    assert data.device == env.device and data["next", "observation"].is_cuda
    cpu = _trajectory(make_tabular_env(DETERMINISTIC, num_envs=4, seed=0),
                      torch.full((30, 4), 2))
    gpu = _trajectory(make_tabular_env(DETERMINISTIC, num_envs=4, device="cuda", seed=0),
                      torch.full((30, 4), 2, device="cuda"))
    assert (cpu == gpu.cpu()).all()
    moved = make_tabular_env(SLIPPERY, num_envs=8, seed=0).to("cuda")
    assert moved.device.type == "cuda" and moved.reset()["observation"].is_cuda
    collector = Collector(moved, RandomPolicy(moved.action_spec), frames_per_batch=8 * 50,
                          total_frames=8 * 50)
    data = next(iter(collector))
    collector.shutdown()
    assert data["next", "observation"].is_cuda
