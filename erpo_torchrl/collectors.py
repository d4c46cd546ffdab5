"""TabularCollector: TorchRL's ``Collector``, with the steps of a TabularEnv fused into tensor ops.

TorchRL's :class:`~torchrl.collectors.Collector` runs every step as a call of the policy and a
call of the env on TensorDicts, then stacks the TensorDicts of a batch's steps. On a
:class:`~erpo_torchrl.envs.tabular_env.TabularEnv` of 30 copies, that costs several times the
transition itself, which is a dozen small tensor ops (``docs/performance.md`` measures both).
:class:`TabularCollector` is that ``Collector`` with one method replaced: its rollout draws the
policy's actions and steps the env on plain tensors, and writes each entry of the batch with one
stack.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs.utils import set_exploration_type

from erpo_torchrl import compat
from erpo_torchrl.envs.tabular_env import TabularEnv
from erpo_torchrl.modules.tabular_policy import TabularPolicy

__all__ = ["TabularCollector"]

# The entries of a batch the fused rollout writes, in the order it records them per step; the
# root done flags are always cleared (a finished copy has been restarted before the next step).
_STEP_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)
_ROOT_FLAGS = ("done", "terminated", "truncated")
_BATCH_KEYS = frozenset(_STEP_KEYS + _ROOT_FLAGS)


class TabularCollector(Collector):
    """TorchRL's ``Collector``, fused for a :class:`TabularEnv` under a :class:`TabularPolicy`.

    Everything is ``Collector``'s (its arguments, iteration, frame counting, seeding,
    ``state_dict``, weight updates, ``shutdown``) but the rollout of a batch. When the env is a
    ``TabularEnv`` and the policy a ``TabularPolicy`` over it, both with categorical encodings,
    a rollout runs each step as the policy's :meth:`~TabularPolicy.act` on the copies' states
    and the env's transition with its restart of finished copies, on plain tensors, and writes
    every entry of the batch with one stack. The batch is the one ``Collector`` yields: the same
    keys, shapes and dtypes, and the same values, since the same draws are taken from the same
    generators in the same order (tested step for step). A step then costs a fraction of
    what it costs through TensorDicts (``erpo bench throughput``).

    Any other case takes ``Collector``'s own rollout, checked at every batch: other envs or
    policies, one-hot encodings, env transforms or hooks, a replay buffer, trajectory ids,
    initial random frames, a pre-collect hook, an interruptor, compiled policies, casts
    between devices.

    Examples:
        >>> import erpo_torchrl
        >>> from erpo_torchrl.collectors import TabularCollector
        >>> from erpo_torchrl.envs.tabular_env import make_tabular_env
        >>> from erpo_torchrl.modules import TabularPolicy
        >>> env = make_tabular_env("erpo/FrozenLake-L1-v0", num_envs=30, seed=0,
        ...                        categorical_encoding=True)
        >>> collector = TabularCollector(env, TabularPolicy.from_env(env), frames_per_batch=300,
        ...                              total_frames=600, track_traj_ids=False)
        >>> [batch.batch_size for batch in collector]
        [torch.Size([30, 10]), torch.Size([30, 10])]
    """

    def fuses(self) -> bool:
        """Whether the next rollout runs fused (else it is ``Collector``'s own)."""
        env, policy = self.env, compat.acting_policy(self)
        return (
            isinstance(env, TabularEnv)
            and isinstance(policy, TabularPolicy)
            and policy is self.policy
            and env.categorical_encoding
            and policy.observation_encoding == policy.action_encoding == "categorical"
            and policy.observation_key == "observation"
            and policy.action_key == env.action_key
            and not env.run_type_checks
            and not compat.takes_generic_step(env)
            and self.replay_buffer is None
            and not self.track_traj_ids
            and not self.reset_at_each_iter
            and compat.rollout_is_plain(self)
            and self.pre_collect_hook is None
            and self.interruptor is None
            and not (self.compiled_policy or self.cudagraphed_policy)
            # one device for all: Collector then casts nothing and its carrier has that device
            and env.device is not None
            and env.device == self.env_device == self.policy_device == self.storing_device
            and not self.compact_obs
            and set(compat.carrier(self).keys()) == set(_ROOT_FLAGS) | {"observation"}
            and set(compat.batch_buffer(self).keys(True, True)) == _BATCH_KEYS
        )

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        """One batch, as ``Collector.rollout`` computes it (fused where :meth:`fuses`)."""
        if not self.fuses():
            return super().rollout()
        env, policy = self.env, self.policy
        state = compat.carrier(self).get("observation")
        steps = []
        with set_exploration_type(self.exploration_type):
            for _ in range(self.frames_per_batch):
                action = policy.act(state)
                reached, reward, terminated, truncated, done, next_state = env._advance(action)
                steps.append((state, action, reached, reward, done, terminated, truncated))
                state = next_state
        batch = compat.batch_buffer(self)
        # the batch is [copies, time]: each entry's steps stacked along dim 1, in place
        for key, values in zip(_STEP_KEYS, zip(*steps)):
            torch.stack(values, 1, out=batch.get(key))
        for key in _ROOT_FLAGS:
            batch.get(key).fill_(False)
        compat.set_carrier(self, env._root(state))  # what Collector carries to the next batch
        return compat.mark_last_step_truncated(self, batch)
