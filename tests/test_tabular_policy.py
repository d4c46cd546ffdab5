"""TabularPolicy: encodings, exploration types, validation, and weights reaching collector workers."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import MultiSyncCollector
from torchrl.envs import GymEnv, GymWrapper
from torchrl.envs.utils import ExplorationType, set_exploration_type

import erpo_torchrl.envs  # noqa: F401  (registers the environments)
from erpo_torchrl.modules import TabularPolicy

ENV_ID = "erpo/FrozenLake-L1-v0"


def test_from_env_reads_the_encodings_of_gymenv():
    onehot = TabularPolicy.from_env(GymEnv(ENV_ID))
    assert (onehot.n_states, onehot.n_actions) == (100, 4)
    assert (onehot.observation_encoding, onehot.action_encoding) == ("one_hot", "one_hot")
    categorical = TabularPolicy.from_env(GymEnv(ENV_ID, categorical_action_encoding=True))
    assert (categorical.observation_encoding, categorical.action_encoding) == (
        "categorical", "categorical")


@pytest.mark.parametrize("categorical", [False, True])
def test_actions_match_the_env_action_spec(categorical):
    env = GymEnv(ENV_ID, categorical_action_encoding=categorical)
    policy = TabularPolicy.from_env(env)
    rollout = env.rollout(20, policy)
    assert env.action_spec.is_in(rollout["action"][0])
    assert rollout.shape[0] >= 1


def test_greedy_under_deterministic_exploration_and_sampling_otherwise():
    table = torch.tensor([[0.7, 0.3], [0.1, 0.9]])
    policy = TabularPolicy(2, 2, pi_new=table, observation_encoding="categorical",
                           action_encoding="categorical")
    td = TensorDict({"observation": torch.tensor([0, 1] * 5000)}, [10000])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert policy(td.clone())["action"].tolist() == [0, 1] * 5000
    torch.manual_seed(0)
    actions = policy(td.clone())["action"].view(-1, 2)
    freq = actions.float().mean(0)  # P(action 1) in each state
    torch.testing.assert_close(freq, torch.tensor([0.3, 0.9]), atol=0.02, rtol=0)


def test_acts_with_the_mixture_of_pi_star_and_pi_new():
    pi_star = torch.tensor([[1.0, 0.0]])
    pi_new = torch.tensor([[0.0, 1.0]])
    policy = TabularPolicy(1, 2, pi_star=pi_star, pi_new=pi_new, w=0.25)
    torch.testing.assert_close(policy.training_policy(), torch.tensor([[0.25, 0.75]]))
    policy.set_weight(1.0)
    torch.testing.assert_close(policy.training_policy(), pi_star)


def test_table_lives_in_a_tensordict_of_buffers():
    policy = TabularPolicy(3, 2, w=0.5)
    params = TensorDict.from_module(policy)
    assert set(params.keys()) == {"pi_star", "pi_new", "w"}
    assert list(policy.parameters()) == []
    target = TabularPolicy(3, 2)
    params["pi_new"][0] = torch.tensor([1.0, 0.0])
    params.to_module(target)
    torch.testing.assert_close(target.pi_new[0], torch.tensor([1.0, 0.0]))
    assert float(target.w) == 0.5


def test_bad_tables_and_spaces_are_refused():
    with pytest.raises(ValueError, match=r"pi_star must have shape \[2, 2\], got \(3, 2\)"):
        TabularPolicy(2, 2, pi_star=torch.full((3, 2), 0.5))
    with pytest.raises(ValueError, match="row 1 sums to 2"):
        TabularPolicy(2, 2, pi_new=torch.tensor([[0.5, 0.5], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="observation_encoding must be one of"):
        TabularPolicy(2, 2, observation_encoding="dense")
    with pytest.raises(TypeError, match=r"observation space must be discrete .*got (Unbounded|Bounded)\w* with shape \(4,\)"):
        TabularPolicy.from_env(GymEnv("CartPole-v1"))
    with pytest.raises(TypeError, match="action space must be discrete"):
        _discrete_obs_continuous_action()


def _discrete_obs_continuous_action():
    import gymnasium as gym

    class Env(gym.Env):
        observation_space = gym.spaces.Discrete(3)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,))

        def reset(self, *, seed=None, options=None):
            return 0, {}

        def step(self, action):
            return 0, 0.0, True, False, {}

    TabularPolicy.from_env(GymWrapper(Env()))


def _make_env():
    return GymEnv(ENV_ID, categorical_action_encoding=True)


def test_weights_reach_collector_workers_in_other_processes():
    env = _make_env()
    policy = TabularPolicy.from_env(env)  # uniform at first
    collector = MultiSyncCollector([_make_env, _make_env], policy, frames_per_batch=200,
                                   total_frames=-1)
    try:
        # push a table that always moves right (action 2) from every state
        right = torch.zeros(100, 4)
        right[:, 2] = 1.0
        policy.pi_new.copy_(right)
        collector.update_policy_weights_(TensorDict.from_module(policy))
        batch = next(iter(collector))
        assert (batch["action"] == 2).all()
        assert batch["collector", "traj_ids"].unique().numel() >= 2  # both workers stepped
    finally:
        collector.shutdown()


@pytest.mark.parametrize("categorical", [False, True])
def test_from_a_batched_env_of_several_copies(categorical):
    from erpo_torchrl.envs.tabular_env import make_tabular_env

    env = make_tabular_env(ENV_ID, num_envs=8, categorical_encoding=categorical, seed=0)
    policy = TabularPolicy.from_env(env)
    assert (policy.n_states, policy.n_actions) == (100, 4)
    assert policy.action_encoding == ("categorical" if categorical else "one_hot")
    assert env.rollout(5, policy).batch_size[0] == 8
