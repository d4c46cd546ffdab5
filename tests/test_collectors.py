"""TabularCollector yields the batches of TorchRL's Collector, fused where it can."""

import dataclasses

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.collectors import TabularCollector
from erpo_torchrl.envs import base_policy, tabular_model
from erpo_torchrl.envs.tabular_env import TabularEnv
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.builders import EnvMaker
from erpo_torchrl.run import build_run

BATCHES = 12


def collect(cls, env_id, *, max_steps=None, categorical=True, batches=BATCHES, wrap=None,
            **kwargs):
    """The batches of a collector of class ``cls``, seeded as a run is (torch, then the env)."""
    torch.manual_seed(1)
    model = tabular_model(env_id)
    if max_steps is not None:
        model = dataclasses.replace(model, max_steps=max_steps)
    env = TabularEnv(model, num_envs=30, categorical_encoding=categorical, seed=3)
    policy = TabularPolicy.from_env(env, pi_star=base_policy(env_id), w=0.3)
    if wrap is not None:
        env = wrap(env)
    kwargs = {"track_traj_ids": False, **kwargs}
    collector = cls(env, policy, frames_per_batch=300, total_frames=300 * batches,
                    auto_register_policy_transforms=False, device="cpu", **kwargs)
    return collector, list(collector)


def assert_same_batches(ours, theirs):
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        assert a.batch_size == b.batch_size
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in b.keys(True, True):
            assert a.get(key).dtype == b.get(key).dtype, key
            assert torch.equal(a.get(key), b.get(key)), key


@pytest.mark.parametrize(
    "env_id, max_steps",
    [
        ("erpo/FrozenLake-L3-v0", None),  # one outcome per move, fixed start
        ("erpo/FrozenLakeSlippery-L2-v0", None),  # three outcomes: draws from the env's generator
        ("erpo/Taxi-L1-v0", None),  # random start states: draws at every restart
        ("erpo/CliffWalking-L1-v0", 7),  # truncations
    ],
)
def test_fused_batches_equal_torchrl_collector_batches(env_id, max_steps):
    collector, ours = collect(TabularCollector, env_id, max_steps=max_steps)
    assert collector.fuses()
    _, theirs = collect(Collector, env_id, max_steps=max_steps)
    assert_same_batches(ours, theirs)
    done = sum(int(batch["next", "done"].sum()) for batch in ours)
    assert done > 0  # the comparison covers restarts
    if max_steps is not None:
        assert sum(int(batch["next", "truncated"].sum()) for batch in ours) > 0


def test_fused_greedy_batches_equal_torchrl_collector_batches():
    kwargs = dict(exploration_type=ExplorationType.DETERMINISTIC)
    collector, ours = collect(TabularCollector, "erpo/FrozenLake-L1-v0", max_steps=20, **kwargs)
    assert collector.fuses()
    _, theirs = collect(Collector, "erpo/FrozenLake-L1-v0", max_steps=20, **kwargs)
    assert_same_batches(ours, theirs)


def test_fused_and_generic_batches_carry_on_from_each_other():
    """A generic batch between fused ones continues from the fused batch's carrier and env."""
    torch.manual_seed(1)
    env = TabularEnv(tabular_model("erpo/FrozenLake-L2-v0"), num_envs=30,
                     categorical_encoding=True, seed=3)
    policy = TabularPolicy.from_env(env, pi_star=base_policy("erpo/FrozenLake-L2-v0"), w=0.3)
    collector = TabularCollector(env, policy, frames_per_batch=300, total_frames=-1,
                                 track_traj_ids=False, auto_register_policy_transforms=False,
                                 device="cpu")
    batches, iterator, paths = [], iter(collector), []
    for k in range(6):
        # a pre-collect hook sends the rollout down Collector's own path
        collector.pre_collect_hook = (lambda: None) if k % 2 else None
        paths.append(collector.fuses())
        batches.append(next(iterator))
    assert paths == [True, False] * 3
    _, theirs = collect(Collector, "erpo/FrozenLake-L2-v0", batches=6)
    assert_same_batches(batches, theirs)


@pytest.mark.parametrize(
    "case, kwargs",
    [
        ("one-hot encodings", dict(categorical=False)),
        ("an env transform", dict(wrap=lambda env: TransformedEnv(env, StepCounter()))),
        ("trajectory ids", dict(track_traj_ids=True)),
    ],
)
def test_other_settings_take_collectors_own_rollout(case, kwargs):
    collector, ours = collect(TabularCollector, "erpo/FrozenLake-L1-v0", batches=3, **kwargs)
    assert not collector.fuses(), case
    _, theirs = collect(Collector, "erpo/FrozenLake-L1-v0", batches=3, **kwargs)
    assert_same_batches(ours, theirs)


def test_random_frames_first_then_fused_batches_equal_torchrl_collector_batches():
    collector, ours = collect(TabularCollector, "erpo/FrozenLake-L1-v0", batches=4,
                              init_random_frames=600)
    assert collector.fuses()  # the first 600 frames were random, through Collector's rollout
    _, theirs = collect(Collector, "erpo/FrozenLake-L1-v0", batches=4, init_random_frames=600)
    assert_same_batches(ours, theirs)


def test_erpo_runs_collect_fused_by_default_and_train_as_with_torchrl_collector():
    env = EnvMaker.for_level("erpo/FrozenLake-L1-v0", num_envs=30)
    results = {}
    for cls in (None, Collector):
        run = build_run(env, seed=0, collector_cls=cls)
        expected = TabularCollector if cls is None else Collector
        assert type(run.collector) is expected
        if cls is None:
            assert run.collector.fuses()
        run.trainer.total_frames = 30_000
        result = run.train()
        results[expected] = (result["frames_to_converge"], run.policy.pi_new.clone())
    (fused_frames, fused_table), (frames, table) = results.values()
    assert fused_frames == frames is not None
    assert torch.equal(fused_table, table)


def _deep_policy(kind, env):
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import EGreedyModule

    from erpo_torchrl.baselines.common import make_actor_critic
    from erpo_torchrl.baselines.dqn import make_q_network

    if kind == "actor":  # PPO's and A2C's: samples a one-hot action, writes logits and log-prob
        return make_actor_critic(env, hidden=[16])[0]
    if kind == "q-values":  # DQN's: greedy on Q-values, then epsilon-greedy
        greedy = EGreedyModule(env.action_spec_unbatched, eps_init=0.5, eps_end=0.1,
                               annealing_num_steps=100)
        return TensorDictSequential(make_q_network(env, hidden=[16]), greedy)
    # a tabular policy inside a sequence: the categorical encodings through the module path
    return TensorDictSequential(TabularPolicy.from_env(env, w=0.3))


@pytest.mark.parametrize("env_id", ["erpo/FrozenLake-L1-v0", "erpo/Taxi-L1-v0"])
@pytest.mark.parametrize("kind", ["actor", "q-values", "sequence"])
def test_fused_batches_under_torchrl_policies_equal_torchrl_collector_batches(env_id, kind):
    """Any TensorDict policy (the deep baselines' actors) is called on the root Collector
    would give it, and its outputs land in the batch as Collector's own rollout writes them."""
    batches = {}
    for cls in (TabularCollector, Collector):
        torch.manual_seed(0)
        env = TabularEnv(tabular_model(env_id), num_envs=8, seed=3,
                         categorical_encoding=kind == "sequence")
        collector = cls(env, _deep_policy(kind, env), frames_per_batch=400, total_frames=2400,
                        track_traj_ids=False, auto_register_policy_transforms=False,
                        device="cpu")
        batches[cls] = list(collector)
        if cls is TabularCollector:
            assert collector.fuses()
    assert_same_batches(batches[TabularCollector], batches[Collector])
    assert sum(int(batch["next", "done"].sum()) for batch in batches[Collector]) > 0
