"""What ERPO's two fitness estimates (its credits) share: a batch in, the new table out.

A credit decides how good each pair ``(s, a)`` is and turns that into a new table for the
collector to sample (``actor_network.pi_new``); :class:`~erpo_torchrl.objectives.ERPOLoss` does
the rest the same way under both: it writes the table, steps ``w`` and the stopping rule, and
reports the metrics. The two credits:

- :class:`~erpo_torchrl.objectives.model_credit.ModelCredit` (``credit="model"``, the default):
  action values on an empirical model of the environment;
- :class:`~erpo_torchrl.objectives.episode_credit.EpisodeCredit` (``credit="episode"``): the
  paper's Algorithm 1, mean returns of whole episodes.

Both improve a table, :meth:`Credit.improved`: the one whose greedy policy is adapted to the
change. Under the episode credit it is ``pi_new`` itself; under the model credit the collector
samples it with exploration added, so ``pi_new`` is that exploring table and the improved one
is kept beside it.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import ReplayBuffer

from erpo_torchrl.modules.tabular_policy import TabularPolicy

__all__ = ["Credit", "CreditStep"]


@dataclass(frozen=True)
class CreditStep:
    """One update a credit computed.

    Attributes:
        table: the new ``[S, A]`` table the collector samples (written to ``pi_new``).
        fitness: the values reported as the metrics ``fitness_mean/min/max`` (the episodes'
            returns, or the tried pairs' action values).
        mean_return: what the stopping rule watches (the batch's mean return, or the mean value
            of the states acted from).
        n_episodes: episodes that ended in the batch.
        n_pairs: pairs whose entry the update changed.
        rows: the states whose rows of ``table`` may differ from the table the credit gave
            before (``None``: any row): the loss copies and measures those rows alone.
        explore: the ``[S, A]`` table the exploring copies sample (``explorers``), or ``None``;
            its rows that changed are ``rows`` too.
    """

    table: torch.Tensor
    fitness: torch.Tensor
    mean_return: float
    n_episodes: int
    n_pairs: int
    rows: torch.Tensor | None = None
    explore: torch.Tensor | None = None


class Credit(nn.Module, abc.ABC):
    """The interface of a credit. Its state (a model, carried-over steps) lives in buffers or
    in ``get_extra_state``, so that the loss's ``state_dict`` checkpoints it."""

    @abc.abstractmethod
    def step(self, batch: TensorDictBase, *, policy: TabularPolicy, keys) -> CreditStep | None:
        """The update a collector batch calls for, or ``None`` when it calls for none yet
        (no episode ended; the model did not change enough). ``keys`` are the loss's
        ``tensor_keys``."""

    @abc.abstractmethod
    def step_on_episodes(self, episodes: TensorDictBase, *, policy: TabularPolicy,
                         keys) -> CreditStep | None:
        """The update on stored, complete episodes (nothing is carried over)."""

    @abc.abstractmethod
    def improved(self, policy: TabularPolicy) -> torch.Tensor:
        """The ``[S, A]`` table this credit improves (see the module docstring)."""

    def reported(self, policy: TabularPolicy) -> torch.Tensor:
        """The ``[S, A]`` table whose greedy policy a run reports when the collector follows
        an exploring planner (by default the improved table)."""
        return self.improved(policy)

    @property
    def pending(self) -> ReplayBuffer | None:
        """The steps carried over to a later batch, if this credit keeps any."""
        return None

    @property
    def pending_steps(self) -> int:
        """Number of steps carried over."""
        return 0
