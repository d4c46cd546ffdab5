"""Model-based tabular explorers: R-max and MBIE-EB, ``--algo rmax``, ``rmax-b``, ``mbie-eb`` and
``mbie-eb-b``.

Both learn the empirical model of the transitions they have seen (counts of each ``(s, a)`` and
of its outcomes ``(s', terminated)``, the mean reward) and act greedily on the optimal Q of that
model, made optimistic where little is known:

* **R-max** (Brafman & Tennenholtz, "R-max - a general polynomial time algorithm for
  near-optimal reinforcement learning", JMLR 3, 2002): a pair tried fewer than ``m`` times is
  *unknown* and worth ``v_max``, the largest value possible; a pair becomes *known* at its
  ``m``-th visit, and its model is then frozen (its first ``m`` outcomes), as in the paper. The
  planner reruns whenever a pair becomes known, and only then, so the acting policy changes only
  then.
* **MBIE-EB** (Strehl & Littman, "An analysis of model-based Interval Estimation for Markov
  Decision Processes", JCSS 74, 2008): ``Q(s, a) = r(s, a) + gamma sum P(s'|s, a) V(s') +
  beta / sqrt(n(s, a))`` on the empirical model of all ``n(s, a)`` visits, capped at ``v_max``,
  an unvisited pair worth ``v_max``. The paper replans at every step; here a pair's model (and
  its bonus) is handed to the planner when its count reaches a power of two (1, 2, 4, 8, ...):
  between two such counts the planner keeps the pair's last model, whose bonus is then at most
  ``sqrt(2)`` times the current one (more optimistic, not less), and a run makes
  ``sum log2 n(s, a)`` replans instead of one per step. ``beta`` is in units of the level's
  reward range ``r_max - r_min`` (the paper's rewards lie in ``[0, 1]``).

``v_max`` (hyperparameter): ``"discounted"`` is the paper's ``r_max / (1 - gamma)`` (the value of
being paid the level's largest reward ``r_max`` at every step; ``r_max`` itself where
``r_max <= 0``, since an episode may end after one step), ``"once"`` is ``r_max`` (the most a
single step pays: a bound on every return where positive rewards end the episode, as on every
level here), or a number. ``r_max`` and ``r_min`` are read off the exact model's rewards.

**Planning** is incremental (asynchronous value iteration, warm-started): when a pair's model
changes, its Q is recomputed, and a state whose value then moves by more than ``tol`` passes the
change on to the pairs that lead to it, until no value moves by more than ``tol``. Where one
replan moves the value of one state again and again (a cycle of the greedy policy, stochastic
transitions: a geometric convergence), it finishes with policy iteration from the current
values, each policy evaluated by a sparse linear solve. The Q values are those of the stationary
discounted problem (the planner ignores the episode cap, which only binds on levels whose paths
are near it). The planner and its bounds are in :mod:`erpo_torchrl.baselines.incremental_planning`
(:class:`IncrementalPlanner`, :func:`value_bounds`).

**The reported policy** is the greedy policy on what is known: the argmax of the Q of the same
empirical model (the known pairs of R-max, the visited pairs of MBIE-EB) without optimism and
without bonus, every other pair worth the lowest return possible (``r_min / (1 - gamma)``, or
``r_min`` where ``r_min >= 0``), so that it follows known routes only; it is planned by a second
incremental planner at the same replans, so it too changes only at a replan. It is the table
of the result (``policy``), and ``final_return``, ``greedy_return``, ``converged`` and
``frames_to_converge`` are its exact returns, as for every other baseline; the exact return of
the optimistic acting policy at the end is ``acting_return``.

**Ties and the base policy.** Values within ``tie_tolerance`` of a row's best are ties. Without
a base policy (``rmax``, ``mbie-eb``) the acting policy breaks ties uniformly at random (a fresh
draw at every step) and the reported one by the lowest action index. With the base policy
``pi_star`` (``rmax-b``, ``mbie-eb-b``: its action ``b(s) = argmax pi_star(s)``), both pick
``b(s)`` whenever it is among the tied best actions of ``s`` (otherwise the acting policy draws
among them and the reported one takes the lowest index). So at a state none of whose pairs is
known yet every action ties at ``v_max`` and the base action is tried first; after it, the other
unknown actions of that state still tie at ``v_max`` above the now known base action (R-max's
exploration is unchanged: the base policy orders it, it does not shorten it); and the reported
policy follows ``b(s)`` wherever the known model does not show a strictly better action,
including every state of which nothing is known. The base policy gives no values: nothing of
the base level's model is used.

**Stepping.** These learners change their policy only at replans, so they are not run through a
TorchRL collector: they step the level's exact model directly (``tabular_model(env_id)``: the
next state drawn from its ``transitions[s, a]``, the reward and the terminated flag of that
outcome), one Python step per frame, ``num_envs`` copies in turn sharing one model (R-max's is
one copy), each starting from the level's start distribution and truncated at its episode cap
``max_steps`` (the truncated transition is learned from as an ordinary, non-terminal one). One
seed gives one stream of uniforms (``numpy.random.default_rng(seed)``) for the starts, the
outcomes and the tie draws: the same seed gives the same run.

**Evaluation at frame resolution.** The reported policy is evaluated exactly on the level's
model (:class:`~erpo_torchrl.baselines.change_evaluation.ChangeEvaluation`, an
:class:`~erpo_torchrl.trainers.ExactEvaluation` of one-hot tables) at frame 0 and at every frame
at which it changes (and, for the learning curve, every ``eval_interval_frames`` frames), so
``frames_to_converge`` is the exact frame from which it stayed within 1% of ``V*``.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from functools import partial

import numpy as np
import torch

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.change_evaluation import ChangeEvaluation
from erpo_torchrl.baselines.common import (
    Stopwatch,
    check_level_size,
    make_result,
    positive_float,
    positive_int,
    start_evaluation,
)
from erpo_torchrl.baselines.incremental_planning import IncrementalPlanner, value_bounds
from erpo_torchrl.baselines.skeleton import BaselineSetup
from erpo_torchrl.envs import base_policy, tabular_model
from erpo_torchrl.tabular import TabularModel, evaluate_policy

__all__ = [
    "ALGOS",
    "ChangeEvaluation",
    "IncrementalPlanner",
    "ModelBasedExplorer",
    "explore",
    "train_rmax",
    "value_bounds",
]

#: the ``--algo`` names of this module, and each one's rule and whether it has the base policy
ALGOS = {"rmax": ("rmax", False), "rmax-b": ("rmax", True),
         "mbie-eb": ("mbie-eb", False), "mbie-eb-b": ("mbie-eb", True)}


class ModelBasedExplorer:
    """The learner of R-max and MBIE-EB: the empirical model, its two planners (optimistic for
    acting, pessimistic for the reported policy), its replanning rule and its tie-breaking (see
    the module's docstring for the rules).

    Args:
        n_states (int): number of states. n_actions (int): number of actions.

    Keyword Args:
        gamma (float): the discount.
        lower (float): the lowest return possible (the reported planner's unknown pairs).
        upper (float): ``v_max``, the acting planner's unknown pairs and its cap.
        rule (str): ``"rmax"`` or ``"mbie-eb"``.
        m (int): R-max's visits before a pair is known. Default: 1.
        bonus_scale (float): MBIE-EB's ``beta`` in reward units (the bonus is
            ``bonus_scale / sqrt(n)``). Default: 0.
        base_actions (list of int, optional): the base policy's action at every state.
        tol (float): the planners' tolerance. Default: 1e-8.
        tie_tolerance (float, optional): Q values this close to a row's best are ties.
            Default: ``max(1e-9 * max(1, |lower|, |upper|), 10 * tol / (1 - gamma))``.

    Examples:
        >>> explorer = ModelBasedExplorer(3, 2, gamma=0.9, lower=0.0, upper=10.0)
        >>> explorer.act(0, 0.0), explorer.act(0, 0.99)  # both unknown: a tie, drawn
        (0, 1)
        >>> explorer.observe(0, 1, reward=0.0, next_state=1, terminated=False)  # known now
        False
        >>> explorer.acting.q_value(0, 1), explorer.known.q_value(0, 1)  # 0 + 0.9 * (10 or 0)
        (9.0, 0.0)
        >>> explorer.act(0, 0.99)  # the unknown action 0 (10) over the known one
        0
    """

    def __init__(
        self, n_states: int, n_actions: int, *, gamma: float, lower: float, upper: float,
        rule: str = "rmax", m: int = 1, bonus_scale: float = 0.0,
        base_actions: list[int] | None = None, tol: float = 1e-8,
        tie_tolerance: float | None = None,
    ) -> None:
        if rule not in ("rmax", "mbie-eb"):
            raise ValueError(f"rule must be 'rmax' or 'mbie-eb', got {rule!r}.")
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"m must be a positive integer, got {m!r}.")
        if base_actions is not None:
            base_actions = [int(a) for a in base_actions]
            if len(base_actions) != n_states or not all(0 <= a < n_actions for a in base_actions):
                raise ValueError(f"base_actions must be {n_states} actions in [0, {n_actions}).")
        self.n_states, self.n_actions = n_states, n_actions
        self.rule, self.m, self.bonus_scale = rule, m, float(bonus_scale)
        self.base_actions = base_actions
        self.acting = IncrementalPlanner(n_states, n_actions, gamma=gamma, unknown_value=upper,
                                         lower=lower, upper=upper, tol=tol)
        self.known = IncrementalPlanner(n_states, n_actions, gamma=gamma, unknown_value=lower,
                                        lower=lower, upper=upper, tol=tol)
        if tie_tolerance is None:
            scale = max(1.0, abs(lower), abs(upper))
            tie_tolerance = max(1e-9 * scale, 10 * tol / max(1.0 - gamma, 1e-3))
        self.tie_tolerance = float(tie_tolerance)
        pairs = n_states * n_actions
        self.counts = [0] * pairs  # visits
        self._samples = [0] * pairs  # visits in the model (R-max keeps its first m)
        self._outcomes: list[dict[tuple[int, bool], int]] = [{} for _ in range(pairs)]
        self._reward_sums = [0.0] * pairs
        self.replans = 0
        self.greedy = [self._greedy_action(s) for s in range(n_states)]

    # the empirical model
    def empirical(self, state: int, action: int) -> tuple[float, list[tuple[int, float]], int]:
        """``(mean reward, [(next state, probability)] of the continuing outcomes, visits)`` of
        the pair's observations in the model (all of them; R-max's first ``m``), ``(0.0, [], 0)``
        unvisited."""
        i = state * self.n_actions + action
        n = self._samples[i]
        if n == 0:
            return 0.0, [], 0
        successors = [(s, c / n) for (s, done), c in self._outcomes[i].items() if not done]
        return self._reward_sums[i] / n, successors, n

    def is_known(self, state: int, action: int) -> bool:
        """Whether the planners have a model of the pair (R-max: ``m`` visits; MBIE-EB: one)."""
        return self.counts[state * self.n_actions + action] >= (
            self.m if self.rule == "rmax" else 1)

    def observe(self, state: int, action: int, *, reward: float, next_state: int,
                terminated: bool) -> bool:
        """Learns one transition; replans where the rule says so. Returns whether the reported
        policy changed."""
        i = state * self.n_actions + action
        n = self.counts[i] + 1
        if self.rule == "rmax" and n > self.m:
            self.counts[i] = n  # known: its model stays that of its first m visits
            return False
        self.counts[i] = self._samples[i] = n
        key = (int(next_state), bool(terminated))
        outcomes = self._outcomes[i]
        outcomes[key] = outcomes.get(key, 0) + 1
        self._reward_sums[i] += float(reward)
        if self.rule == "rmax":
            replan = n == self.m
        else:
            replan = n & (n - 1) == 0  # a power of two
        return self._replan(state, action) if replan else False

    def _replan(self, state: int, action: int) -> bool:
        reward, successors, n = self.empirical(state, action)
        bonus = self.bonus_scale / math.sqrt(n) if self.rule == "mbie-eb" else 0.0
        self.acting.set_pair(state, action, reward=reward, successors=successors, bonus=bonus)
        touched = self.known.set_pair(state, action, reward=reward, successors=successors)
        self.replans += 1
        changed = False
        for s in touched:
            a = self._greedy_action(s)
            if a != self.greedy[s]:
                self.greedy[s] = a
                changed = True
        return changed

    # the policies
    def _ties(self, q: list[float], s: int) -> list[int]:
        row = q[s * self.n_actions:(s + 1) * self.n_actions]
        best = max(row) - self.tie_tolerance
        return [a for a, value in enumerate(row) if value >= best]

    def _greedy_action(self, s: int) -> int:
        ties = self._ties(self.known.q, s)
        if self.base_actions is not None and self.base_actions[s] in ties:
            return self.base_actions[s]
        return ties[0]

    def act(self, state: int, uniform: float) -> int:
        """The acting policy's action at ``state``; ``uniform`` in ``[0, 1)`` draws among ties."""
        ties = self._ties(self.acting.q, state)
        if len(ties) == 1:
            return ties[0]
        if self.base_actions is not None and self.base_actions[state] in ties:
            return self.base_actions[state]
        return ties[min(int(uniform * len(ties)), len(ties) - 1)]

    def reported_table(self) -> torch.Tensor:
        """``[S, A]`` the reported policy (greedy on what is known; one-hot rows)."""
        return torch.nn.functional.one_hot(
            torch.tensor(self.greedy), self.n_actions).to(torch.float32)

    def acting_table(self) -> torch.Tensor:
        """``[S, A]`` the acting policy's probabilities (ties shared, as :meth:`act` draws)."""
        table = torch.zeros(self.n_states, self.n_actions, dtype=torch.float64)
        for s in range(self.n_states):
            ties = self._ties(self.acting.q, s)
            if self.base_actions is not None and self.base_actions[s] in ties:
                ties = [self.base_actions[s]]
            table[s, ties] = 1.0 / len(ties)
        return table

class _Outcomes:
    """The exact model as Python lists, for stepping one pair at a time."""

    def __init__(self, model: TabularModel) -> None:
        S, A, K = model.n_states, model.n_actions, model.n_successors
        P = model.next_probs.detach().double().reshape(S * A, K)
        index = model.next_states.detach().reshape(S * A, K)
        R = model.next_rewards.detach().double().reshape(S * A, K)
        T = model.next_terminated.detach().reshape(S * A, K)
        self.next_states, self.thresholds, self.rewards, self.terminated = [], [], [], []
        for i in range(S * A):
            # the pair's outcomes in the order of their next states, as drawn from the start
            real = torch.nonzero(P[i] > 0).flatten()
            real = real[index[i, real].argsort()]
            self.next_states.append(index[i, real].tolist())
            self.thresholds.append(torch.cumsum(P[i, real], 0)[:-1].tolist())
            self.rewards.append(R[i, real].tolist())
            self.terminated.append(T[i, real].tolist())
        start = torch.nonzero(model.start > 0).flatten()
        self.start_states = start.tolist()
        self.start_thresholds = torch.cumsum(model.start[start].double(), 0)[:-1].tolist()


def explore(
    model: TabularModel, learner: ModelBasedExplorer, *, total_frames: int, seed: int,
    num_envs: int = 1, on_change=None, every: int | None = None, on_every=None,
    stop_at=None,
) -> int:
    """Runs ``learner`` on ``num_envs`` copies of ``model`` (stepped in turn) for
    ``total_frames`` frames; returns the frames run.

    Args:
        model: the exact model stepped (start distribution, episode cap ``max_steps``).
        learner: acts and learns.
        total_frames: the budget.
        seed: seeds the one stream of uniforms (starts, outcomes, ties).
        num_envs: copies.
        on_change: ``on_change(frames)`` after every step that changed the reported policy.
        every: call ``on_every(frames)`` every ``every`` frames.
        stop_at: ``stop_at()`` gives the frame at which to stop early (checked after every
            call of ``on_change`` or ``on_every``; ``None``: never).
    """
    outcomes = _Outcomes(model)
    A = model.n_actions
    cap = model.max_steps
    rng = np.random.default_rng(seed)
    block: list[float] = []
    position = 0

    def uniform() -> float:
        nonlocal block, position
        if position == len(block):
            block, position = rng.random(8192).tolist(), 0
        position += 1
        return block[position - 1]

    def start_state() -> int:
        thresholds = outcomes.start_thresholds
        if not thresholds:
            return outcomes.start_states[0]
        return outcomes.start_states[bisect_right(thresholds, uniform())]

    states = [start_state() for _ in range(num_envs)]
    steps = [0] * num_envs
    next_states, thresholds_of = outcomes.next_states, outcomes.thresholds
    rewards_of, terminated_of = outcomes.rewards, outcomes.terminated
    act, observe = learner.act, learner.observe
    limit = total_frames if stop_at is None or stop_at() is None else min(total_frames, stop_at())
    next_every = every if every else total_frames + 1
    frames = 0
    copy = 0
    while frames < limit:
        s = states[copy]
        a = act(s, uniform())
        i = s * A + a
        thresholds = thresholds_of[i]
        k = bisect_right(thresholds, uniform()) if thresholds else 0
        s2, reward, done = next_states[i][k], rewards_of[i][k], terminated_of[i][k]
        changed = observe(s, a, reward=reward, next_state=s2, terminated=done)
        frames += 1
        steps[copy] += 1
        if done or (cap is not None and steps[copy] >= cap):
            states[copy], steps[copy] = start_state(), 0
        else:
            states[copy] = s2
        copy = copy + 1 if copy + 1 < num_envs else 0
        evaluated = False
        if changed and on_change is not None:
            on_change(frames)
            evaluated = True
        if frames >= next_every:
            next_every += every
            on_every(frames)
            evaluated = True
        if evaluated and stop_at is not None:
            stop = stop_at()
            limit = total_frames if stop is None else min(total_frames, max(stop, frames))
    return frames


def _learner(env_id: str, model, algo: str, hp: dict) -> ModelBasedExplorer:
    """The explorer of ``algo`` on ``env_id``'s model, with the hyperparameters ``hp``."""
    rule, with_base = ALGOS[algo]
    lower, upper = value_bounds(model, hp["v_max"])
    possible = model.next_rewards[model.next_probs > 0]
    reward_range = float(possible.max() - possible.min())
    beta = positive_float(hp, "beta", allow_zero=True)
    return ModelBasedExplorer(
        model.n_states, model.n_actions, gamma=model.gamma, lower=lower, upper=upper, rule=rule,
        m=positive_int(hp, "m"), bonus_scale=beta * reward_range, tol=positive_float(hp, "tol"),
        base_actions=base_policy(env_id).argmax(-1).tolist() if with_base else None,
    )


def _stop_frame(run: BaselineSetup, evaluation: ChangeEvaluation) -> int | None:
    """The frame at which the run ends, once its reported policy has converged: at once with
    ``stop_when_converged``, ``stop_when_stable`` frames later with that; ``None``: not yet."""
    converged = evaluation.frames_to_converge
    if converged is None:
        return None
    if run.stop_when_converged:
        evaluation.stopped_by = evaluation.STOP_REASON
        return converged
    if run.stop_when_stable is not None:
        return converged + run.stop_when_stable
    return None


def train_rmax(env_id: str, *, algo: str = "rmax", backend: str = "tabular",
               **options) -> dict:
    """R-max or MBIE-EB on ``env_id`` (``--algo rmax``, ``rmax-b``, ``mbie-eb``,
    ``mbie-eb-b``; the rules are in the module's docstring); the reported policy evaluated
    exactly at every change.

    Args:
        env_id: a registered level.
        algo: one of :data:`ALGOS`.
        backend: ``"tabular"`` only: these learners step the level's exact model themselves.
        **options: the run's other options, those of
            :class:`~erpo_torchrl.baselines.skeleton.BaselineSetup`: ``seed``, ``hparams``
            (overrides of ``hparams/rmax.yaml``), ``logger`` (gets ``eval/return`` at every
            evaluation), ``progress_bar`` (ignored: a run takes seconds),
            ``stop_when_stable``, ``stop_when_converged``.

    Returns:
        The dict of :func:`~erpo_torchrl.baselines.common.make_result` (``updates``: the
        replans), with ``acting_return`` (the exact return of the acting policy at the end),
        ``known_pairs`` and ``planner_backups``.

    Raises:
        ValueError: for a bad hyperparameter (naming it and its value) or backend.

    Examples:
        >>> from erpo_torchrl.baselines.rmax import train_rmax
        >>> result = train_rmax("erpo/FrozenLake-L1-v0", algo="rmax-b",
        ...                     hparams={"total_frames": 4096})
        >>> result["converged"], result["frames_to_converge"] < 4096
        (True, True)
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {algo!r}.")
    run = BaselineSetup(env_id=env_id, algo=algo, backend=backend, **options)
    if backend != "tabular":
        raise ValueError(f"{algo} steps the level's tabular model itself: backend must be "
                         f"'tabular', got {backend!r}.")
    hp = run.load_hparams("rmax")
    num_envs = positive_int(hp, "num_envs")
    total_frames = positive_int(hp, "total_frames")
    eval_interval = positive_int(hp, "eval_interval_frames")
    model = tabular_model(env_id)
    check_level_size(env_id, model)
    learner = _learner(env_id, model, algo, hp)
    table = [learner.reported_table()]
    evaluation = ChangeEvaluation(model, lambda: table[0])
    logger = run.logger

    def record(frames: int) -> None:
        entry = evaluation.evaluate(frames)
        if logger is not None:
            logger.log_scalar("eval/return", entry["return"], step=frames)
            logger.log_scalar("eval/greedy_return", entry["greedy_return"], step=frames)

    def on_change(frames: int) -> None:
        table[0] = learner.reported_table()
        record(frames)

    initial = start_evaluation(evaluation)
    clock = Stopwatch()
    frames = explore(model, learner, total_frames=total_frames, seed=run.seed,
                     num_envs=num_envs, on_change=on_change, every=eval_interval,
                     on_every=record, stop_at=partial(_stop_frame, run, evaluation))
    wall_s = clock()
    if frames < total_frames and evaluation.stopped_by is None:
        evaluation.stopped_by = evaluation.STABLE_REASON
    acting_return = evaluate_policy(model, learner.acting_table())
    known = sum(learner.is_known(s, a) for s in range(model.n_states)
                for a in range(model.n_actions))
    return make_result(
        env_id=env_id, algo=algo, seed=run.seed, frames=frames, wall_s=wall_s,
        evaluation=evaluation, updates=learner.replans, backend=backend, hparams=hp,
        initial_policy=initial,
        extra={"acting_return": acting_return, "known_pairs": known,
               "planner_backups": learner.acting.backups + learner.known.backups},
    )


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_rmax, name="rmax",
                  summary="R-max: greedy on the empirical model, unknown pairs at v_max",
                  hparams="rmax", keywords={"algo": "rmax"})
register_baseline(train_rmax, name="rmax-b", summary="R-max, ties broken towards the base policy",
                  hparams="rmax", keywords={"algo": "rmax-b"})
register_baseline(train_rmax, name="mbie-eb",
                  summary="MBIE-EB: the empirical model plus a bonus beta/sqrt(n)", hparams="rmax",
                  keywords={"algo": "mbie-eb"})
register_baseline(train_rmax, name="mbie-eb-b",
                  summary="MBIE-EB, ties broken towards the base policy", hparams="rmax",
                  keywords={"algo": "mbie-eb-b"})
