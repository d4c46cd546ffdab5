"""Selection on estimated action values: the replicator step of ``credit="model"``, and the
behaviour policy that explores around the improved table.

Pure functions on ``[S, A]`` tables; :class:`~erpo_torchrl.objectives.ERPOLoss` composes them.
``docs/algorithm.md`` says where each comes from.
"""

from __future__ import annotations

import torch

__all__ = ["behaviour_policy", "confident_values", "exponential_update", "planner_actions",
           "ratio_update", "safe_actions", "tied_best"]


@torch.no_grad()
def exponential_update(
    pi: torch.Tensor, q: torch.Tensor, known: torch.Tensor, *, eta: float, min_prob: float = 0.0
) -> tuple[torch.Tensor, int]:
    """The exponential (Hedge) form of the replicator step, on estimated action values.

    In every state with a tried action better than the table's mean::

        pi(s, a) <- pi(s, a) * exp(eta * (Q(s, a) - V(s)) / (max_b Q(s, b) - V(s)))

    with ``V(s) = sum_a pi(s, a) Q(s, a)``, then rows are normalised (and floored at
    ``min_prob``). Dividing by the state's regret ``max Q - V`` makes the step independent of
    the scale of the rewards: the best action gains ``exp(eta)`` over the table's mean at every
    step whether it is better by 100% or by 1% (policy mirror descent with a step size that
    grows as the table converges, which brings it to policy iteration's speed). An untried
    action (``known`` false) takes the value given for it in ``q``; if the table favours it
    (probability at least ``1 / A``, as the base policy's choice in a rarely visited state) it
    keeps pace with the best tried action: no favoured action loses mass before it is tried.

    Args:
        pi: ``[S, A]`` the table to update.
        q: ``[S, A]`` action values (float64).
        known: ``[S, A]`` which pairs have been tried.
        eta: selection strength, > 0.
        min_prob: probability floor of the updated rows.

    Returns:
        The updated table (a new tensor) and the number of tried pairs in updated rows.

    Examples:
        >>> import torch
        >>> pi = torch.tensor([[0.5, 0.5]])
        >>> new, n = exponential_update(pi, torch.tensor([[1.0, 0.99]], dtype=torch.float64),
        ...                             torch.tensor([[True, True]]), eta=1.0)
        >>> [round(x, 4) for x in new[0].tolist()], n
        ([0.8808, 0.1192], 2)
    """
    # only the rows of states with a tried pair can move: the step runs on those alone
    states = known.any(-1).nonzero().flatten()
    old, q, known = pi[states].double(), q[states], known[states]
    value = (old * q).sum(-1, keepdim=True)
    regret = q.amax(-1, keepdim=True) - value
    scale = q.abs().amax().clamp_min(1.0) if states.numel() else 1.0
    rows = (regret > 1e-9 * scale).squeeze(-1)
    advantage = (q - value) / regret.clamp_min(1e-300)
    favoured = ~known & (old >= 1.0 / old.shape[-1])
    advantage = torch.where(favoured, 1.0, advantage)
    new_rows = torch.softmax(torch.log(old) + eta * advantage, -1)
    if min_prob > 0:
        new_rows = new_rows.clamp_min(min_prob)
        new_rows = new_rows / new_rows.sum(-1, keepdim=True)
    out = pi.clone()
    out[states[rows]] = new_rows[rows].to(pi.dtype)
    return out, int(known[rows].sum())


@torch.no_grad()
def ratio_update(
    pi: torch.Tensor, q: torch.Tensor, known: torch.Tensor, *, alpha: float, min_prob: float = 0.0
) -> tuple[torch.Tensor, int]:
    """The paper's ratio step ``pi(s, a) <- pi(s, a) * alpha * f(s, a) / f(s)`` on estimated
    action values: ``f`` is ``Q`` shifted so that the lowest tried value is 0 (as
    ``fitness_transform="shift"`` does for returns), ``f(s)`` the table's mean of ``f`` over the
    tried actions of ``s``; untried actions keep their probability before normalisation.

    Examples:
        >>> import torch
        >>> new, n = ratio_update(torch.tensor([[0.5, 0.5]]),
        ...                       torch.tensor([[3.0, 1.0]], dtype=torch.float64),
        ...                       torch.tensor([[True, True]]), alpha=2.0)
        >>> new[0].tolist(), n
        ([1.0, 0.0], 2)
    """
    old = pi.double()
    fitness = torch.where(known, q - q[known].min(), 0.0) if known.any() else torch.zeros_like(q)
    mean = (old * fitness).sum(-1, keepdim=True) / (old * known).sum(-1, keepdim=True).clamp_min(
        1e-300
    )
    factor = torch.where(known, alpha * fitness / mean.clamp_min(1e-300), 1.0)
    scaled = old * factor
    rows = known.any(-1) & (mean.squeeze(-1) > 0) & (scaled.sum(-1) > 0)
    new_rows = scaled / scaled.sum(-1, keepdim=True).clamp_min(1e-300)
    if min_prob > 0:
        new_rows = new_rows.clamp_min(min_prob)
        new_rows = new_rows / new_rows.sum(-1, keepdim=True)
    out = torch.where(rows.unsqueeze(-1), new_rows, old).to(pi.dtype)
    return out, int((known & rows.unsqueeze(-1)).sum())


def confident_values(
    q: torch.Tensor, standard_error: torch.Tensor, pi: torch.Tensor, *, confidence: float
) -> torch.Tensor:
    """The values to select on when estimates are noisy: the table's most probable action (the
    incumbent) at its upper confidence bound ``Q + c * se``, every other action at its lower
    bound ``Q - c * se``. A challenger gains mass over the incumbent only once it is better by
    more than the noise of both estimates (no luck is locked in); with deterministic dynamics
    the standard errors are 0 and nothing changes.

    Examples:
        >>> import torch
        >>> q = torch.tensor([[1.0, 1.25]], dtype=torch.float64)
        >>> se = torch.tensor([[0.25, 0.25]], dtype=torch.float64)
        >>> confident_values(q, se, torch.tensor([[0.9, 0.1]]), confidence=1.0).tolist()
        [[1.25, 1.0]]
    """
    incumbent = torch.zeros_like(q, dtype=torch.bool).scatter_(-1, pi.argmax(-1, keepdim=True), True)
    bound = confidence * standard_error
    return torch.where(incumbent, q + bound, q - bound)


def behaviour_policy(
    target: torch.Tensor,
    *,
    explore: torch.Tensor | None = None,
    optimism: float = 0.0,
    floor: torch.Tensor | float = 0.0,
    cap: bool = True,
) -> torch.Tensor:
    """The table the collector samples from: the improved ``target``, with a share ``optimism``
    moved to the action ``explore`` (``[S]``, the optimistic planner's choice) and every entry
    raised to ``floor`` (``[S, 1]`` or a number), then renormalised. With ``cap``, exploration
    never changes a row's most probable action: the entries below it in the target are capped
    just below it, so the behaviour's greedy policy is the target's (and the planner's choice
    is taken about half the time at most). Without it, ``optimism = 1`` follows the planner.

    Examples:
        >>> import torch
        >>> target = torch.tensor([[0.5, 0.4, 0.1]])
        >>> out = behaviour_policy(target, explore=torch.tensor([1]), optimism=0.3)
        >>> out.argmax(-1).tolist(), round(out[0, 1].item() / out[0, 0].item(), 4)
        ([0], 1.0)
    """
    out = target.double()
    if explore is not None and optimism > 0:
        chosen = torch.nn.functional.one_hot(explore, out.shape[-1]).to(out.dtype)
        out = (1 - optimism) * out + optimism * chosen
    out = out.clamp_min(torch.as_tensor(floor, dtype=out.dtype, device=out.device))
    if not cap:
        return (out / out.sum(-1, keepdim=True)).to(target.dtype)
    top = target.argmax(-1, keepdim=True)
    # the entries below the target's best stay below it (ties in the target may stay tied)
    below = target < target.gather(-1, top)
    cap = out.gather(-1, top) * (1 - 1e-6)
    out = torch.where(below, out.minimum(cap), out)
    return (out / out.sum(-1, keepdim=True)).to(target.dtype)


def planner_actions(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``[S]`` the optimistic planner's action in each state: the best of ``q``, ties (every
    untried pair is worth the same) broken towards the target's most probable action, so that
    where the planner has no preference the base policy's action is tried first.

    Examples:
        >>> import torch
        >>> q = torch.tensor([[5.0, 5.0, 1.0], [0.0, 2.0, 5.0]], dtype=torch.float64)
        >>> planner_actions(q, torch.tensor([[0.1, 0.8, 0.1], [0.8, 0.1, 0.1]])).tolist()
        [1, 2]
    """
    top = target.argmax(-1, keepdim=True)
    tied = tied_best(q).gather(-1, top)
    return torch.where(tied, top, q.argmax(-1, keepdim=True)).squeeze(-1)


def tied_best(q: torch.Tensor) -> torch.Tensor:
    """``[S, A]`` whether each action's value ties with its state's best (to rounding: every
    untried pair is worth the same)."""
    best = q.amax(-1, keepdim=True)
    return q >= best - 1e-12 * best.abs().clamp_min(1.0)


def safe_actions(
    best: torch.Tensor, current: torch.Tensor, q: torch.Tensor, standard_error: torch.Tensor,
    known: torch.Tensor, *, confidence: float
) -> torch.Tensor:
    """``[S]`` the actions to report: in each state the improved table's ``best`` action where
    ``known`` lets it challenge (the model credit passes the pairs tried at least twice) and
    its lower confidence bound ``Q - c * se`` is above the ``current`` reported action's upper
    bound ``Q + c * se``, else the current one. With deterministic dynamics the standard
    errors vanish as the values converge, and a better action is then reported as soon as it
    may challenge.

    Examples:
        >>> import torch
        >>> q = torch.tensor([[1.0, 1.5], [1.0, 1.2]], dtype=torch.float64)
        >>> se = torch.tensor([[0.1, 0.1], [0.1, 0.1]], dtype=torch.float64)
        >>> known = torch.ones(2, 2, dtype=torch.bool)
        >>> safe_actions(torch.tensor([1, 1]), torch.tensor([0, 0]), q, se, known,
        ...              confidence=1.0).tolist()
        [1, 0]
    """
    def at(table, actions):
        return table.gather(-1, actions.unsqueeze(-1)).squeeze(-1)

    lower = at(q, best) - confidence * at(standard_error, best)
    upper = at(q, current) + confidence * at(standard_error, current)
    return torch.where(at(known, best) & (lower > upper), best, current)
