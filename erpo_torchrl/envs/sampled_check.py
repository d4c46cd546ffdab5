"""Is a toy-text model exact? Its ``P`` table checked against transitions sampled from ``step()``.

A gymnasium env may expose a ``P`` table that is not what its ``step()`` does: Taxi's
``fickle_passenger`` changes the destination inside ``step()``, outside ``P``. Exact evaluation
on such a model would report returns of another MDP. :func:`model_mismatch` steps the env
(seeded, a few thousand steps, each state's least-tried action first) and compares every
sampled transition with the model: a start state or a transition the model gives probability 0,
a reward that differs or an end flag that differs means the model is not exact.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["MODEL_CHECK_STEPS", "model_mismatch"]

# 10,000 steps: about 0.15 s on Taxi (500 states, 6 actions); enough to catch Taxi's fickle
# passenger (30% of episodes) on every one of 200 seeds tried
MODEL_CHECK_STEPS = 10_000


def model_mismatch(env: gym.Env, *, max_steps: int | None, steps: int = MODEL_CHECK_STEPS,
                   seed: int = 0) -> str | None:
    """Steps ``env`` (a fresh env of ``gym.make``, its ``unwrapped`` with ``P`` and
    ``initial_state_distrib``) ``steps`` times and compares each transition with its model.

    Episodes end where the env ends them or after ``max_steps`` steps (the cap of the env's own
    ``TimeLimit`` applies too). In each state the least-tried action is taken (ties broken by a
    generator seeded with ``seed``), so that every action of the states reached is tried.

    Returns:
        ``None`` where every sampled step is one the model gives (its next state with a
        positive probability, with the same reward and end flag), else the first step that is
        not, in words: the state, the action, what ``step()`` gave and what the model gives.
    """
    base = env.unwrapped
    table, start = base.P, np.asarray(base.initial_state_distrib, dtype=float)
    n_actions = int(env.action_space.n)
    rng = np.random.default_rng(seed)
    tried: dict[int, np.ndarray] = {}
    obs, _ = env.reset(seed=seed)
    t = 0
    for i in range(steps):
        state = int(obs)
        if t == 0 and not (0 <= state < len(start) and start[state] > 0):
            return (f"reset() gave the start state {state}, which initial_state_distrib gives "
                    "probability 0")
        counts = tried.setdefault(state, np.zeros(n_actions, dtype=np.int64))
        least = np.flatnonzero(counts == counts.min())
        action = int(least[rng.integers(len(least))])
        counts[action] += 1
        obs, reward, terminated, truncated, _ = env.step(action)
        outcomes = [o for o in table[state][action] if o[0] > 0]
        same = [o for o in outcomes if int(o[1]) == int(obs)]
        if not same:
            return (f"step {i + 1}: from state {state}, action {action}, step() went to state "
                    f"{int(obs)}, which P gives probability 0 (P[{state}][{action}] = "
                    f"{_outcomes(outcomes)})")
        if not any(np.isclose(float(o[2]), float(reward), rtol=1e-9, atol=1e-9) for o in same):
            return (f"step {i + 1}: from state {state}, action {action}, to state {int(obs)}, "
                    f"step() paid the reward {float(reward)!r}, P gives "
                    f"{sorted({float(o[2]) for o in same})}")
        if not any(bool(o[3]) == bool(terminated) for o in same):
            return (f"step {i + 1}: from state {state}, action {action}, to state {int(obs)}, "
                    f"step() gave terminated={bool(terminated)}, P gives {not terminated}")
        t += 1
        if terminated or truncated or (max_steps is not None and t >= max_steps):
            obs, _ = env.reset()
            t = 0
    return None


def _outcomes(outcomes: list) -> str:
    """A few of ``P[s][a]``'s ``(prob, next state, reward, terminated)``, in words."""
    shown = ", ".join(f"({float(p):.4g}, {int(s)}, {float(r):.4g}, {bool(d)})"
                      for p, s, r, d in outcomes[:4])
    return f"[{shown}{', ...' if len(outcomes) > 4 else ''}]"
