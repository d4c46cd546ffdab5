"""Exact tabular models of finite MDPs: construction and value iteration (exact policy evaluation
is :mod:`erpo_torchrl.tabular.policy_evaluation`).

Every environment of this project is a finite MDP whose model can be written down exactly. The
model is what every reported number is measured against: the optimal value ``V*`` of a level and
the exact expected return of any tabular policy on it.

A model is stored as successor lists: for each pair ``(s, a)`` its ``K`` possible next states
with their probabilities, rewards and end flags (``[S, A, K]`` tensors), so its memory and the
cost of a backup grow as ``S * A * K`` and not as ``S^2``. The dense ``[S, A, S]`` views
(:attr:`TabularModel.transitions` and the others) are built on demand, for small models only.

Episodes in the real environments are capped at ``max_steps`` (a ``TimeLimit``), so returns here
are finite-horizon discounted returns over at most ``max_steps`` steps: the quantity the
environment actually pays out. Where the cap is never binding (deterministic levels whose paths are
much shorter than the cap), this equals the infinite-horizon value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from erpo_torchrl.memory_budget import check_model_size

__all__ = [
    "TabularModel",
    "ValueIterationResult",
    "greedy_policy",
    "value_iteration",
]


# models of at most this many states order tied successors as torch.topk does on their dense
# [S]-wide rows, as every model of this project was built before models were sparse (the order
# decides only which uniform draw lands on which of two equally likely outcomes, so seeded runs
# stay what they were); larger ones order them by next state
_DENSE_ORDER_MAX_STATES = 2_500
# the dense views are built only up to this many [S, A, S] entries (about 0.3 GB with the three)
_DENSE_VIEW_MAX_ENTRIES = 25_000_000


@dataclass(frozen=True)
class TabularModel:
    """A finite MDP as successor lists: each pair's possible next states, most probable first.

    Build one with :meth:`from_toy_text` (a gymnasium env's ``P``), :meth:`from_dense`
    (``[S, A, S]`` tensors) or directly from the four ``[S, A, K]`` tensors; ``K`` is the most
    successors any pair has, and a pair with fewer is padded with probability 0.

    Attributes:
        next_states: ``[S, A, K]`` int64, the possible next states of each pair.
        next_probs: ``[S, A, K]`` float, their probabilities; each ``[s, a]`` row sums to 1.
        next_rewards: ``[S, A, K]`` the reward paid on each transition.
        next_terminated: ``[S, A, K]`` bool, whether the transition ends the episode.
        start: ``[S]`` start-state distribution.
        gamma: discount factor in ``(0, 1]``.
        max_steps: the episode cap (truncation) of the environment, or ``None`` if uncapped.
    """

    next_states: torch.Tensor
    next_probs: torch.Tensor
    next_rewards: torch.Tensor
    next_terminated: torch.Tensor
    start: torch.Tensor
    gamma: float
    max_steps: int | None = None

    def __post_init__(self) -> None:
        index = self.next_states
        if index.ndim != 3:
            raise ValueError(f"next_states must have shape [S, A, K], got {tuple(index.shape)}.")
        if index.dtype != torch.int64:
            hint = (" (dense [S, A, S] probabilities, rewards and end flags: build the model "
                    "with TabularModel.from_dense)" if index.is_floating_point() else "")
            raise ValueError(f"next_states must be int64, got {index.dtype}{hint}.")
        for name in ("next_probs", "next_rewards", "next_terminated"):
            if getattr(self, name).shape != index.shape:
                raise ValueError(
                    f"{name} must have the shape of next_states {tuple(index.shape)}, "
                    f"got {tuple(getattr(self, name).shape)}."
                )
        S = index.shape[0]
        if self.start.shape != (S,):
            raise ValueError(f"start must have shape [{S}], got {tuple(self.start.shape)}.")
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= S):
            raise ValueError(f"every next state must be in 0..{S - 1}, got "
                             f"{int(index.min())}..{int(index.max())}.")
        if bool((self.next_probs < 0).any()):
            raise ValueError("every probability must be at least 0.")
        P = self.next_probs
        if not torch.allclose(P.sum(-1), torch.ones((), dtype=P.dtype), atol=1e-6):
            raise ValueError("every transition row (the probabilities of a pair) must sum to 1.")
        if not (0.0 < self.gamma <= 1.0):
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}.")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer or None, got {self.max_steps}.")
        if self.gamma == 1.0 and self.max_steps is None:
            raise ValueError("gamma = 1 needs a finite max_steps for returns to be defined.")

    @property
    def n_states(self) -> int:
        return self.next_states.shape[0]

    @property
    def n_actions(self) -> int:
        return self.next_states.shape[1]

    @property
    def n_successors(self) -> int:
        """``K``: the most next states any pair has."""
        return self.next_states.shape[2]

    @classmethod
    def from_dense(cls, transitions: torch.Tensor, rewards: torch.Tensor,
                   terminated: torch.Tensor, start: torch.Tensor, gamma: float,
                   max_steps: int | None = None) -> TabularModel:
        """The model of dense ``[S, A, S]`` tensors: ``P(s' | s, a)``, the reward and the end
        flag of each transition (entries where ``P`` is 0 are dropped).

        Examples:
            >>> import torch
            >>> P = torch.tensor([[[0.0, 1.0]], [[0.0, 1.0]]], dtype=torch.float64)
            >>> R = torch.ones_like(P)
            >>> model = TabularModel.from_dense(P, R, P > 0, torch.tensor([1.0, 0.0]), 0.9)
            >>> model.next_states.tolist(), model.n_successors
            ([[[1]], [[1]]], 1)
        """
        P = transitions
        if P.ndim != 3 or P.shape[0] != P.shape[2]:
            raise ValueError(f"transitions must have shape [S, A, S], got {tuple(P.shape)}.")
        for name, tensor in (("rewards", rewards), ("terminated", terminated)):
            if tensor.shape != P.shape:
                raise ValueError(f"{name} must have the shape of transitions {tuple(P.shape)}, "
                                 f"got {tuple(tensor.shape)}.")
        k = max(int((P > 0).sum(-1).max()), 1) if P.numel() else 1
        probs, index = P.topk(k, dim=-1, sorted=True)  # most probable first, as every model
        real = probs > 0
        return cls(index, probs, torch.where(real, rewards.gather(-1, index), 0.0).to(P.dtype),
                   terminated.bool().gather(-1, index) & real, start, gamma, max_steps)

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

        Raises:
            ModelTooLarge: the model would exceed the memory budget (:func:`check_model_size`).

        Examples:
            >>> import gymnasium as gym
            >>> from erpo_torchrl.tabular import TabularModel
            >>> model = TabularModel.from_toy_text(gym.make("FrozenLake-v1"), gamma=0.99)
            >>> model.n_states, model.n_actions, model.n_successors, model.max_steps
            (16, 4, 3, 100)
        """
        base = env.unwrapped
        if not hasattr(base, "P"):
            raise TypeError(f"{type(base).__name__} has no tabular model P: not a toy-text env.")
        n_states, n_actions = int(base.observation_space.n), int(base.action_space.n)
        # each pair's outcomes, a next state listed twice counted once (its probabilities
        # added, the last reward and end flag kept, as a dense table written entry by entry),
        # gathered into flat lists: position k of pair s * A + a, next state, prob, reward, end
        pairs, slots, columns = [], [], ([], [], [], [])
        width = 1
        for s, by_action in base.P.items():
            for a, outcomes in by_action.items():
                row = {}
                for prob, s_next, reward, done in outcomes:
                    if prob != 0:
                        old = row.get(s_next)
                        row[s_next] = (prob if old is None else old[0] + prob, reward, done)
                width = max(width, len(row))
                pair = s * n_actions + a
                for k, (s_next, (prob, reward, done)) in enumerate(sorted(row.items())):
                    pairs.append(pair)
                    slots.append(k)
                    for column, value in zip(columns, (s_next, prob, reward, bool(done))):
                        column.append(value)
        check_model_size(n_states, n_actions, width, what=f"{type(base).__name__}")
        position = torch.tensor(pairs, dtype=torch.int64) * width + torch.tensor(slots)
        size = n_states * n_actions * width
        index, probs, rewards, ends = (
            torch.zeros(size, dtype=dtype).index_put_((position,), torch.tensor(column, dtype=dtype))
            .view(n_states, n_actions, width)
            for column, dtype in zip(columns, (torch.int64, torch.float64, torch.float64,
                                               torch.bool)))
        if max_steps is None and env.spec is not None:
            max_steps = env.spec.max_episode_steps
        start = torch.as_tensor(base.initial_state_distrib, dtype=torch.float64)
        return cls.from_successors(index, probs, rewards, ends, start / start.sum(),
                                   float(gamma), max_steps)

    @classmethod
    def from_successors(cls, next_states: torch.Tensor, next_probs: torch.Tensor,
                        next_rewards: torch.Tensor, next_terminated: torch.Tensor,
                        start: torch.Tensor, gamma: float,
                        max_steps: int | None = None) -> TabularModel:
        """The model of successor lists in any order (``[S, A, K]`` each, padded with
        probability 0), each pair's successors put most probable first as every model has
        them (what the batched env draws from; ties in a fixed order).

        Examples:
            >>> import torch
            >>> model = TabularModel.from_successors(
            ...     torch.tensor([[[0, 1]]]).expand(2, 1, 2), torch.tensor([[[0.25, 0.75]]] * 2),
            ...     torch.zeros(2, 1, 2), torch.zeros(2, 1, 2, dtype=torch.bool),
            ...     torch.tensor([1.0, 0.0]), 0.9)
            >>> model.next_states[0].tolist(), model.next_probs[0].tolist()
            ([[1, 0]], [[0.75, 0.25]])
        """
        ordered = _most_probable_first(next_states, next_probs, next_rewards, next_terminated)
        return cls(*ordered, start, gamma, max_steps)

    def most_likely_successor(self, state: int, action: int) -> int:
        """The position ``k`` of the most likely next state of ``(state, action)`` (the lowest
        next state among equally likely ones)."""
        probs = self.next_probs[state, action]
        likeliest = probs == probs.max()
        return int(torch.where(likeliest, self.next_states[state, action],
                               self.n_states).argmin())

    def expected_rewards(self) -> torch.Tensor:
        """``[S, A]`` expected immediate reward (computed once: the model is immutable; do
        not write into the tensor returned)."""
        if self._dense_backups():
            return self._derived("expected_rewards",
                                 lambda: (self.transitions * self.rewards).sum(-1))
        return self._derived("expected_rewards",
                             lambda: (self.next_probs * self.next_rewards).sum(-1))

    def continuation_weights(self) -> torch.Tensor:
        """``[S, A, K]`` probability of each successor times whether the episode goes on
        (computed once, as :meth:`expected_rewards`)."""
        return self._derived("continuation_weights",
                             lambda: self.next_probs * ~self.next_terminated)

    def continuation(self) -> torch.Tensor:
        """``[S, A, S]`` probability of moving to ``s'`` without the episode ending (dense:
        small models only; computed once, as :meth:`expected_rewards`)."""
        return self._derived("continuation", lambda: self.transitions * (~self.terminated))

    def discounted_next(self, values: torch.Tensor) -> torch.Tensor:
        """``[S, A]``: ``gamma sum_s' P(s' | s, a) (1 - done) values[s']``, the discounted value
        of going on, for ``values`` ``[S]`` (dense on small models, successor lists otherwise)."""
        if self._dense_backups():
            return self._derived("discounted_continuation",
                                 lambda: self.gamma * self.continuation()) @ values
        weights = self._derived("discounted_weights",
                                lambda: self.gamma * self.continuation_weights())
        return (weights * values[self.next_states]).sum(-1)

    def _dense_backups(self) -> bool:
        # a dense backup costs S^2 A; on the smallest models it is also the faster one, and
        # there it gives the numbers every model gave before models were sparse
        return self.n_states <= DENSE_BACKUP_MAX_STATES

    @property
    def transitions(self) -> torch.Tensor:
        """``[S, A, S]`` probabilities ``P(s' | s, a)`` (dense: small models only)."""
        return self._dense("transitions", self.next_probs)

    @property
    def rewards(self) -> torch.Tensor:
        """``[S, A, S]`` reward paid on the transition ``(s, a, s')`` (dense: small models)."""
        return self._dense("rewards", self.next_rewards)

    @property
    def terminated(self) -> torch.Tensor:
        """``[S, A, S]`` bool, whether ``(s, a, s')`` ends the episode (dense: small models)."""
        return self._dense("terminated", self.next_terminated)

    def _dense(self, name: str, values: torch.Tensor) -> torch.Tensor:
        S, A = self.n_states, self.n_actions
        if S * A * S > _DENSE_VIEW_MAX_ENTRIES:
            raise ValueError(
                f"the dense view {name} of a model of {S} states would have {S * A * S} entries "
                f"(at most {_DENSE_VIEW_MAX_ENTRIES}); read the successor lists next_states, "
                "next_probs, next_rewards and next_terminated instead.")

        def build():
            dense = torch.zeros(S, A, S, dtype=values.dtype, device=values.device)
            real = self.next_probs > 0  # padding would overwrite a real entry's value
            return dense.index_put_(self._dense_index(real), values[real])
        return self._derived(name, build)

    def _dense_index(self, real: torch.Tensor) -> tuple[torch.Tensor, ...]:
        s, a, _ = real.nonzero(as_tuple=True)
        return s, a, self.next_states[real]

    def _derived(self, name: str, compute) -> torch.Tensor:
        # every exact evaluation reads them; a frozen dataclass keeps them in its __dict__
        cache = self.__dict__.setdefault("_derived_cache", {})
        if name not in cache:
            cache[name] = compute()
        return cache[name]


def _most_probable_first(index, probs, rewards, ends):
    """Each pair's successors sorted most probable first, padding last: ties as ``torch.topk``
    orders them on the pair's dense row for models of at most ``_DENSE_ORDER_MAX_STATES``
    states (dense rows built a block at a time), by next state for larger ones."""
    S, A, K = index.shape
    if S > _DENSE_ORDER_MAX_STATES:
        by_state = torch.sort(index, dim=-1, stable=True).indices
        order = by_state.gather(-1, torch.sort(-probs.gather(-1, by_state), dim=-1,
                                               stable=True).indices)
        return tuple(t.gather(-1, order) for t in (index, probs, rewards, ends))
    out = [torch.empty(S * A, K, dtype=t.dtype) for t in (index, probs, rewards, ends)]
    flat = [t.reshape(S * A, K) for t in (index, probs, rewards, ends)]
    block = max(1, _DENSE_VIEW_MAX_ENTRIES // (10 * S))
    for first in range(0, S * A, block):
        rows = slice(first, first + block)
        n = flat[0][rows].shape[0]
        real = flat[1][rows] > 0
        row, successor = real.nonzero(as_tuple=True)[0], flat[0][rows][real]
        dense = [torch.zeros(n, S, dtype=t.dtype).index_put_((row, successor), t[rows][real])
                 for t in flat[1:]]
        top, order = dense[0].topk(K, dim=-1, sorted=True)
        kept = top > 0
        out[0][rows], out[1][rows] = order, top
        out[2][rows] = torch.where(kept, dense[1].gather(-1, order), 0.0)
        out[3][rows] = dense[2].gather(-1, order) & kept
    return tuple(t.view(S, A, K) for t in out)


#: models of at most this many states back up on dense [S, A, S] tensors, there the faster ones
#: (scripts/dense_vs_sparse.py times both)
DENSE_BACKUP_MAX_STATES = 256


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
    limit = horizon if horizon is not None else 1_000_000
    if not model._dense_backups():
        V, Q, it = _value_iteration_sparse(model, limit, tol)
        return ValueIterationResult(V, Q, greedy_policy(Q), float(model.start @ V), it)
    r = model.expected_rewards()
    V = torch.zeros(model.n_states, dtype=model.next_probs.dtype, device=r.device)
    Q = r.clone()
    it = 0
    while it < limit:
        Q = r + model.discounted_next(V)
        V_next = Q.max(-1).values
        it += 1
        delta = (V_next - V).abs().max().item()
        V = V_next
        if delta <= tol:
            break
    policy = greedy_policy(Q)
    return ValueIterationResult(V, Q, policy, float(model.start @ V), it)


def _value_iteration_sparse(model: TabularModel, limit: int,
                            tol: float) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The backups of :func:`value_iteration` on the successor lists, each only on the states
    with a successor whose value the last one changed: a state whose successors kept their
    values would compute what it holds, to the bit (same inputs, same operations), so the
    values, the number of backups and the stopping rule are those of full backups, at a cost
    in proportion to the values that change (a wave from the goal on a deterministic map)."""
    r = model.expected_rewards()
    weights = model.gamma * model.continuation_weights()
    successors = model.next_states
    predecessors, first = _predecessors(successors, weights > 0)
    V = torch.zeros(model.n_states, dtype=model.next_probs.dtype, device=r.device)
    Q = r.clone()
    everyone = active = torch.arange(model.n_states, device=r.device)
    it = 0
    while it < limit:
        full = active is everyone  # then no gathers: the same numbers, sooner
        q = (r + (weights * V[successors]).sum(-1) if full
             else r[active] + (weights[active] * V[successors[active]]).sum(-1))
        new = q.max(-1).values
        old = V if full else V[active]
        moved = new != old
        it += 1
        delta = (new - old).abs().max().item() if active.numel() else 0.0
        if full:
            Q, V = q, new
        else:
            Q[active], V[active] = q, new
        if delta <= tol:
            break
        changed = active[moved]
        if changed.numel() * 8 > model.n_states:  # a wide wave: a full backup costs less
            active = everyone
            continue
        # the states leading to a changed one: predecessors[first[t]:first[t + 1]] for each
        counts = first[changed + 1] - first[changed]
        starts = torch.repeat_interleave(first[changed] - counts.cumsum(0) + counts, counts)
        active = predecessors[starts + torch.arange(int(counts.sum()), device=r.device)].unique()
    return V, Q, it


def _predecessors(successors: torch.Tensor,
                  possible: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(predecessors, first)``: the states with a ``possible`` move into each state ``t``
    (``predecessors[first[t]:first[t + 1]]``, with repeats), from ``[S, A, K]`` successors."""
    S = successors.shape[0]
    source = torch.arange(S, device=successors.device).view(S, 1, 1).expand_as(successors)
    target, source = successors[possible], source[possible]
    order = target.argsort(stable=True)
    first = torch.zeros(S + 1, dtype=torch.int64, device=successors.device)
    first[1:] = torch.bincount(target, minlength=S).cumsum(0)
    return source[order], first


def greedy_policy(table: torch.Tensor) -> torch.Tensor:
    """One-hot ``[S, A]`` policy taking the argmax of each row (lowest index on ties)."""
    return torch.nn.functional.one_hot(table.argmax(-1), table.shape[-1]).to(table.dtype)
