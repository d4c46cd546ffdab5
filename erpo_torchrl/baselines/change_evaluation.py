"""Exact evaluation at every change of a deterministic policy: :class:`ChangeEvaluation`, the
evaluation of the model-based explorers (:mod:`erpo_torchrl.baselines.rmax`), whose reported
policy is one-hot and changes only at a replan."""

from __future__ import annotations

import numpy as np
import torch

from erpo_torchrl.tabular import TabularModel
from erpo_torchrl.trainers import ExactEvaluation

__all__ = ["ChangeEvaluation"]


class ChangeEvaluation(ExactEvaluation):
    """:class:`~erpo_torchrl.trainers.ExactEvaluation` of a deterministic (one-hot) policy that
    is evaluated at every change: its greedy policy is itself (one exact evaluation per change,
    not two), and a change only at states the last evaluated policy never reaches from the
    start distribution leaves the return as it was (the return of a deterministic policy
    depends on its actions at the states it reaches only, and a policy that agrees with another
    on the states that one reaches reaches the same states), so that return is reused, exactly.
    ``frames_to_converge`` and the history are kept as by ExactEvaluation
    (:meth:`~erpo_torchrl.trainers.ExactEvaluation.record_returns`).

    Args:
        model (TabularModel): the level's exact model.
        policy_getter (callable): returns the one-hot ``[S, A]`` table.

    Keyword Args:
        **kwargs: those of ExactEvaluation (``rel_tol``, ...).
    """

    def __init__(self, model: TabularModel, policy_getter, **kwargs) -> None:
        super().__init__(model, policy_getter, **kwargs)
        S, A, K = model.n_states, model.n_actions, model.n_successors
        continuation = model.continuation_weights().double().reshape(S * A, K)
        index = model.next_states.reshape(S * A, K)
        self._successors = [[index[s * A + a][continuation[s * A + a] > 0].tolist()
                             for a in range(A)] for s in range(S)]
        self._starts = torch.nonzero(model.start > 0).flatten().tolist()
        # the outcomes of every pair, weighted by the chance of going on
        self._next = index.numpy()
        self._probs = continuation.numpy()
        self._rewards = model.expected_rewards().double().reshape(S * A).numpy()
        self._start = model.start.double().numpy()
        self._evaluated: tuple[list[int], set[int], float] | None = None
        self.exact_evaluations = 0  # returns computed (the others reused)

    def reachable(self, actions: list[int]) -> set[int]:
        """The states the deterministic policy ``actions`` reaches from the start states."""
        seen = set(self._starts)
        stack = list(seen)
        while stack:
            s = stack.pop()
            for s2 in self._successors[s][actions[s]]:
                if s2 not in seen:
                    seen.add(s2)
                    stack.append(s2)
        return seen

    def policy_return(self, actions: list[int], *, tol: float = 1e-12) -> float:
        """The exact expected return of the deterministic policy ``actions`` from the start
        distribution: the backups of :func:`~erpo_torchrl.tabular.evaluate_policy` (at most the
        episode cap of them, stopping once none moves a value by more than ``tol``), on the
        policy's own rows of the model (the next states of each state under the policy, not
        the dense ``[S, S]`` matrix)."""
        S, A = self.model.n_states, self.model.n_actions
        chosen = np.arange(S) * A + np.asarray(actions)
        reward, nxt, probs = self._rewards[chosen], self._next[chosen], self._probs[chosen]
        gamma_probs = self.model.gamma * probs
        limit = self.model.max_steps if self.model.max_steps is not None else 1_000_000
        values = np.zeros(S)
        for backup in range(1, limit + 1):
            new = reward + (gamma_probs * values[nxt]).sum(-1)
            if backup % 8 == 0 and np.abs(new - values).max() <= tol:
                values = new
                break
            values = new
        return float(self._start @ values)

    def evaluate(self, frames: int, *, training: bool = True) -> dict[str, float]:
        # the policy is its own greedy policy: ``training`` changes nothing
        table = self.policy_getter().detach().double()
        if not torch.equal(table.max(-1).values, torch.ones(table.shape[0], dtype=table.dtype)):
            raise ValueError("ChangeEvaluation evaluates one-hot tables only.")
        actions = table.argmax(-1).tolist()
        last = self._evaluated
        if last is not None and all(actions[s] == last[0][s] for s in last[1]):
            ret = last[2]
        else:
            ret = self.policy_return(actions)
            self.exact_evaluations += 1
            self._evaluated = (actions, self.reachable(actions), ret)
        return self.record_returns(frames, ret, ret)
