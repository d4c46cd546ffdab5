"""Line 11 of Algorithm 1, the replicator update of a table on one batch of whole episodes.

For every pair ``(s, a)`` visited by the batch::

    pi_new(s, a) <- pi_new(s, a) * alpha * E[f(tau_{s,a})] / E[f(tau_s)]

then every row is normalised; ``tau_{s,a}`` are the batch's episodes that contain the pair and
``tau_s`` those that contain the state, each episode counted once. The rule is written twice:

- :func:`replicator_update_reference`, the line as it reads in the paper: a plain loop over the
  visited states and their actions, the two means taken over sets of episodes. It is the
  definition, to read beside the paper; it is not used in training.
- :func:`replicator_update`, the same numbers computed fast: each step's triple packed into one
  integer key (bit fields, so that splitting a key is a shift and a mask), one sort, then
  ``unique_consecutive`` passes where the sorted keys make the distinct triples and the distinct
  ``(episode, state)`` pairs adjacent. :class:`~erpo_torchrl.objectives.ERPOLoss` runs this one
  (on keys its episode assembly writes in place: :func:`replicator_update_on_keys`).

``tests/test_replicator_update.py`` and ``tests/test_properties.py`` check that the two agree on
thousands of random batches, fitness anywhere in float64's normal range (a sum that would
overflow is scaled by a power of two first; subnormal fitness, below 2.2e-308, loses its ratios
to the fast path's float rounding).
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Literal

import torch

__all__ = ["episode_returns", "replicator_update", "replicator_update_reference"]

Counting = Literal["unique", "occurrence"]
AlphaScope = Literal["informative", "visited"]


def episode_returns(
    episode: torch.Tensor, reward: torch.Tensor, n_episodes: int, gamma: float
) -> torch.Tensor:
    """Discounted return of each episode from its steps.

    Args:
        episode: ``[M]`` episode index in ``[0, n_episodes)`` of each step, steps of one episode
            in time order (not necessarily contiguous). Index ``n_episodes`` marks a step of no
            finished episode: it is ignored.
        reward: ``[M]`` reward of each step.
        n_episodes: number of episodes.
        gamma: discount factor.

    Returns:
        ``[n_episodes]`` float64 returns ``sum_t gamma^t r_t``.
    """
    # only rewarded steps add to a return (few of them in sparse-reward tasks), so only their
    # time index t is needed: their rank among the episode's steps
    rewarded = (reward != 0).nonzero().squeeze(1)
    ep = episode[rewarded]
    t = ranks_in_episodes(episode, rewarded, n_episodes)
    return discounted_returns(ep, reward[rewarded], t, n_episodes, gamma)


def ranks_in_episodes(episode: torch.Tensor, at: torch.Tensor, n_episodes: int) -> torch.Tensor:
    """The time index of the steps ``at`` in their episodes (steps of one episode in time order
    in ``episode``, not necessarily contiguous)."""
    lengths = torch.bincount(episode, minlength=n_episodes + 1)
    first = torch.cumsum(lengths, 0) - lengths
    return _stable_rank(episode, at) - first[episode[at]]


def discounted_returns(episode, reward, t, n_episodes, gamma) -> torch.Tensor:
    """``[n_episodes]`` sums of ``gamma^t r`` over steps (in this order) of the episodes
    ``episode`` (the no-episode index ``n_episodes`` ignored)."""
    device = reward.device
    discount = torch.pow(torch.tensor(gamma, dtype=torch.float64, device=device), t.double())
    returns = torch.zeros(n_episodes + 1, dtype=torch.float64, device=device).index_add_(
        0, episode, reward.double() * discount
    )
    return returns[:n_episodes]


def _stable_rank(key: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
    """Where the elements ``key[at]`` land in a stable sort of ``key``.

    Sorts the runs of equal consecutive keys rather than the elements: the steps of an episode
    come in a few runs (one per collector batch it spans), and the result is right for any order.
    """
    n = key.numel()
    new_run = torch.ones(n, dtype=torch.bool, device=key.device)
    torch.ne(key[1:], key[:-1], out=new_run[1:])
    start = new_run.nonzero().squeeze(1)
    length = torch.diff(start, append=start.new_tensor([n]))
    order = torch.argsort(key[start], stable=True)
    # a run begins in the sorted list after all runs sorted before it
    sorted_start = torch.empty_like(start)
    sorted_start[order] = torch.cumsum(length[order], 0) - length[order]
    run = torch.searchsorted(start, at, right=True) - 1
    return sorted_start[run] + at - start[run]


def _presence(keys, bits, n_index, fitness):
    """Sum of fitness and count of episodes containing each index, from the sorted distinct keys
    ``episode << bits | index`` (so each episode counts once, and sums run in episode order)."""
    idx = keys & ((1 << bits) - 1)
    f = fitness.index_select(0, keys >> bits)
    total = torch.zeros(n_index, dtype=torch.float64, device=fitness.device).index_add_(0, idx, f)
    count = torch.bincount(idx, minlength=n_index)
    return total, count


@torch.no_grad()
def replicator_update(
    pi: torch.Tensor,
    states: torch.Tensor,
    actions: torch.Tensor,
    episodes: torch.Tensor,
    fitness: torch.Tensor,
    *,
    alpha: float,
    counting: Counting = "unique",
    alpha_scope: AlphaScope = "informative",
    min_prob: float = 0.0,
) -> tuple[torch.Tensor, int]:
    """Line 11 of Algorithm 1 on a table, for one batch of episodes (a pure function).

    Args:
        pi: ``[S, A]`` the policy to update (rows are distributions).
        states, actions, episodes: ``[M]`` state, action and episode index of every step;
            episode index ``E`` marks a step of no finished episode, which is ignored.
        fitness: ``[E]`` non-negative fitness of every episode.
        alpha: the replicator gain, > 0.
        counting: ``"unique"`` multiplies each visited pair once per batch; ``"occurrence"``
            multiplies it once per occurrence in the batch (the pseudo-code's loop), i.e. by the
            factor to the power of its number of occurrences.
        alpha_scope: ``"informative"`` updates only pairs at states whose episodes have
            positive mean fitness; ``"visited"`` also multiplies by ``alpha`` the pairs at states
            where ``E[f(tau_s)] = 0`` (ratio 0/0 read as 1), as a literal reading of the paper does.
        min_prob: probability floor of every entry of the updated rows (then renormalised), so
            no action loses all support.

    Returns:
        The updated ``[S, A]`` table (a new tensor) and the number of ``(s, a)`` pairs updated.

    Raises:
        ValueError: indices that are not integers or lie outside the table (or the
            episodes), steps of unequal lengths, fitness that is negative or not finite, or
            options outside their ranges; the message names the argument and what is allowed.
    """
    fitness = _checked_inputs(pi, states, actions, episodes, fitness, alpha=alpha,
                              counting=counting, alpha_scope=alpha_scope, min_prob=min_prob)
    keys = step_keys(states, actions, episodes, pi.shape, fitness.numel())
    return replicator_update_on_keys(
        pi, keys, fitness, alpha=alpha, counting=counting, alpha_scope=alpha_scope,
        min_prob=min_prob,
    )


@torch.no_grad()
def replicator_update_reference(
    pi: torch.Tensor,
    states: torch.Tensor,
    actions: torch.Tensor,
    episodes: torch.Tensor,
    fitness: torch.Tensor,
    *,
    alpha: float,
    counting: Counting = "unique",
    alpha_scope: AlphaScope = "informative",
    min_prob: float = 0.0,
) -> tuple[torch.Tensor, int]:
    """Line 11 as the paper writes it, a plain loop over the visited states and their actions:
    slow, and the definition that :func:`replicator_update` is tested against (same arguments,
    same result up to the rounding of sums taken in another order)."""
    f = _checked_inputs(pi, states, actions, episodes, fitness, alpha=alpha, counting=counting,
                        alpha_scope=alpha_scope, min_prob=min_prob).tolist()
    steps = [(e, s, a) for e, s, a in zip(episodes.tolist(), states.tolist(), actions.tolist())
             if e < len(f)]  # index E: a step of no finished episode
    new, n_updated = pi.double().clone(), 0
    for s in sorted({s for _, s, _ in steps}):
        tau_s = {e for e, s_, _ in steps if s_ == s}  # each episode containing s, once
        mean_s = _mean(f, tau_s)
        log_row, updated = new[s].log(), 0  # the factor applied in logs: its power can overflow
        for a in sorted({a for _, s_, a in steps if s_ == s}):
            if mean_s == 0 and alpha_scope == "informative":
                continue  # E[f(tau_s)] = 0: the ratio is 0/0, no information
            tau_sa = {e for e, s_, a_ in steps if (s_, a_) == (s, a)}
            ratio = float(_mean(f, tau_sa) / mean_s) if mean_s > 0 else 1.0
            times = sum((s_, a_) == (s, a) for _, s_, a_ in steps) if counting == "occurrence" else 1
            log_row[a] += times * (math.log(alpha) + (math.log(ratio) if ratio > 0 else -math.inf))
            updated += 1
        if updated == 0 or torch.isinf(log_row).all():
            continue  # rows with no updated pair, or whose every entry would be 0, keep theirs
        row = torch.softmax(log_row, dim=-1)  # pi * factor, normalised
        if min_prob > 0:
            row = row.clamp_min(min_prob)
            row = row / row.sum()
        new[s], n_updated = row, n_updated + updated
    return new.to(pi.dtype), n_updated


def _summable(fitness: torch.Tensor) -> torch.Tensor:
    """``fitness``, scaled by a power of two where its sum would overflow (exact: the update
    reads only ratios of means, and the sums of the fast path run over at most every episode)."""
    if bool(torch.isfinite(fitness.sum())):
        return fitness
    return torch.ldexp(fitness, torch.tensor(-fitness.numel().bit_length()))


def _mean(fitness: list[float], episodes: set[int]) -> Fraction:
    """The mean fitness of a set of episodes, exactly (a float sum can overflow or round)."""
    return sum((Fraction(fitness[e]) for e in episodes), Fraction(0)) / len(episodes)


def _checked_inputs(pi, states, actions, episodes, fitness, *, alpha, counting, alpha_scope,
                    min_prob) -> torch.Tensor:
    """The arguments of an update checked (see :func:`replicator_update`); the fitness as a
    float64 tensor."""
    if not isinstance(pi, torch.Tensor) or pi.dim() != 2 or not pi.is_floating_point():
        raise ValueError(f"pi must be a [S, A] float tensor, got {getattr(pi, 'shape', pi)!r}.")
    n_states, n_actions = pi.shape
    fitness = torch.as_tensor(fitness)
    if fitness.dim() != 1 or fitness.is_complex():
        raise ValueError(f"fitness must be a [E] real tensor, got shape {list(fitness.shape)}.")
    fitness = fitness.double()
    if not torch.isfinite(fitness).all() or (fitness < 0).any():
        raise ValueError("fitness must be finite and non-negative.")
    lengths = {name: t.shape for name, t in (("states", states), ("actions", actions),
                                             ("episodes", episodes))}
    if len(set(lengths.values())) != 1 or len(next(iter(lengths.values()))) != 1:
        raise ValueError(f"states, actions and episodes must be [M] tensors of one length, got "
                         f"shapes {({k: list(v) for k, v in lengths.items()})}.")
    for name, values, high in (("states", states, n_states), ("actions", actions, n_actions),
                               ("episodes", episodes, fitness.numel() + 1)):
        if values.is_floating_point() or values.dtype == torch.bool or values.is_complex():
            raise ValueError(f"{name} must be integer indices, got {values.dtype}.")
        if values.numel() and (int(values.min()) < 0 or int(values.max()) >= high):
            raise ValueError(f"{name} must lie in [0, {high}), got values in "
                             f"[{int(values.min())}, {int(values.max())}].")
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not alpha > 0 or (
            not math.isfinite(alpha)):
        raise ValueError(f"alpha must be a finite number > 0, got {alpha!r}.")
    if counting not in ("unique", "occurrence"):
        raise ValueError(f"counting must be 'unique' or 'occurrence', got {counting!r}.")
    if alpha_scope not in ("informative", "visited"):
        raise ValueError(f"alpha_scope must be 'informative' or 'visited', got {alpha_scope!r}.")
    if not 0 <= min_prob < 1 / n_actions:
        raise ValueError(f"min_prob must be in [0, 1/{n_actions}), got {min_prob!r}.")
    return fitness


def step_keys(states, actions, episodes, table_shape, n_episodes, out=None) -> torch.Tensor:
    """The key ``(episode, state, action)`` of every step, packed in bit fields (so that
    splitting a key is a shift and a mask; a division costs several times more) and ordered as
    that triple; int32 where they fit (:func:`key_dtype`), written to ``out`` if given."""
    n_states, n_actions = table_shape
    a_bits, s_bits = (n_actions - 1).bit_length(), (n_states - 1).bit_length()
    if out is None:
        out = torch.empty(states.shape, dtype=key_dtype(table_shape, n_episodes),
                          device=states.device)
    # two passes, the first straight from the int64 indices into the key's dtype
    torch.add(actions, states, alpha=1 << a_bits, out=out)
    return out.add_(episodes, alpha=1 << (s_bits + a_bits))


def key_dtype(table_shape, n_episodes) -> torch.dtype:
    """int32 where the keys of :func:`step_keys` fit (they sort about twice as fast)."""
    bits = sum((n - 1).bit_length() for n in table_shape)
    return torch.int32 if (n_episodes + 1) << bits <= torch.iinfo(torch.int32).max else torch.int64


def replicator_update_on_keys(
    pi, keys, fitness, *, alpha, counting, alpha_scope, min_prob
) -> tuple[torch.Tensor, int]:
    """:func:`replicator_update` on the steps' keys from :func:`step_keys` (in any order)."""
    fitness = _summable(fitness)
    n_states, n_actions = pi.shape
    n_episodes = fitness.numel()
    a_bits, s_bits = (n_actions - 1).bit_length(), (n_states - 1).bit_length()
    pair_span = n_states << a_bits  # pair s * 2^a_bits + a indexes a [S, 2^a_bits] table
    # the sorted keys; those of the no-episode index E come last and are cut off
    keys = torch.sort(keys).values
    limit = torch.tensor(n_episodes << (s_bits + a_bits), dtype=keys.dtype, device=keys.device)
    keys = keys[: int(torch.searchsorted(keys, limit))]
    if counting == "occurrence":
        pairs = torch.bincount(keys & ((1 << (s_bits + a_bits)) - 1), minlength=pair_span)
        occurrences = pairs.view(n_states, 1 << a_bits)[:, :n_actions]
    # the distinct keys: a pass dropping repeats (a sort then this is faster than torch.unique)
    keys = torch.unique_consecutive(keys)
    sum_sa, n_sa = _presence(keys, s_bits + a_bits, pair_span, fitness)
    # the (episode, state) keys, still sorted: no second sort
    state_keys = torch.unique_consecutive(keys >> a_bits)
    sum_s, n_s = _presence(state_keys, s_bits, n_states, fitness)
    sum_sa = sum_sa.view(n_states, 1 << a_bits)[:, :n_actions]
    n_sa = n_sa.view(n_states, 1 << a_bits)[:, :n_actions]
    mean_sa = sum_sa / n_sa.clamp_min(1)
    mean_s = (sum_s / n_s.clamp_min(1)).unsqueeze(-1)
    visited = n_sa > 0
    informative = visited & (mean_s > 0)

    # log of the factor alpha * E[f(tau_sa)] / E[f(tau_s)] where updated (-inf where the ratio
    # is 0), else 0
    ratio = mean_sa / torch.where(mean_s > 0, mean_s, 1.0)  # exact even for subnormal means
    log_factor = torch.where(informative, math.log(alpha) + torch.log(ratio), 0.0)
    updated = informative
    if alpha_scope == "visited":
        log_factor = torch.where(visited & ~informative, math.log(alpha), log_factor)
        updated = visited
    if counting == "occurrence":
        log_factor = log_factor * occurrences.to(log_factor.dtype)

    rows = updated.any(-1)
    old = pi.double()
    log_pi = torch.log(old) + log_factor  # log 0 = -inf: a zero entry stays zero
    # normalise in log space: factors ** occurrences overflow a float64 otherwise
    log_norm = torch.logsumexp(log_pi, -1, keepdim=True)
    new_rows = torch.exp(log_pi - log_norm)
    if min_prob > 0:
        new_rows = new_rows.clamp_min(min_prob)
        new_rows = new_rows / new_rows.sum(-1, keepdim=True)
    # a row whose mass would vanish (every entry 0) keeps its old values
    keep = ~rows | ~torch.isfinite(log_norm.squeeze(-1))
    out = torch.where(keep.unsqueeze(-1), old, new_rows).to(pi.dtype)
    return out, int(updated[~keep].sum())
