"""Exact policy evaluation on a :class:`~erpo_torchrl.tabular.model.TabularModel`: the expected
discounted return of a stationary tabular policy from the start distribution, over the model's
episode cap.

Three ways to the same number, the cheapest for the model and the policy:

- small models: dense backups ``V <- r_pi + gamma P_pi V``, a few steps at a time;
- larger ones: the same backups on the successor lists, on the states the policy can reach where
  those are few (a deterministic policy walks a path);
- models of :data:`FORWARD_MIN_STATES` states or more: first the state distribution itself, carried
  forward from the start step by step (``sum_t gamma^t d_t . r_pi``). A policy that is mostly
  deterministic, as an adapted table is (its best action plus a small floor), keeps its
  distribution on a few hundred states of a million, where a backup would cost every state at
  every one of thousands of steps. Mass too small to matter is dropped and the most it could have
  been worth is added up; where that bound exceeds the tolerance, or the distribution spreads
  over too many states, the backups take over.
"""

from __future__ import annotations

import torch

from erpo_torchrl.tabular.model import TabularModel, _horizon

__all__ = ["FORWARD_MIN_STATES", "evaluate_policy"]

#: models of at least this many states are first evaluated forward (see the module); smaller
#: ones keep the backups, and with them the numbers they always had (the two agree to rounding)
FORWARD_MIN_STATES = 10_000
# mass below this is dropped from the forward distribution (its worth bounded, see the module)
_NEGLIGIBLE_MASS = 1e-20
# the forward distribution gives way to the backups once it holds more than S // this states
_FORWARD_SPREAD = 16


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
    pi = policy.to(model.next_probs.dtype)
    pi = pi / pi.sum(-1, keepdim=True)
    r_pi = (pi * model.expected_rewards()).sum(-1)
    horizon = _horizon(model, horizon)
    limit = horizon if horizon is not None else 1_000_000
    if model.n_states >= FORWARD_MIN_STATES:
        forward = _evaluate_forward(model, pi, r_pi, limit, tol)
        if forward is not None:
            return forward
    if not model._dense_backups():
        return _evaluate_sparse(model, pi, r_pi, limit, tol)
    P_pi = torch.einsum("sa,sat->st", pi, model.continuation())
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


def _evaluate_sparse(model: TabularModel, pi: torch.Tensor, r_pi: torch.Tensor, limit: int,
                     tol: float) -> float:
    """:func:`evaluate_policy` on the successor lists: a backup costs ``S * A * K``, with the
    pairs the policy never takes left out, and only the states the policy can reach from the
    start taking part where they are fewer than a quarter of all (a deterministic policy on a
    large map walks a path: its return is that path's)."""
    S = model.n_states
    weights = (pi.unsqueeze(-1) * model.continuation_weights()).reshape(S, -1)
    successors = model.next_states.reshape(S, -1)
    taken = weights.ne(0).sum(-1).max().clamp_min(1)
    if int(taken) < weights.shape[1]:  # a deterministic policy: one pair per state
        weights, keep = weights.topk(int(taken), dim=-1)
        successors = successors.gather(-1, keep)
    start = model.start.to(pi.dtype)
    reached = _reachable(start > 0, successors, weights > 0, stop_at=S // 4)
    if reached is not None:  # renumber the reached states 0..R-1
        number = torch.full((S,), -1, dtype=torch.int64, device=pi.device)
        number[reached] = torch.arange(reached.numel(), device=pi.device)
        weights, r_pi, start = weights[reached], r_pi[reached], start[reached]
        successors = number[successors[reached]].clamp_min(0)  # a weight-0 one may be unreached
    gamma_weights = model.gamma * weights
    V = torch.zeros(r_pi.shape[0], dtype=pi.dtype, device=pi.device)
    backups = 0
    while backups < limit:
        V_next = r_pi + (gamma_weights * V[successors]).sum(-1)
        backups += 1
        if backups % _CHECK_EVERY == 0 and (V_next - V).abs().max().item() <= tol:
            V = V_next
            break
        V = V_next
    return float(start @ V)


def _evaluate_forward(model: TabularModel, pi: torch.Tensor, r_pi: torch.Tensor, limit: int,
                      tol: float) -> float | None:
    """:func:`evaluate_policy` by carrying the state distribution forward (see the module), or
    ``None`` where the backups must do it: the distribution spread over more than
    ``S // _FORWARD_SPREAD`` states, or the worth of the mass dropped may exceed ``tol``."""
    S, gamma = model.n_states, model.gamma
    weights = model.continuation_weights()
    # what a unit of mass can still earn from step t on: at most this per step, for the steps
    # left (or 1 / (1 - gamma) of them, discounted)
    reward_bound = float(r_pi.abs().max())
    horizon_left = (lambda t: min(limit - t, 1.0 / (1.0 - gamma))) if gamma < 1 else (
        lambda t: limit - t)
    states = model.start.nonzero().flatten()
    mass = model.start[states].to(pi.dtype)
    total, discount, dropped_worth = 0.0, 1.0, 0.0
    for t in range(limit):
        if not states.numel():
            break
        total += discount * float(mass @ r_pi[states])
        if t + 1 >= limit:
            break
        going_on = (pi[states].unsqueeze(-1) * weights[states] * mass.view(-1, 1, 1)).reshape(-1)
        possible = going_on > 0
        states, where = torch.unique(model.next_states[states].reshape(-1)[possible],
                                     return_inverse=True)
        mass = torch.zeros(states.numel(), dtype=pi.dtype, device=pi.device).index_add_(
            0, where, going_on[possible])
        discount *= gamma
        negligible = mass < _NEGLIGIBLE_MASS
        if bool(negligible.any()):
            dropped_worth += float(mass[negligible].sum()) * discount * reward_bound * horizon_left(
                t + 1)
            states, mass = states[~negligible], mass[~negligible]
        tail = float(mass.sum()) * discount * reward_bound * horizon_left(t + 1)
        if tail <= tol / 2 and dropped_worth + tail <= tol:  # what is left cannot matter
            break
        if states.numel() > S // _FORWARD_SPREAD or dropped_worth > tol:
            return None
    return total

def _reachable(start: torch.Tensor, successors: torch.Tensor, possible: torch.Tensor, *,
               stop_at: int) -> torch.Tensor | None:
    """The states reachable from ``start`` (``[S]`` bool) along the ``possible`` successors
    (``[S, M]`` each), sorted; ``None`` once more than ``stop_at`` are."""
    seen = start.clone()
    frontier = start.nonzero().flatten()
    while frontier.numel():
        if int(seen.sum()) > stop_at:
            return None
        ahead = successors[frontier][possible[frontier]].unique()
        frontier = ahead[~seen[ahead]]
        seen[frontier] = True
    return seen.nonzero().flatten()


# backups between two convergence checks of evaluate_policy
_CHECK_EVERY = 8
# backups per step of evaluate_policy (a power of two dividing _CHECK_EVERY), on models of at
# most _BLOCK_MAX_STATES states (faster on the FrozenLake and CliffWalking levels; a 500-state
# Taxi table would cost more in squarings than it saves: docs/performance.md)
_BLOCK = 8
_BLOCK_MAX_STATES = 128
