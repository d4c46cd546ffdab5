"""The paper's credit (``credit="episode"``): Algorithm 1's replicator step on whole episodes.

Per batch of completed episodes, line 11 of Algorithm 1 multiplies the table by a replicator
factor and renormalises each row::

    pi_new(s, a) <- pi_new(s, a) * alpha * E[f(tau_{s,a})] / E[f(tau_s)]

where ``f`` is the (transformed) discounted return of an episode, ``tau_{s,a}`` the batch's
episodes that contain the pair ``(s, a)`` and ``tau_s`` those that contain ``s``
(:mod:`~erpo_torchrl.objectives.replicator`). Steps of episodes that have not ended are carried
over to later batches (:class:`~erpo_torchrl.objectives.episodes.EpisodeAssembler`): an episode
cut at a batch boundary is never dropped and never used half.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer

from erpo_torchrl import compat
from erpo_torchrl.modules.tabular_policy import TabularPolicy
from erpo_torchrl.objectives.credit import Credit, CreditStep
from erpo_torchrl.objectives.episodes import EpisodeAssembler, flat_steps, per_step
from erpo_torchrl.objectives.replicator import replicator_update_on_keys
from erpo_torchrl.options import LossOptions

__all__ = ["EpisodeCredit"]


class EpisodeCredit(Credit):
    """Fitness of a pair: the mean return of the batch's episodes that contain it.

    Args:
        table_shape: ``(n_states, n_actions)`` of the policy.

    Keyword Args:
        options: the loss's options (``alpha``, ``counting``, ``alpha_scope``, ``min_prob``,
            ``fitness_transform``, ``episodes_per_batch``, ``max_pending_steps`` are read).
        gamma: the discount of the returns.
    """

    def __init__(self, table_shape: tuple[int, int], *, options: LossOptions, gamma: float):
        super().__init__()
        self.options = options
        self.assembler = EpisodeAssembler(
            table_shape=table_shape, gamma=gamma, episodes_per_batch=options.episodes_per_batch,
            max_pending_steps=options.max_pending_steps)

    def step(self, batch: TensorDictBase, *, policy: TabularPolicy, keys) -> CreditStep | None:
        traj = batch.get(keys.traj_ids, None)
        if traj is None:
            finished = self.assembler.add_rows(row_streams(batch, policy, keys))
        else:
            finished = self.assembler.add_steps(self._steps(batch, traj, policy, keys))
        return None if finished is None else self._update(policy, *finished)

    def step_on_episodes(self, episodes: TensorDictBase, *, policy: TabularPolicy,
                         keys) -> CreditStep:
        traj = episodes.get(keys.traj_ids, None)
        if traj is None:
            return self._update(policy, *self.assembler.whole_rows(
                row_streams(episodes, policy, keys)))
        return self._update(policy, *self.assembler.whole_steps(
            self._steps(episodes, traj, policy, keys)))

    def improved(self, policy: TabularPolicy) -> torch.Tensor:
        return policy.pi_new

    def _update(self, policy: TabularPolicy, keys: torch.Tensor, returns: torch.Tensor,
                n_episodes: int) -> CreditStep:
        """Line 11 on ``n_episodes`` complete episodes (their steps' packed keys and their
        returns, :class:`~erpo_torchrl.objectives.episodes.Episodes`)."""
        o = self.options
        new_pi, n_pairs = replicator_update_on_keys(
            policy.pi_new, keys, self._fitness(returns), alpha=o.alpha, counting=o.counting,
            alpha_scope=o.alpha_scope, min_prob=o.min_prob)
        return CreditStep(new_pi, fitness=returns, mean_return=returns.mean().item(),
                          n_episodes=n_episodes, n_pairs=n_pairs)

    def _fitness(self, returns: torch.Tensor) -> torch.Tensor:
        if self.options.fitness_transform == "shift":
            return returns - returns.min()
        if (returns < 0).any():
            raise ValueError(
                f"fitness_transform='none' needs non-negative returns, got "
                f"{returns.min().item():.4g}; use fitness_transform='shift' for environments "
                "with negative rewards."
            )
        return returns

    @staticmethod
    def _steps(batch: TensorDictBase, traj: torch.Tensor, policy: TabularPolicy,
               keys) -> TensorDict:
        """The compact per-step view of a batch with trajectory ids, flattened."""
        return flat_steps(row_streams(batch, policy, keys)).set("traj", traj.reshape(-1).long())

    # the carried-over steps are the credit's state: checkpoints hold them
    def get_extra_state(self) -> dict:
        return self.assembler.state_dict()

    def set_extra_state(self, state: dict) -> None:
        self.assembler.load_state_dict(state)

    @property
    def pending(self) -> ReplayBuffer:
        return self.assembler.pending

    @property
    def pending_steps(self) -> int:
        return self.assembler.pending_steps


def row_streams(batch: TensorDictBase, policy: TabularPolicy, keys) -> TensorDict:
    """The ``state``, ``action``, ``reward`` and ``done`` of every step of a batch, as ``[R, T]``
    rows of consecutive steps (views where the batch allows).

    Each row of the last batch dim is one stream (a flat batch is one row): without trajectory
    ids, a new episode starts after every done, and a row's unfinished episode goes on in the
    same row of the next batch, as a TorchRL collector lays out the steps of a batched env.
    """
    lead = batch.batch_size
    shape = (1, lead[0]) if len(lead) == 1 else (math.prod(lead[:-1]), lead[-1])
    reward = per_step(batch.get(("next", keys.reward)), lead, torch.sum)
    done = per_step(batch.get(("next", keys.done)), lead, torch.any)
    # unchecked: every entry is one of the batch's, reshaped to the same [R, T]
    return compat.unchecked_tensordict(
        {
            "state": policy.state_index(batch.get(keys.observation)).reshape(shape),
            "action": policy.action_index(batch.get(keys.action)).reshape(shape),
            "reward": reward.reshape(shape),
            "done": done.reshape(shape),
        },
        batch_size=torch.Size(shape),
        device=batch.device,
    )
