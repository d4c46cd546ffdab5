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
    """TorchRL's ``Collector``, with the steps of a :class:`TabularEnv` fused into tensor ops.

    Everything is ``Collector``'s (its arguments, iteration, frame counting, seeding,
    ``state_dict``, weight updates, ``shutdown``) but the rollout of a batch. When the env is a
    ``TabularEnv``, a rollout steps it on plain tensors, with its restart of finished copies,
    and writes every entry of the batch with one stack:

    - under a :class:`TabularPolicy` over it, both with categorical encodings, each step is the
      policy's :meth:`~TabularPolicy.act` on the copies' states;
    - under any other policy (a TorchRL actor, a Q-value actor and its exploration module),
      each step calls the policy on the root TensorDict that ``Collector`` would give it (the
      observation and cleared done flags), and its outputs are recorded as ``Collector``
      records them.

    The batch is the one ``Collector`` yields: the same keys, shapes and dtypes, and the same
    values, since the same draws are taken from the same generators in the same order (tested
    step for step). A step then costs a fraction of what it costs through TensorDicts
    (``erpo bench throughput``).

    Any other case takes ``Collector``'s own rollout, checked at every batch: other envs, env
    transforms or hooks, a replay buffer, trajectory ids, initial random frames, a pre-collect
    hook, an interruptor, compiled policies, casts between devices, policy outputs under
    ``"next"``.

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
        env = self.env
        if not (
            isinstance(env, TabularEnv)
            and compat.acting_policy(self) is self.policy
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
        ):
            return False
        keys = set(compat.batch_buffer(self).keys(True, True))
        if isinstance(self.policy, TabularPolicy):
            policy = self.policy
            return (
                keys == _BATCH_KEYS
                and env.categorical_encoding
                and policy.observation_encoding == policy.action_encoding == "categorical"
                and policy.observation_key == "observation"
                and policy.action_key == env.action_key
            )
        # any other policy: what it writes must be root entries of the batch
        return env.action_key == "action" and _BATCH_KEYS <= keys and all(
            isinstance(key, str) for key in keys - _BATCH_KEYS
        )

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        """One batch, as ``Collector.rollout`` computes it (fused where :meth:`fuses`)."""
        if not self.fuses():
            return super().rollout()
        batch = compat.batch_buffer(self)
        with set_exploration_type(self.exploration_type):
            if isinstance(self.policy, TabularPolicy):
                steps, observation = self._tabular_policy_steps()
            else:
                steps, observation = self._module_policy_steps(sorted(
                    set(batch.keys(True, True)) - _BATCH_KEYS))
        # the batch is [copies, time]: each entry's steps stacked along dim 1, in place
        for key, values in steps.items():
            torch.stack(values, 1, out=batch.get(key))
        for key in _ROOT_FLAGS:
            batch.get(key).fill_(False)
        compat.set_carrier(self, self.env._root(observation))  # what Collector carries on
        return compat.mark_last_step_truncated(self, batch)

    def _tabular_policy_steps(self) -> tuple[dict, torch.Tensor]:
        """The steps under a TabularPolicy, and the observation the next batch starts from."""
        env, policy = self.env, self.policy
        state = compat.carrier(self).get("observation")
        steps = []
        for _ in range(self.frames_per_batch):
            action = policy.act(state)
            reached, reward, terminated, truncated, done, next_state = env._advance(action)
            steps.append((state, action, reached, reward, done, terminated, truncated))
            state = next_state
        return dict(zip(_STEP_KEYS, zip(*steps))), state

    def _module_policy_steps(self, policy_keys: list[str]) -> tuple[dict, torch.Tensor]:
        """The steps under a TensorDict policy (``policy_keys``: what it writes to the batch
        besides the action), and the observation the next batch starts from."""
        env, policy = self.env, self.policy
        root = compat.carrier(self)
        flags = {key: root.get(key) for key in _ROOT_FLAGS}  # cleared: copies restarted
        observation = root.get("observation")
        steps = {key: [] for key in (*_STEP_KEYS, *policy_keys)}
        for _ in range(self.frames_per_batch):
            td = compat.unchecked_tensordict({"observation": observation, **flags},
                                             batch_size=env.batch_size, device=env.device)
            td = policy(td)
            action = td.get("action")
            index = action if env.categorical_encoding else action.argmax(-1)
            reached, reward, terminated, truncated, done, state = env._advance(index)
            next_observation = env._observation(state)
            # without a restart, the state reached is the state the next step starts from
            reached_observation = env._observation(reached) if done.any() else next_observation
            for key, value in zip(_STEP_KEYS, (
                observation, action, reached_observation, reward, done, terminated, truncated
            )):
                steps[key].append(value)
            for key in policy_keys:
                steps[key].append(td.get(key))
            observation = next_observation
        return steps, observation
