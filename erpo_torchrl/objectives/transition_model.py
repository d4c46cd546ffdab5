"""The fitness of ERPO's ``credit="model"``: action values of the training policy, estimated on an
empirical model of every transition seen so far.

The paper's fitness of a pair ``(s, a)`` is the mean return of the batch's episodes that contain
it: a Monte-Carlo estimate of how well the population does after playing ``a`` in ``s``. The same
quantity, ``Q^pi(s, a)`` of the policy ``pi`` being played, can be estimated with much less
variance from the transitions themselves: count every observed ``(s, a, s')``, average its rewards
and how often it ended the episode, and evaluate ``pi`` on that empirical model (a few sweeps of
the Bellman expectation backup per update, started from the last update's values). Every batch is
reused, credit reaches a pair through the values of the states after it instead of a whole
episode's luck, and an episode need not end for its steps to count.

Pairs never tried have no estimate: they take the value ``V(s)`` of their state (no selection
pressure either way); a state never acted from is worth 0.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

__all__ = ["TransitionModel"]


class TransitionModel(nn.Module):
    """Running counts of observed transitions of a finite MDP, and policy evaluation on them.

    The distinct transitions ``(s, a, s')`` are kept as sorted keys ``(s * A + a) * S + s'``
    with their count, the sum of their rewards and the number of times they ended the episode
    (``terminated``, not a time-limit truncation: a truncated step's successor is bootstrapped).
    Everything is a buffer, so a checkpoint carries the model.

    Args:
        n_states (int): number of states ``S``.
        n_actions (int): number of actions ``A``.

    Examples:
        >>> import torch
        >>> from erpo_torchrl.objectives.transition_model import TransitionModel
        >>> model = TransitionModel(2, 2)
        >>> model.add(states=torch.tensor([0, 0]), actions=torch.tensor([0, 1]),
        ...           rewards=torch.tensor([0.0, 1.0]), next_states=torch.tensor([0, 1]),
        ...           terminated=torch.tensor([False, True]))  # distinct transitions new to it
        2
        >>> pi = torch.full((2, 2), 0.5)
        >>> q, known, v = model.action_values(pi, torch.zeros(2), gamma=0.5, sweeps=50)
        >>> [round(x, 4) for x in q[0].tolist()], known[0].tolist()
        ([0.3333, 1.0], [True, True])
    """

    def __init__(self, n_states: int, n_actions: int) -> None:
        super().__init__()
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        for name, dtype in (("keys", torch.long), ("count", torch.float64),
                            ("reward_sum", torch.float64), ("terminal_count", torch.float64)):
            self.register_buffer(name, torch.zeros(0, dtype=dtype))
        self._acted_cache: _ActedModel | None = None  # see _acted: dropped at every change

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the buffers grow with every new transition: take the saved ones' sizes first
        for name in ("keys", "count", "reward_sum", "terminal_count"):
            saved = state_dict.get(prefix + name)
            if saved is not None and saved.shape != getattr(self, name).shape:
                setattr(self, name, torch.empty_like(saved, device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._acted_cache = None

    def _apply(self, fn, *args, **kwargs):
        self._acted_cache = None  # moved or cast: rebuilt from the buffers as they are then
        return super()._apply(fn, *args, **kwargs)

    @property
    def n_transitions(self) -> int:
        """Number of distinct ``(s, a, s')`` observed."""
        return self.keys.numel()

    def state_visits(self) -> torch.Tensor:
        """``[S]`` number of steps taken from each state."""
        visits = torch.zeros(self.n_states, dtype=torch.float64, device=self.keys.device)
        return visits.index_add_(0, self.keys // (self.n_states * self.n_actions), self.count)

    def add(
        self,
        *,
        states: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_states: torch.Tensor,
        terminated: torch.Tensor,
    ) -> int:
        """Counts a batch of transitions (``[M]`` tensors each); returns how many distinct
        ``(s, a, s')`` it added that were never seen before."""
        S, A = self.n_states, self.n_actions
        device = self.keys.device
        new = ((states.long() * A + actions.long()) * S + next_states.long()).to(device)
        keys, inverse = torch.unique(torch.cat([self.keys, new]), return_inverse=True)
        n_old = self.keys.numel()

        def merged(old: torch.Tensor, added: torch.Tensor) -> torch.Tensor:
            out = torch.zeros(keys.numel(), dtype=torch.float64, device=device)
            out.index_add_(0, inverse[:n_old], old)
            return out.index_add_(0, inverse[n_old:], added.to(device, torch.float64))

        ones = torch.ones(new.numel(), dtype=torch.float64, device=device)
        self.count = merged(self.count, ones)
        self.reward_sum = merged(self.reward_sum, rewards.reshape(-1))
        self.terminal_count = merged(self.terminal_count, terminated.reshape(-1).double())
        n_new = keys.numel() - n_old
        self.keys = keys
        self._acted_cache = None
        return n_new

    def pair_tries(self) -> torch.Tensor:
        """``[S * A]`` number of tries of each pair ``s * A + a``."""
        return self._pairs()[2]

    def _pairs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per distinct transition its pair ``s * A + a`` and its successor, and per pair its
        number of tries (``[S * A]``)."""
        S, A = self.n_states, self.n_actions
        pair = self.keys // S
        tries = torch.zeros(S * A, dtype=torch.float64, device=pair.device)
        return pair, self.keys % S, tries.index_add_(0, pair, self.count)

    def _acted(self) -> "_ActedModel":
        """The empirical model on the rows of the states acted from (computed once per change
        of the counts): every per-update computation costs in proportion to those states and
        the transitions seen, not to ``S``."""
        if self._acted_cache is None:
            S, A = self.n_states, self.n_actions
            pair = self.keys // S  # sorted, as the keys
            states = torch.unique_consecutive(pair // A)
            pair_row = torch.searchsorted(states, pair // A) * A + pair % A
            tries = torch.zeros(states.numel() * A, dtype=torch.float64, device=pair.device)
            tries.index_add_(0, pair_row, self.count)
            reward = torch.zeros_like(tries).index_add_(0, pair_row,
                                                        self.reward_sum / tries[pair_row])
            # probability of each successor times the chance of going on, before gamma
            weight = self.count / tries[pair_row] * (1.0 - self.terminal_count / self.count)
            successor = self.keys % S
            if states.numel():
                position = torch.searchsorted(states, successor).clamp_max(states.numel() - 1)
                successor_row = torch.where(states[position] == successor, position, -1)
            else:  # nothing seen yet
                successor_row = torch.full_like(successor, -1)
            self._acted_cache = _ActedModel(states, pair_row, successor, successor_row, weight,
                                            reward, tries, (tries > 0).view(-1, A))
        return self._acted_cache

    def action_values(
        self, pi: torch.Tensor, values: torch.Tensor, *, gamma: float, sweeps: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``Q^pi`` on the empirical model, after ``sweeps`` Bellman expectation backups.

        Args:
            pi: ``[S, A]`` the policy to evaluate.
            values: ``[S]`` the state values to start from (the last update's, or zeros).
            gamma: the discount.
            sweeps: number of backups.

        Returns:
            ``Q`` (``[S, A]``, float64; a pair never tried reads its state's value), the mask of
            pairs tried (``[S, A]``), and the state values ``V`` (``[S]``) that ``Q`` was backed
            up from.
        """
        states, q_c, known_c, v = self.acted_action_values(pi, values, gamma=gamma,
                                                           sweeps=sweeps)
        S, A = self.n_states, self.n_actions
        q = v.unsqueeze(-1).expand(S, A).clone().index_copy_(0, states, q_c)
        known = torch.zeros(S, A, dtype=torch.bool, device=v.device).index_copy_(0, states,
                                                                                 known_c)
        return q, known, v

    def acted_states(self) -> torch.Tensor:
        """``[R]`` the states acted from (a pair of theirs tried), sorted."""
        return self._acted().states

    def acted_tries(self) -> torch.Tensor:
        """``[R, A]`` the tries of each pair of the states acted from (:meth:`acted_states`)."""
        return self._acted().tries.view(-1, self.n_actions)

    def acted_action_values(
        self, pi: torch.Tensor, values: torch.Tensor, *, gamma: float, sweeps: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`action_values` on the rows of the states acted from only (the other rows
        hold no tried pair: each reads its state's value): the states (``[R]``, sorted), their
        ``Q`` and tried pairs (``[R, A]``), and every state's value ``V`` (``[S]``)."""
        A = self.n_actions
        acted = self._acted()
        states, pair_c, successor_c = acted.states, acted.pair_row, acted.successor_row
        weight, reward_c, known_c = gamma * acted.weight, acted.reward, acted.known
        # the backups run on the states acted from only (the others hold no tried pair), in
        # the order full backups would: the same numbers at a cost in proportion to them
        # the policy over the tried actions of each state (untried ones take V(s))
        pi_known = pi.double()[states] * known_c
        mass = pi_known.sum(-1, keepdim=True)
        pi_known = torch.where(mass > 0, pi_known / mass.clamp_min(1e-300), 0.0)
        # a state never acted from is worth the least of the states acted from: the values
        # are those of the known model, and an unexplored state promises nothing there
        successor_values = values.double()[acted.successor]  # the first backup: the values given
        v_c, v_rest = values.double()[states], None
        q_c = reward_c.view(-1, A)
        for _ in range(sweeps):
            q_c = reward_c.clone().index_add_(0, pair_c, weight * successor_values).view(-1, A)
            v_c = (pi_known * q_c).sum(-1)
            if states.numel():
                v_rest = v_c.min()
                successor_values = torch.where(successor_c >= 0, v_c[successor_c.clamp_min(0)],
                                               v_rest)
        if sweeps > 0:  # the values of the backups, the other states at the least of them
            rest = float(v_rest) if v_rest is not None else 0.0
            v = torch.full_like(values, rest, dtype=torch.float64).index_copy_(0, states, v_c)
        else:
            v = values.double().clone()
        return states, torch.where(known_c, q_c, v[states].unsqueeze(-1)), known_c, v

    def standard_errors(self, q: torch.Tensor, values: torch.Tensor, *, gamma: float,
                        acted_rows: bool = False) -> torch.Tensor:
        """``[S, A]`` standard error of each tried pair's value estimate: the spread of its
        one-step targets ``r + gamma * V(s')`` over its observed successors, over the square root
        of its number of tries (0 under deterministic dynamics, whatever the number of tries).
        With ``acted_rows``, ``q`` and the result hold the rows of the states acted from only
        (``[R, A]``, as :meth:`acted_action_values` gives them): the same numbers, at a cost in
        proportion to them."""
        S, A = self.n_states, self.n_actions
        if acted_rows:
            acted = self._acted()
            pair_of, successor, tries = acted.pair_row, acted.successor, acted.tries
            S = acted.states.numel()
        else:
            pair_of, successor, tries = self._pairs()
        # one entry per distinct transition (s, a, s'): its mean one-step target, and its
        # squared deviation from Q(s, a) weighted by how often it was seen, summed per pair
        target = self.reward_sum / self.count
        target = target + gamma * (1.0 - self.terminal_count / self.count) * values.double()[successor]
        deviation = (target - q.reshape(-1)[pair_of]) ** 2 * self.count
        squares = torch.zeros_like(tries).index_add_(0, pair_of, deviation)
        # A pair tried once or twice shows little or no spread even where the dynamics are
        # noisy: its variance is at least the variance pooled over the pairs whose targets do
        # vary (0 where every pair has one successor: deterministic dynamics are never
        # penalised; pairs whose successors are all worth the same, far from any reward so far,
        # would dilute it). Noise grows with the values at stake, so the pooled variance is also
        # taken relative to the square of each pair's value.
        noisy = (tries > 1) & (squares > 0)
        own = squares / (tries - 1).clamp_min(1)  # the sample variance (n - 1 degrees of freedom)
        value2 = q.reshape(-1) ** 2
        if noisy.any():
            dof = (tries[noisy] - 1).sum()
            pooled = squares[noisy].sum() / dof
            # 1e-300: a pair worth exactly 0 contributes its spread without dividing by zero; a
            # sum that still overflows means no usable relative scale, so it counts as none
            relative = (squares[noisy] / value2[noisy].clamp_min(1e-300)).sum() / dof
            relative = torch.where(torch.isfinite(relative), relative, 0.0)
            variance = torch.maximum(own, torch.maximum(pooled, relative * value2))
        else:
            variance = own
        return (variance / tries.clamp_min(1)).sqrt().view(S, A)

    def optimistic_values(
        self, values: torch.Tensor, *, gamma: float, sweeps: int, bonus: float = 0.0,
        pending: torch.Tensor | None = None, acted_rows: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Optimal action values of the empirical model in which every untried pair, and every
        state never acted from, is worth more than anything known (R-max): above the largest
        reward seen paid at once and the episode over, or paid forever, whichever is worth more.
        With ``bonus`` > 0 a tried pair is also worth ``bonus * (r_max - r_min) / sqrt(tries)``
        more (MBIE-EB's exploration bonus, in units of the range of the rewards seen), its value
        capped at the untried pairs': on stochastic dynamics a pair whose few outcomes were
        unlucky is tried again. The pairs of ``pending`` (``[S, A]``, optional) count as
        untried: tried, but not yet enough to act on.

        Returns:
            ``Q`` (``[S, A]``; with ``acted_rows``, the rows of the states acted from only,
            ``[R, A]``, the others all worth the untried pairs' value) and ``V = max_a Q``
            (``[S]``) after ``sweeps`` backups from ``values``.
        """
        S, A = self.n_states, self.n_actions
        acted = self._acted()
        states, pair_c, successor_c = acted.states, acted.pair_row, acted.successor_row
        weight, reward_c = gamma * acted.weight, acted.reward
        r_max = (self.reward_sum / self.count).max() if self.count.numel() else reward_c.new_zeros(())
        bound = torch.maximum(r_max, r_max / (1.0 - gamma)) if gamma < 1 else r_max
        # strictly above every value of the known model, also before any reward has been seen
        # (sparse rewards): the optimistic greedy policy heads for the nearest untried pair
        v_max = bound + bound.abs() + 1.0
        cap = None
        if bonus > 0 and self.count.numel():
            means = self.reward_sum / self.count
            spread = (means.max() - means.min()).clamp_min(0.0)
            reward_c = reward_c + bonus * spread / acted.tries.clamp_min(1.0).sqrt()
            cap = v_max  # as MBIE-EB caps Q at the largest value possible
        # on the states acted from only, as action_values (the others are worth v_max)
        usable = acted.known if pending is None else acted.known & ~pending[states]
        successor_values = torch.where(successor_c >= 0, values.double()[acted.successor], v_max)
        q_c = torch.full((states.numel(), A), float(v_max), dtype=torch.float64,
                         device=reward_c.device)
        v_c = values.double()[states]  # with no sweep, the values given
        for _ in range(sweeps):
            q_c = reward_c.clone().index_add_(0, pair_c, weight * successor_values).view(-1, A)
            if cap is not None:
                q_c = q_c.clamp_max(cap)
            q_c = torch.where(usable, q_c, v_max)
            v_c = q_c.amax(-1)
            successor_values = torch.where(successor_c >= 0, v_c[successor_c.clamp_min(0)],
                                           v_max)
        v = torch.full_like(values, float(v_max), dtype=torch.float64).index_copy_(0, states, v_c)
        if acted_rows:
            return q_c, v
        q = torch.full((S, A), float(v_max), dtype=torch.float64, device=reward_c.device)
        return q.index_copy_(0, states, q_c), v


class _ActedModel(NamedTuple):
    """The empirical model on the rows of the states acted from (:meth:`TransitionModel._acted`):
    per distinct transition its pair's row (``row * A + action``), its successor and the
    successor's row (-1 for a state never acted from) and its weight; per pair of those rows
    its expected reward and tries (``[R * A]``) and whether it was tried (``[R, A]``)."""

    states: torch.Tensor
    pair_row: torch.Tensor
    successor: torch.Tensor
    successor_row: torch.Tensor
    weight: torch.Tensor
    reward: torch.Tensor
    tries: torch.Tensor
    known: torch.Tensor
