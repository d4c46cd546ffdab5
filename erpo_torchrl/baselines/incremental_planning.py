"""The incremental planner of the model-based explorers (:mod:`erpo_torchrl.baselines.rmax`):
optimal Q values of an empirical model that grows pair by pair, and the bounds of those values.

:class:`IncrementalPlanner` is asynchronous value iteration, warm-started: when a pair's model
changes, its Q is recomputed, and a state whose value then moves by more than ``tol`` passes the
change on to the pairs that lead to it, until no value moves by more than ``tol``; where one
replan moves the value of one state again and again (a geometric convergence) it finishes with
policy iteration from the current values, each policy evaluated by a sparse linear solve.
:func:`value_bounds` gives the lowest return possible on a level and the value of an unknown
pair (``v_max``), the bounds its Q values are clamped to.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
import torch

from erpo_torchrl.tabular import TabularModel

__all__ = ["IncrementalPlanner", "value_bounds"]

#: the words ``v_max`` may be (see :func:`value_bounds`)
_V_MAX_WORDS = ("discounted", "once")


def value_bounds(model: TabularModel, v_max: Any = "discounted") -> tuple[float, float]:
    """``(lower, upper)``: the lowest return possible and the value of an unknown pair.

    ``lower`` is ``r_min / (1 - gamma)`` (``r_min * max_steps`` for ``gamma = 1``), or ``r_min``
    where ``r_min >= 0``; ``upper`` is set by ``v_max`` (R-max's hyperparameter, see
    :mod:`erpo_torchrl.baselines.rmax`):
    ``"discounted"`` (``r_max / (1 - gamma)``, or ``r_max`` where ``r_max <= 0``), ``"once"``
    (``r_max``) or a number. ``r_min`` and ``r_max`` are the extreme rewards of the model's
    possible transitions.

    Raises:
        ValueError: for another ``v_max``, naming it.

    Examples:
        >>> import erpo_torchrl
        >>> from erpo_torchrl.envs import tabular_model
        >>> lower, upper = value_bounds(tabular_model("erpo/FrozenLake-L1-v0"))
        >>> lower, round(upper, 6)  # rewards in [0, 1], gamma 0.99
        (0.0, 100.0)
        >>> lower, upper = value_bounds(tabular_model("erpo/CliffWalking-L1-v0"), "once")
        >>> round(lower), upper  # rewards -100 .. -1
        (-10000, -1.0)
    """
    rewards = model.next_rewards[model.next_probs > 0]
    r_min, r_max = float(rewards.min()), float(rewards.max())
    horizon = (1.0 / (1.0 - model.gamma) if model.gamma < 1 else float(model.max_steps))
    lower = r_min * horizon if r_min < 0 else r_min
    if isinstance(v_max, str) and v_max in _V_MAX_WORDS:
        upper = r_max * horizon if (v_max == "discounted" and r_max > 0) else r_max
    elif (isinstance(v_max, (int, float)) and not isinstance(v_max, bool)
          and math.isfinite(v_max)):
        upper = float(v_max)
    else:
        raise ValueError(f"v_max must be 'discounted', 'once' or a finite number, got {v_max!r}.")
    if upper < lower:
        raise ValueError(f"v_max must be at least the lowest return possible ({lower}), got "
                         f"{v_max!r} ({upper}).")
    return lower, upper


class IncrementalPlanner:
    """Optimal Q values of an empirical model that grows pair by pair, kept up to date
    incrementally (asynchronous value iteration, warm-started).

    Every pair starts *unknown*, its Q at ``unknown_value`` (and every state's value with it).
    :meth:`set_pair` gives a pair its model (expected reward, the next states that continue the
    episode with their probabilities, a bonus); its Q is recomputed and a state whose value then
    moves by more than ``tol`` passes the change on to the pairs leading to it, until no value
    moves by more than ``tol``. Q values are clamped to ``[lower, upper]``.

    Args:
        n_states (int): number of states.
        n_actions (int): number of actions.

    Keyword Args:
        gamma (float): the discount.
        unknown_value (float): the Q of a pair with no model.
        lower (float): the lowest Q. upper (float): the highest.
        tol (float): the value changes passed on. Default: 1e-8.

    Examples:
        >>> planner = IncrementalPlanner(2, 1, gamma=0.5, unknown_value=10.0, lower=0.0,
        ...                              upper=10.0)
        >>> planner.set_pair(0, 0, reward=1.0, successors=[(1, 1.0)])  # 0 -> 1, state 1 unknown
        {0}
        >>> planner.q_value(0, 0)  # 1 + 0.5 * 10
        6.0
    """

    def __init__(
        self, n_states: int, n_actions: int, *, gamma: float, unknown_value: float,
        lower: float, upper: float, tol: float = 1e-8,
    ) -> None:
        self.n_states, self.n_actions = n_states, n_actions
        self.gamma, self.lower, self.upper, self.tol = float(gamma), float(lower), float(upper), tol
        self.unknown_value = float(unknown_value)
        pairs = n_states * n_actions
        self.q = [self.unknown_value] * pairs  # flat [s * n_actions + a]
        self.v = [self.unknown_value] * n_states  # the value last passed on; max_a q within tol
        self._known = [False] * pairs
        self._reward = [0.0] * pairs  # expected reward plus bonus
        self._successors: list[tuple[tuple[int, float], ...]] = [()] * pairs
        # the pairs with a continuing transition into each state (a dict: insertion order)
        self._predecessors: list[dict[int, None]] = [{} for _ in range(n_states)]
        self.backups = 0  # Q recomputations, all replans together

    def q_value(self, state: int, action: int) -> float:
        """The current ``Q(state, action)``."""
        return self.q[state * self.n_actions + action]

    def q_table(self) -> torch.Tensor:
        """``[S, A]`` the current Q values (float64)."""
        return torch.tensor(self.q, dtype=torch.float64).reshape(self.n_states, self.n_actions)

    def planned_model(self, state: int, action: int) -> tuple[bool, float, list[tuple[int, float]]]:
        """``(known, reward plus bonus, [(next state, probability)])``: the model of the pair
        the planner plans with."""
        i = state * self.n_actions + action
        return self._known[i], self._reward[i], list(self._successors[i])

    def set_pair(self, state: int, action: int, *, reward: float,
                 successors: list[tuple[int, float]], bonus: float = 0.0) -> set[int]:
        """Gives ``(state, action)`` its model and replans; returns the states whose Q row
        changed.

        Args:
            state, action: the pair.
            reward: its expected reward.
            successors: ``[(next_state, probability)]`` of its transitions that do not end the
                episode (the terminating ones add their reward only).
            bonus: added to its Q (MBIE-EB's exploration bonus).
        """
        i = state * self.n_actions + action
        new = tuple((int(s), float(p)) for s, p in successors if p > 0)
        for s, _ in self._successors[i]:
            self._predecessors[s].pop(i, None)
        for s, _ in new:
            self._predecessors[s][i] = None
        self._known[i] = True
        self._reward[i] = float(reward) + float(bonus)
        self._successors[i] = new
        return self._propagate(i)

    def _q(self, i: int) -> float:
        v = self.v
        successors = self._successors[i]
        if len(successors) == 1:
            s, p = successors[0]
            q = self._reward[i] + self.gamma * p * v[s]
        else:
            q = self._reward[i] + self.gamma * sum(p * v[s] for s, p in successors)
        return min(max(q, self.lower), self.upper)

    def _propagate(self, i: int) -> set[int]:
        q, v, A, tol, predecessors = self.q, self.v, self.n_actions, self.tol, self._predecessors
        gamma, lower, upper = self.gamma, self.lower, self.upper
        rewards, successors_of = self._reward, self._successors
        q[i] = self._q(i)
        backups = 1
        budget = self.budget
        first = i // A
        touched = {first}
        queue, queued = deque([first]), {first}
        updates: dict[int, int] = {}
        while queue:
            s = queue.popleft()
            queued.discard(s)
            best = max(q[s * A:(s + 1) * A])
            if abs(best - v[s]) <= tol:
                continue
            count = updates[s] = updates.get(s, 0) + 1
            if count > self.REVISITS or backups > budget:
                # a value moving again and again: a geometric convergence (a cycle of the
                # greedy policy, stochastic transitions), solved instead of swept
                self.backups += backups
                self._policy_iteration()
                return set(range(self.n_states))
            v[s] = best
            for j in predecessors[s]:
                successors = successors_of[j]
                if len(successors) == 1:
                    value = rewards[j] + gamma * successors[0][1] * v[successors[0][0]]
                else:
                    value = rewards[j] + gamma * sum(p * v[t] for t, p in successors)
                value = lower if value < lower else (upper if value > upper else value)
                old, q[j] = q[j], value
                backups += 1
                sj = j // A
                touched.add(sj)
                # the value of sj can only move if j was (near) its best or now passes it
                vj = v[sj]
                if (old >= vj - tol or value > vj + tol) and sj not in queued:
                    queued.add(sj)
                    queue.append(sj)
        self.backups += backups
        return touched

    #: how often one replan may move the value of one state before it turns to
    #: :meth:`_policy_iteration`
    REVISITS = 4

    @property
    def budget(self) -> int:
        """The Q recomputations one replan may make before it turns to
        :meth:`_policy_iteration`."""
        return 2 * self.n_states * self.n_actions + 1000

    def _policy_iteration(self, max_iterations: int = 100) -> None:
        """Policy iteration from the current values (the greedy policy of the current Q),
        each policy evaluated exactly by a sparse linear solve: where values converge
        geometrically (a cycle of the greedy policy, stochastic transitions), a few solves
        instead of hundreds of sweeps. A pair whose Q is clamped counts as the constant it is
        clamped to."""
        import scipy.sparse as sparse
        from scipy.sparse.linalg import spsolve

        S, A, gamma = self.n_states, self.n_actions, self.gamma
        rows, cols, probs = [], [], []
        for i, successors in enumerate(self._successors):
            for s, p in successors:
                rows.append(i)
                cols.append(s)
                probs.append(p)
        P = sparse.csr_matrix((probs, (rows, cols)), shape=(S * A, S))
        known = np.array(self._known)
        reward = np.array(self._reward)
        states = np.arange(S)
        v = np.array(self.v)
        policy = None
        for _ in range(max_iterations):
            raw = reward + gamma * (P @ v)
            q = np.where(known, np.clip(raw, self.lower, self.upper), self.unknown_value)
            table = q.reshape(S, A)
            best = table.argmax(-1)
            if policy is not None:  # keep the current action where it ties: no flapping
                current = table[states, policy]
                best = np.where(current >= table.max(-1) - self.tol, policy, best)
            chosen = states * A + best
            # where the chosen pair is unknown or clamped, its Q is a constant
            constant = ~known[chosen] | (raw[chosen] > self.upper) | (raw[chosen] < self.lower)
            if policy is not None and np.array_equal(best, policy) and np.array_equal(
                    constant, previous_constant):
                break
            policy, previous_constant = best, constant
            moving = np.where(constant, 0.0, 1.0)
            P_pi = sparse.diags(moving) @ P[chosen]
            rhs = np.where(constant, q[chosen], reward[chosen])
            v = spsolve((sparse.identity(S, format="csr") - gamma * P_pi).tocsc(), rhs)
        self.q = q.tolist()
        self.v = table.max(-1).tolist()

