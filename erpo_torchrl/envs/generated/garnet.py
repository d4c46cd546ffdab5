"""Garnet MDPs: random finite MDPs, and a change of the base policy's actions.

:class:`GarnetEnv` is a finite MDP given by its successor table, as a gymnasium env with a
toy-text model; :func:`garnet_instance` draws the MDP of :class:`GarnetParams` and a change
whose gap (how far the base policy's return falls below ``V*``) is in range (cached);
:func:`make_garnet` is the entry point of the ``erpo/Garnet-*`` ids
(:mod:`erpo_torchrl.envs.generated`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import gymnasium as gym
import numpy as np

from erpo_torchrl.envs.generated.ids import (
    GARNET_GAMMA,
    GARNET_MAX_STEPS,
    MAX_ATTEMPTS,
    GarnetParams,
    _garnet_name,
    _rng,
)
from erpo_torchrl.envs.generated.tables import _returns, _Table

# percent: how far inside its range a Garnet gap must be (rounding of the two computations)
_MARGIN = 1e-7


class GarnetEnv(gym.Env):
    """A finite MDP given by its successor table, as a gymnasium env with a toy-text model.

    ``P[s][a]`` lists ``(probability, next state, reward, False)`` (the episode never ends; the
    ``TimeLimit`` of its id truncates it), ``initial_state_distrib`` is uniform; so
    :meth:`~erpo_torchrl.tabular.TabularModel.from_toy_text` reads its exact model. A step draws
    the next state from ``P`` with the env's ``np_random``.

    Args:
        successors: ``[S, A, b]`` next states; probabilities: ``[S, A, b]`` their
            probabilities; rewards: ``[S, A]`` the reward of each pair.
    """

    metadata = {"render_modes": []}

    def __init__(self, successors, probabilities, rewards, render_mode=None):
        successors, probabilities = np.asarray(successors), np.asarray(probabilities)
        rewards = np.asarray(rewards, dtype=np.float64)
        n_states, n_actions, _ = successors.shape
        self.observation_space = gym.spaces.Discrete(n_states)
        self.action_space = gym.spaces.Discrete(n_actions)
        self.P = {
            s: {a: [(float(p), int(t), float(rewards[s, a]), False)
                    for t, p in zip(successors[s, a], probabilities[s, a])]
                for a in range(n_actions)}
            for s in range(n_states)
        }
        self.initial_state_distrib = np.full(n_states, 1.0 / n_states)
        self.render_mode = render_mode
        self.s = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = int(self.np_random.choice(len(self.initial_state_distrib),
                                           p=self.initial_state_distrib))
        return self.s, {"prob": 1.0}

    def step(self, action):
        outcomes = self.P[self.s][int(action)]
        i = int(self.np_random.choice(len(outcomes), p=[o[0] for o in outcomes]))
        prob, self.s, reward, terminated = outcomes[i]
        return self.s, reward, terminated, False, {"prob": prob}


@dataclass(frozen=True)
class GarnetInstance:
    """A drawn Garnet MDP and its change.

    Attributes:
        base, changed: ``(successors [S, A, b], probabilities [S, A, b], rewards [S, A])``.
        changed_pairs: the ``(s, a)`` pairs the change redrew (the base policy's action in
            each of ``changes`` states).
        optimal_return: exact ``V*`` of the changed MDP; base_return: the base policy's exact
            return there; gap: ``(V* - base_return) / |V*|`` in percent.
        attempts: draws of the change made until one's gap was in range.
    """

    base: tuple
    changed: tuple
    changed_pairs: tuple
    optimal_return: float
    base_return: float
    gap: float
    attempts: int


def make_garnet(*, states, actions, branching, changes, kind, gap, seed, base=False, **kwargs):
    """The :class:`GarnetEnv` of a Garnet instance (the entry point of its ids)."""
    mdp = garnet_instance(GarnetParams(states, actions, branching, changes, kind, tuple(gap),
                                       seed))
    return GarnetEnv(*(mdp.base if base else mdp.changed), **kwargs)


def _garnet_draw(rng, n_states, n_actions, branching, shape):
    succ = np.stack([rng.choice(n_states, branching, replace=False)
                     for _ in range(math.prod(shape))]).reshape(*shape, branching)
    probs = rng.dirichlet(np.ones(branching), size=shape)
    return succ, probs


def _garnet_table(succ, probs, rewards) -> _Table:
    n_states = len(rewards)
    return _Table(succ, probs, rewards, probs, np.full(n_states, 1.0 / n_states), GARNET_GAMMA,
                  GARNET_MAX_STEPS)


@lru_cache(maxsize=None)
def garnet_instance(params: GarnetParams) -> GarnetInstance:
    """Draws the Garnet MDP of ``params`` and a change whose gap is in range (cached).

    The gap is computed by value iteration and exact evaluation on the successor table (the
    values of the project's dense model up to rounding, which is what ``erpo train`` reports).

    Raises:
        ValueError: no change with its gap in range in ``MAX_ATTEMPTS`` draws.
    """
    p = params.check()
    n, m, b = p.states, p.actions, p.branching
    rng = _rng("Garnet", _garnet_name(replace(p, changes=0, kind="both", gap=(0, None))))
    succ, probs = _garnet_draw(rng, n, m, b, (n, m))
    rewards = rng.random((n, m))
    base = (succ, probs, rewards)
    pi = _garnet_table(*base).optimal()[1].argmax(1)
    lo, hi = p.gap
    gaps = []
    for attempt in range(MAX_ATTEMPTS["Garnet"]):
        rng = _rng("Garnet", _garnet_name(p), attempt)
        where = np.sort(rng.choice(n, p.changes, replace=False))
        new_succ, new_probs, new_rewards = succ.copy(), probs.copy(), rewards.copy()
        drawn_succ, drawn_probs = _garnet_draw(rng, n, m, b, (p.changes,))
        drawn_rewards = rng.random(p.changes)
        for i, s in enumerate(where):
            a = pi[s]
            if p.kind in ("both", "trans"):
                new_succ[s, a], new_probs[s, a] = drawn_succ[i], drawn_probs[i]
            if p.kind in ("both", "reward"):
                new_rewards[s, a] = drawn_rewards[i]
        changed = (new_succ, new_probs, new_rewards)
        optimal, base_return = _returns(_garnet_table(*base), _garnet_table(*changed))
        gap = 100 * (optimal - base_return) / abs(optimal)
        gaps.append(gap)
        # a margin: the dense model of erpo train computes these up to rounding
        if gap >= lo + _MARGIN and (hi is None or gap <= hi - _MARGIN) and gap > _MARGIN:
            pairs = tuple((int(s), int(pi[s])) for s in where)
            return GarnetInstance(base, changed, pairs, optimal, base_return, gap, attempt + 1)
    raise ValueError(
        f"no change of the Garnet {_garnet_name(p)} with the base policy's gap in "
        f"[{lo}, {hi if hi is not None else 'inf'}]% in {MAX_ATTEMPTS['Garnet']} draws (gaps "
        f"drawn: {min(gaps):.3g}% to {max(gaps):.3g}%): change more states (changes=...) for "
        "larger gaps, fewer for smaller ones.")
