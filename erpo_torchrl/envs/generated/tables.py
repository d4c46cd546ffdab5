"""The successor table of a finite MDP, on which the generators check their instances.

``_Table`` holds a toy-text env's ``P`` as arrays and runs value iteration and exact
evaluation on them; ``_returns`` gives ``V*`` of a changed instance and the return there of the
base instance's optimal policy (what ``erpo train`` reports, up to rounding).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class _Table:
    """A finite MDP as its successor table: what the checks compute on (a dense ``[S, A, S]``
    model of a 50x50 lake costs the project's value iteration about 0.3 s a backup; this, a
    fraction of a millisecond).

    ``next``, ``prob``: ``[S, A, K]`` next states and probabilities (padded with probability
    0); ``reward``: ``[S, A]`` expected reward; ``stay``: ``[S, A, K]`` the probability of each
    outcome times 1 where it does not end the episode; ``start``: ``[S]``.
    """

    next: np.ndarray
    prob: np.ndarray
    reward: np.ndarray
    stay: np.ndarray
    start: np.ndarray
    gamma: float
    max_steps: int

    @classmethod
    def of_env(cls, env, *, gamma: float, max_steps: int) -> _Table:
        """The table of a toy-text env's ``P`` (as ``TabularModel.from_toy_text`` reads it)."""
        base = env.unwrapped
        n_states, n_actions = base.observation_space.n, base.action_space.n
        width = max(len(outcomes) for by_action in base.P.values()
                    for outcomes in by_action.values())
        nxt = np.zeros((n_states, n_actions, width), dtype=np.int64)
        prob, reward, stay = (np.zeros((n_states, n_actions, width)) for _ in range(3))
        for s, by_action in base.P.items():
            for a, outcomes in by_action.items():
                for k, (p, t, r, done) in enumerate(outcomes):
                    nxt[s, a, k], prob[s, a, k], reward[s, a, k] = t, p, r
                    stay[s, a, k] = 0.0 if done else p
        start = np.asarray(base.initial_state_distrib, dtype=np.float64)
        return cls(nxt, prob, (prob * reward).sum(-1), stay, start / start.sum(), gamma,
                   max_steps)

    def optimal(self, allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(V*, Q*)``: the backups of :func:`~erpo_torchrl.tabular.value_iteration`, with its
        stopping rule (at most the cap's backups, until none changes a value by more than
        1e-12); its greedy policy is ``Q*.argmax(1)`` (ties to the lowest action, as there).
        With ``allowed`` (``[S, A]`` bool), the best over the allowed actions only."""
        values = np.zeros(len(self.start))
        for _ in range(self.max_steps):
            q = self.reward + self.gamma * (self.stay * values[self.next]).sum(-1)
            if allowed is not None:
                q = np.where(allowed, q, -np.inf)
            new = q.max(1)
            delta = np.abs(new - values).max()
            values = new
            if delta <= 1e-12:
                break
        return values, q

    def evaluate(self, actions: np.ndarray) -> float:
        """The expected return of the deterministic policy ``actions`` from the start
        distribution, over the cap (as :func:`~erpo_torchrl.tabular.evaluate_policy`)."""
        rows = np.arange(len(actions))
        nxt, stay, reward = self.next[rows, actions], self.stay[rows, actions], self.reward[
            rows, actions]
        values = np.zeros(len(actions))
        for _ in range(self.max_steps):
            new = reward + self.gamma * (stay * values[nxt]).sum(-1)
            delta = np.abs(new - values).max()
            values = new
            if delta <= 1e-12:
                break
        return float(self.start @ values)


def _returns(base: _Table, changed: _Table) -> tuple[float, float]:
    """``(V*, the base policy's return)`` on ``changed``, the base policy being value
    iteration's on ``base``: what ``erpo train`` reports (its dense model gives the same values
    up to rounding, and on a deterministic lake the same base policy exactly)."""
    actions = base.optimal()[1].argmax(1)
    return float(changed.start @ changed.optimal()[0]), changed.evaluate(actions)
