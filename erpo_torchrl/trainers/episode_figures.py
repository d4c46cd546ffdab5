"""The figures stable-baselines3 reports of a policy's episodes, for a tabular policy: the mean
and standard deviation of the episode reward, the success rate and the mean episode length.

Per table, :func:`exact_episode_figures` and :func:`monte_carlo_episode_figures` give:

- ``return_std``: the standard deviation over episodes of the discounted return (the project's
  ``return``, whose mean is the result's ``return``);
- ``mean_reward`` and ``std_reward``: the mean and standard deviation of the undiscounted sum of
  an episode's rewards, the figures of stable-baselines3's ``evaluate_policy``;
- ``success_rate``: the fraction of episodes that succeed. An episode succeeds when it ends in a
  terminal state (``terminated``, not cut by the episode cap) on a step whose reward is
  positive: reaching the goal of a lake, a grid or Taxi. An env that never pays a positive
  reward (CliffWalking) has a success rate of 0: read its ``mean_reward``;
- ``mean_ep_length``: the mean number of steps of an episode, a capped one counting the cap.

On a model they are exact (:func:`exact_episode_figures`: the state distribution carried step by
step to the cap, with the first two moments of the return on every state; to float64 rounding).
With no model they are estimated from seeded episodes (:func:`monte_carlo_episode_figures`, the
episodes of :func:`~erpo_torchrl.trainers.evaluation.monte_carlo_return`: its mean is their
``return``). Standard deviations are over episodes (``ddof=0``, as stable-baselines3's).
"""

from __future__ import annotations

import math

import torch

__all__ = ["FIGURES", "exact_episode_figures", "monte_carlo_episode_figures"]

#: the figures of a table, in the order they are reported
FIGURES = ("return_std", "mean_reward", "std_reward", "success_rate", "mean_ep_length")

# alive probability below which the rest of the episodes is dropped (its share of every
# figure is below float64's resolution)
_ALIVE_TOL = 1e-15


def exact_episode_figures(model, policy: torch.Tensor, *, max_steps: int) -> dict[str, float]:
    """The figures (see the module) of ``policy`` on a
    :class:`~erpo_torchrl.tabular.TabularModel`, exactly, with episodes capped at ``max_steps``
    (the model's cap, or the cap of an uncapped env's Monte-Carlo episodes); also ``return``,
    the mean discounted return.

    Examples:
        >>> import gymnasium as gym
        >>> from erpo_torchrl.trainers.episode_figures import exact_episode_figures
        >>> from erpo_torchrl.tabular import TabularModel, value_iteration
        >>> model = TabularModel.from_toy_text(
        ...     gym.make("FrozenLake-v1", is_slippery=False), gamma=0.99)
        >>> figures = exact_episode_figures(model, value_iteration(model).policy, max_steps=100)
        >>> figures["success_rate"], figures["mean_ep_length"], figures["mean_reward"]
        (1.0, 6.0, 1.0)
    """
    dtype = torch.float64
    pi = policy.to(dtype)
    pi = pi / pi.sum(-1, keepdim=True)
    S = model.n_states
    P, R = model.next_probs.to(dtype), model.next_rewards.to(dtype)
    done = model.next_terminated
    moves = (pi.unsqueeze(-1) * P).reshape(S, -1)  # [S, A * K]: probability of (a, k) from s
    R, done, successors = R.reshape(S, -1), done.reshape(S, -1), model.next_states.reshape(-1)
    cont, end = moves * ~done, moves * done

    def onwards(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``[S']``: ``sum_s x[s] weights[s, (a, k)]`` over the moves that land on ``s'``."""
        return torch.zeros(S, dtype=dtype).index_add_(0, successors,
                                                      (x.unsqueeze(-1) * weights).reshape(-1))
    # on going on: the probability, and the probability times r and r^2
    Rc, R2c = cont * R, cont * R * R
    # on ending: [S] of the same, and of ending with a positive reward
    pe, re, r2e = end.sum(-1), (end * R).sum(-1), (end * R * R).sum(-1)
    success = (end * (R > 0)).sum(-1)
    alive = model.start.to(dtype)
    # on every state still alive: E[G 1{here}] and E[G^2 1{here}], discounted and not
    g1, g2 = torch.zeros_like(alive), torch.zeros_like(alive)
    u1, u2 = torch.zeros_like(alive), torch.zeros_like(alive)
    out = dict.fromkeys(("G1", "G2", "U1", "U2", "success", "length"), 0.0)
    discount, steps = 1.0, 0
    while steps < max_steps:
        d, d2 = discount, discount * discount
        out["G1"] += float(g1 @ pe + d * (alive @ re))
        out["G2"] += float(g2 @ pe + 2 * d * (g1 @ re) + d2 * (alive @ r2e))
        out["U1"] += float(u1 @ pe + alive @ re)
        out["U2"] += float(u2 @ pe + 2 * (u1 @ re) + alive @ r2e)
        out["success"] += float(alive @ success)
        out["length"] += (steps + 1) * float(alive @ pe)
        g1, g2 = (onwards(g1, cont) + d * onwards(alive, Rc),
                  onwards(g2, cont) + 2 * d * onwards(g1, Rc) + d2 * onwards(alive, R2c))
        u1, u2 = (onwards(u1, cont) + onwards(alive, Rc),
                  onwards(u2, cont) + 2 * onwards(u1, Rc) + onwards(alive, R2c))
        alive = onwards(alive, cont)
        discount *= model.gamma
        steps += 1
        if float(alive.sum()) <= _ALIVE_TOL:
            break
    # the episodes the cap cuts off
    out["G1"] += float(g1.sum())
    out["G2"] += float(g2.sum())
    out["U1"] += float(u1.sum())
    out["U2"] += float(u2.sum())
    out["length"] += steps * float(alive.sum())
    return {"return": out["G1"], "return_std": _std(out["G1"], out["G2"]),
            "mean_reward": out["U1"], "std_reward": _std(out["U1"], out["U2"]),
            "success_rate": out["success"], "mean_ep_length": out["length"]}


def monte_carlo_episode_figures(make_env, table: torch.Tensor, *, episodes: int, gamma: float,
                                seed: int = 0, max_steps: int = 10_000) -> dict[str, float]:
    """The figures (see the module) of ``table``'s policy estimated from ``episodes`` episodes
    of a gymnasium env, drawn as :func:`~erpo_torchrl.trainers.evaluation.monte_carlo_return`
    draws them (the same seeds, resets and action draws); also ``return``, their mean
    discounted return.

    Examples:
        >>> import gymnasium as gym, torch
        >>> from erpo_torchrl.trainers.episode_figures import monte_carlo_episode_figures
        >>> make = lambda: gym.make("FrozenLake-v1", is_slippery=False)
        >>> down = torch.zeros(16, 4); down[:, 1] = 1  # always down: into the hole at step 3
        >>> monte_carlo_episode_figures(make, down, episodes=10, gamma=0.99)["mean_ep_length"]
        3.0
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    probs = table.detach().double().cpu().numpy()
    cdf = np.cumsum(probs / probs.sum(-1, keepdims=True), axis=-1)
    env = make_env()
    returns, rewards = np.zeros(episodes), np.zeros(episodes)
    lengths, successes = np.zeros(episodes), np.zeros(episodes)
    try:
        for episode in range(episodes):
            state, _ = env.reset(seed=seed + episode)
            discount, total, summed, steps, succeeded = 1.0, 0.0, 0.0, 0, False
            for _ in range(max_steps):
                row = cdf[int(state)]
                action = int(min(np.searchsorted(row, rng.random(), side="right"), len(row) - 1))
                state, reward, terminated, truncated, _ = env.step(action)
                total += discount * float(reward)
                summed += float(reward)
                discount *= gamma
                steps += 1
                if terminated or truncated:
                    succeeded = bool(terminated) and float(reward) > 0
                    break
            returns[episode], rewards[episode] = total, summed
            lengths[episode], successes[episode] = steps, succeeded
    finally:
        env.close()
    return {"return": float(returns.mean()), "return_std": float(returns.std()),
            "mean_reward": float(rewards.mean()), "std_reward": float(rewards.std()),
            "success_rate": float(successes.mean()), "mean_ep_length": float(lengths.mean())}


def _std(first: float, second: float) -> float:
    """The standard deviation of a variable of mean ``first`` and second moment ``second``
    (0 where rounding makes the variance a hair below 0)."""
    return math.sqrt(max(second - first * first, 0.0))
