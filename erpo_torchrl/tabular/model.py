"""Exact tabular models of finite MDPs: construction, value iteration and policy evaluation.

Every environment of this project is a finite MDP whose model can be written down exactly. The
model is what every reported number is measured against: the optimal value ``V*`` of a level and
the exact expected return of any tabular policy on it.

Episodes in the real environments are capped at ``max_steps`` (a ``TimeLimit``), so returns here
are finite-horizon discounted returns over at most ``max_steps`` steps: the quantity the
environment actually pays out. Where the cap is never binding (deterministic levels whose paths are
much shorter than the cap), this equals the infinite-horizon value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
    "TabularModel",
    "ValueIterationResult",
    "evaluate_policy",
    "greedy_policy",
    "value_iteration",
]


@dataclass(frozen=True)
class TabularModel:
    """A finite MDP as dense tensors.

    Attributes:
        transitions: ``[S, A, S]`` probabilities ``P(s' | s, a)``; each ``[s, a]`` row sums to 1.
        rewards: ``[S, A, S]`` reward paid on the transition ``(s, a, s')``.
        terminated: ``[S, A, S]`` bool, whether the transition ``(s, a, s')`` ends the episode.
        start: ``[S]`` start-state distribution.
        gamma: discount factor in ``(0, 1]``.
        max_steps: the episode cap (truncation) of the environment, or ``None`` if uncapped.
    """

    transitions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    start: torch.Tensor
    gamma: float
    max_steps: int | None = None

    def __post_init__(self) -> None:
        P = self.transitions
        if P.ndim != 3 or P.shape[0] != P.shape[2]:
            raise ValueError(f"transitions must have shape [S, A, S], got {tuple(P.shape)}.")
        for name in ("rewards", "terminated"):
            if getattr(self, name).shape != P.shape:
                raise ValueError(
                    f"{name} must have the shape of transitions {tuple(P.shape)}, "
                    f"got {tuple(getattr(self, name).shape)}."
                )
        if self.start.shape != (P.shape[0],):
            raise ValueError(f"start must have shape [{P.shape[0]}], got {tuple(self.start.shape)}.")
        if not torch.allclose(P.sum(-1), torch.ones((), dtype=P.dtype), atol=1e-6):
            raise ValueError("every transitions[s, a] row must sum to 1.")
        if not (0.0 < self.gamma <= 1.0):
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}.")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer or None, got {self.max_steps}.")
        if self.gamma == 1.0 and self.max_steps is None:
            raise ValueError("gamma = 1 needs a finite max_steps for returns to be defined.")

    @property
    def n_states(self) -> int:
        return self.transitions.shape[0]

    @property
    def n_actions(self) -> int:
        return self.transitions.shape[1]

    @classmethod
    def from_toy_text(
        cls, env, *, gamma: float, max_steps: int | None = None
    ) -> TabularModel:
        """Builds the model of a gymnasium toy-text env from its ``P`` table.

        Args:
            env: a gymnasium env (wrapped or not) whose ``unwrapped`` has ``P``
                (``P[s][a] = [(prob, next_state, reward, terminated), ...]``) and
                ``initial_state_distrib``.
            gamma: the discount factor of the returns.
            max_steps: the episode cap; defaults to the env's ``TimeLimit`` if it has one.

        Examples:
            >>> import gymnasium as gym
            >>> from erpo_torchrl.tabular import TabularModel
            >>> model = TabularModel.from_toy_text(gym.make("FrozenLake-v1"), gamma=0.99)
            >>> model.n_states, model.n_actions, model.max_steps
            (16, 4, 100)
        """
        base = env.unwrapped
        if not hasattr(base, "P"):
            raise TypeError(f"{type(base).__name__} has no tabular model P: not a toy-text env.")
        n_states, n_actions = base.observation_space.n, base.action_space.n
        P = torch.zeros(n_states, n_actions, n_states, dtype=torch.float64)
        R = torch.zeros_like(P)
        T = torch.zeros_like(P, dtype=torch.bool)
        for s, by_action in base.P.items():
            for a, outcomes in by_action.items():
                for prob, s_next, reward, done in outcomes:
                    if prob == 0:
                        continue
                    P[s, a, s_next] += prob
                    R[s, a, s_next] = reward
                    T[s, a, s_next] = bool(done)
        if max_steps is None and env.spec is not None:
            max_steps = env.spec.max_episode_steps
        start = torch.as_tensor(base.initial_state_distrib, dtype=torch.float64)
        return cls(P, R, T, start / start.sum(), float(gamma), max_steps)

    def expected_rewards(self) -> torch.Tensor:
        """``[S, A]`` expected immediate reward (computed once: the model is immutable; do
        not write into the tensor returned)."""
        return self._derived("expected_rewards", lambda: (self.transitions * self.rewards).sum(-1))

    def continuation(self) -> torch.Tensor:
        """``[S, A, S]`` probability of moving to ``s'`` without the episode ending (computed
        once, as :meth:`expected_rewards`)."""
        return self._derived("continuation", lambda: self.transitions * (~self.terminated))

    def _derived(self, name: str, compute) -> torch.Tensor:
        # every exact evaluation reads both; a frozen dataclass keeps them in its __dict__
        cache = self.__dict__.setdefault("_derived_cache", {})
        if name not in cache:
            cache[name] = compute()
        return cache[name]


@dataclass(frozen=True)
class ValueIterationResult:
    """Output of :func:`value_iteration`.

    Attributes:
        values: ``[S]`` optimal values ``V*`` (with ``steps_to_go = max_steps``).
        q_values: ``[S, A]`` optimal action values ``Q*``.
        policy: ``[S, A]`` a deterministic optimal policy (one-hot rows; lowest index on ties).
        optimal_return: ``V*`` averaged over the start distribution.
        iterations: Bellman backups performed.
    """

    values: torch.Tensor
    q_values: torch.Tensor
    policy: torch.Tensor
    optimal_return: float
    iterations: int


def _horizon(model: TabularModel, horizon: int | None) -> int | None:
    return model.max_steps if horizon is None else horizon


def value_iteration(
    model: TabularModel, *, horizon: int | None = None, tol: float = 1e-12
) -> ValueIterationResult:
    """Optimal values and an optimal policy of a tabular model.

    Runs Bellman optimality backups ``V <- max_a sum_s' P (r + gamma (1 - done) V)``, at most
    ``horizon`` times (the episode cap by default), stopping early once a backup changes no value
    by more than ``tol`` (from then on every further backup is the identity).

    Examples:
        >>> import gymnasium as gym
        >>> from erpo_torchrl.tabular import TabularModel, value_iteration
        >>> model = TabularModel.from_toy_text(
        ...     gym.make("FrozenLake-v1", is_slippery=False), gamma=0.99)
        >>> round(value_iteration(model).optimal_return, 6)  # six steps to the goal
        0.95099
    """
    horizon = _horizon(model, horizon)
    r = model.expected_rewards()
    cont = model.continuation()
    V = torch.zeros(model.n_states, dtype=model.transitions.dtype)
    Q = r.clone()
    limit = horizon if horizon is not None else 1_000_000
    it = 0
    while it < limit:
        Q = r + model.gamma * cont @ V
        V_next = Q.max(-1).values
        it += 1
        delta = (V_next - V).abs().max().item()
        V = V_next
        if delta <= tol:
            break
    policy = greedy_policy(Q)
    return ValueIterationResult(V, Q, policy, float(model.start @ V), it)


def greedy_policy(table: torch.Tensor) -> torch.Tensor:
    """One-hot ``[S, A]`` policy taking the argmax of each row (lowest index on ties)."""
    return torch.nn.functional.one_hot(table.argmax(-1), table.shape[-1]).to(table.dtype)


def evaluate_policy(
    model: TabularModel,
    policy: torch.Tensor,
    *,
    horizon: int | None = None,
    tol: float = 1e-12,
) -> float:
    """Exact expected discounted return of a stationary tabular policy from the start distribution.

    Args:
        model: the MDP.
        policy: ``[S, A]`` action probabilities (rows are normalised here; any float dtype).
        horizon: steps of the episode; the model's cap by default.
        tol: backups stop early once no value changes by more than this.

    Examples:
        >>> import gymnasium as gym
        >>> from erpo_torchrl.tabular import TabularModel, evaluate_policy, value_iteration
        >>> model = TabularModel.from_toy_text(
        ...     gym.make("FrozenLake-v1", is_slippery=False), gamma=0.99)
        >>> vi = value_iteration(model)
        >>> abs(evaluate_policy(model, vi.policy) - vi.optimal_return) < 1e-12
        True
    """
    if policy.shape != (model.n_states, model.n_actions):
        raise ValueError(
            f"policy must have shape [{model.n_states}, {model.n_actions}], "
            f"got {tuple(policy.shape)}."
        )
    pi = policy.to(model.transitions.dtype)
    pi = pi / pi.sum(-1, keepdim=True)
    r_pi = (pi * model.expected_rewards()).sum(-1)
    P_pi = torch.einsum("sa,sat->st", pi, model.continuation())
    horizon = _horizon(model, horizon)
    limit = horizon if horizon is not None else 1_000_000
    # On small models a backup costs little more than its call: there, the backups go
    # _BLOCK at a time, V <- b + M V with M = (gamma P)^_BLOCK and b the return of _BLOCK
    # steps, built by squaring (the squarings cost S^3 each: small models only, and horizons of
    # a block or more).
    block = _BLOCK if model.n_states <= _BLOCK_MAX_STATES and limit >= _BLOCK else 1
    M, b = model.gamma * P_pi, r_pi
    for _ in range(block.bit_length() - 1):
        b = torch.addmv(b, M, b)
        M = M @ M
    V = torch.zeros(model.n_states, dtype=pi.dtype)
    backups = 0
    while backups < limit:
        if limit - backups < block:  # the last backups, one at a time
            M, b, block = model.gamma * P_pi, r_pi, 1
        V_next = torch.addmv(b, M, V)
        backups += block
        # the change is read every few backups only: reading it costs as much as a backup, and
        # a backup past convergence changes nothing
        if backups % _CHECK_EVERY == 0 and (V_next - V).abs().max().item() <= tol:
            V = V_next
            break
        V = V_next
    return float(model.start @ V)


# backups between two convergence checks of evaluate_policy
_CHECK_EVERY = 8
# backups per step of evaluate_policy (a power of two dividing _CHECK_EVERY), on models of at
# most _BLOCK_MAX_STATES states (faster on the FrozenLake and CliffWalking levels; a 500-state
# Taxi table would cost more in squarings than it saves: docs/performance.md)
_BLOCK = 8
_BLOCK_MAX_STATES = 128
