"""Exact evaluation of a tabular policy during training, on the environment's tabular model."""

from __future__ import annotations

from typing import Any

import torch
from torchrl.trainers import TrainerHookBase

from erpo_torchrl.tabular import TabularModel, evaluate_policy, greedy_policy, value_iteration

__all__ = [
    "MONTE_CARLO_EPISODES",
    "UNCAPPED_LIMIT",
    "EpisodeEndWatch",
    "ExactEvaluation",
    "NoEpisodeEndedError",
    "episode_cap",
    "is_converged",
    "monte_carlo_estimates",
    "monte_carlo_return",
]


def is_converged(value: float, optimal: float, rel_tol: float = 0.01) -> bool:
    """Whether ``value`` lies within ``rel_tol * |optimal|`` of ``optimal``."""
    return abs(value - optimal) <= rel_tol * abs(optimal)


class ExactEvaluation(TrainerHookBase):
    """Evaluates the policy exactly on the tabular model after every ``interval`` updates, and
    its greedy policy also after every other update that changed it.

    It records, against the collected frames, the exact expected return of the training policy
    (``return``; at a record of a greedy change between two evaluations, the last one evaluated)
    and of its greedy policy (``greedy_return``), and measures ``frames_to_converge``: the
    frames collected at the first record from which the greedy return stayed within ``rel_tol``
    of ``V*`` up to the latest record (``None`` while it is not). Since every change of the
    greedy policy is recorded, that is the frame of the batch whose update made it optimal for
    good, whatever ``interval`` is.

    Args:
        model (TabularModel): the exact model of the environment being trained on.
        policy_getter (callable): returns the ``[S, A]`` table to evaluate, e.g.
            ``policy.training_policy`` of a :class:`~erpo_torchrl.modules.TabularPolicy`.
        greedy_getter (callable, optional): returns the table whose greedy policy is the one
            reported (``ERPOLoss.reported_policy``: under ``credit="model"`` the improved table,
            not the behaviour that explores around it). Default: ``policy_getter``.

    Keyword Args:
        interval (int): evaluate after every ``interval``-th call. Default: 1.
        rel_tol (float): relative tolerance of convergence. Default: 0.01.
        stop_at_optimum (bool): ask the trainer to stop as soon as the greedy policy is within
            ``rel_tol`` of ``V*`` (the time to reach the optimum, measured with the exact model as
            the judge; the run then says nothing about staying there). Default: ``False``.
        stop_when_stable (int, optional): ask the trainer to stop once the greedy policy has
            stayed within ``rel_tol`` of ``V*`` for this many frames (a benchmark's cell:
            ``frames_to_converge`` is then known, and the rest of the budget would only
            confirm it). Default: ``None`` (never).
    """

    STOP_REASON = "exact optimum reached"
    STABLE_REASON = "stable at the optimum"

    def __init__(
        self,
        model: TabularModel,
        policy_getter,
        greedy_getter=None,
        *,
        interval: int = 1,
        rel_tol: float = 0.01,
        stop_at_optimum: bool = False,
        stop_when_stable: int | None = None,
    ) -> None:
        if isinstance(interval, bool) or not isinstance(interval, int) or interval < 1:
            raise ValueError(f"interval must be a positive integer, got {interval!r}.")
        if stop_when_stable is not None and (isinstance(stop_when_stable, bool) or not isinstance(
                stop_when_stable, int) or stop_when_stable < 0):
            raise ValueError("stop_when_stable must be None or an integer >= 0, got "
                             f"{stop_when_stable!r}.")
        self.stop_when_stable = stop_when_stable
        self.stopped_by: str | None = None  # the reason this hook asked the trainer to stop
        if not isinstance(stop_at_optimum, bool):
            raise ValueError(f"stop_at_optimum must be True or False, got {stop_at_optimum!r}.")
        self.stop_at_optimum = stop_at_optimum
        self.model = model
        self.policy_getter = policy_getter
        self.greedy_getter = greedy_getter or policy_getter
        self.interval = interval
        self.rel_tol = rel_tol
        self.optimal_return = value_iteration(model).optimal_return
        self.history: list[dict[str, float]] = []
        self.frames_to_converge: int | None = None
        self._calls = 0
        self._trainer = None
        self._last = None

    def evaluate(self, frames: int, *, training: bool = True) -> dict[str, float]:
        """Evaluates the current policy now and records it at ``frames``; with ``training``
        false only its greedy policy (the training policy's return is the last one evaluated,
        which needs an evaluation before)."""
        table = self.policy_getter().detach().double()
        reported = self.greedy_getter().detach().double()
        last = self._last
        if last is not None and (not training or torch.equal(table, last[0])):
            ret = last[2]  # batches without an update leave the table as it was
            table = last[0]
        else:
            ret = evaluate_policy(self.model, table)
        actions = reported.argmax(-1)
        if last is not None and torch.equal(actions, last[1]):
            greedy = last[3]  # most updates leave the greedy policy as it was
        else:
            greedy = evaluate_policy(self.model, greedy_policy(reported))
        self._last = (table.clone(), actions, ret, greedy)
        return self.record_returns(frames, ret, greedy)

    def record_returns(self, frames: int, ret: float, greedy: float) -> dict[str, float]:
        """Records the returns of an evaluation at ``frames`` (the training policy's ``ret``, its
        greedy policy's ``greedy``): updates ``frames_to_converge`` and the history, and returns
        the record."""
        if is_converged(greedy, self.optimal_return, self.rel_tol):
            if self.frames_to_converge is None:
                self.frames_to_converge = frames
        else:
            self.frames_to_converge = None
        record = {"frames": frames, "return": ret, "greedy_return": greedy}
        self.history.append(record)
        return record

    def curve(self) -> dict[str, list]:
        """The history as three lists: ``frames``, ``return`` (the training policy) and
        ``greedy_return``, one entry per evaluation (the learning curve of a run)."""
        return {key: [record[key] for record in self.history]
                for key in ("frames", "return", "greedy_return")}

    @property
    def min_greedy_return(self) -> float | None:
        """The lowest greedy return of every evaluation so far (``None`` before the first): on a
        level where the base policy is still optimal, the harm a run did on its way."""
        return min((r["greedy_return"] for r in self.history), default=None)

    def __call__(self, batch: Any = None) -> dict[str, float] | None:
        self._calls += 1
        if self._calls % self.interval:
            # between two evaluations: the greedy policy alone, if it changed (frames to
            # converge at the resolution of the policy's own changes, whatever the interval)
            last = self._last
            if last is not None and torch.equal(self.greedy_getter().argmax(-1), last[1]):
                return None
            record = self.evaluate(self._trainer.collected_frames, training=last is None)
        else:
            record = self.evaluate(self._trainer.collected_frames)
        if self.frames_to_converge is not None:
            if self.stop_at_optimum:
                self.stopped_by = self.STOP_REASON
            elif self.stop_when_stable is not None and (
                    record["frames"] - self.frames_to_converge >= self.stop_when_stable):
                self.stopped_by = self.STABLE_REASON
            if self.stopped_by is not None:
                self._trainer.request_stop(self.stopped_by)
        return {"eval/return": record["return"], "eval/greedy_return": record["greedy_return"]}

    def register(self, trainer, name: str = "exact_evaluation") -> None:
        self._trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        # the history as three tensors: a checkpoint of a long run writes them as bytes, where
        # a list of dicts costs a serialised object per evaluation
        history = self.history
        return {
            "history": {
                "frames": torch.tensor([r["frames"] for r in history], dtype=torch.long),
                "return": torch.tensor([r["return"] for r in history], dtype=torch.float64),
                "greedy_return": torch.tensor([r["greedy_return"] for r in history],
                                              dtype=torch.float64),
            },
            "frames_to_converge": self.frames_to_converge,
            "calls": self._calls,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        history = state_dict["history"]
        if isinstance(history, dict):
            history = [{"frames": int(f), "return": float(r), "greedy_return": float(g)}
                       for f, r, g in zip(history["frames"].tolist(), history["return"].tolist(),
                                          history["greedy_return"].tolist())]
        self.history = list(history)
        self.frames_to_converge = state_dict["frames_to_converge"]
        self._calls = int(state_dict["calls"])


def monte_carlo_return(
    make_env, table: torch.Tensor, *, episodes: int, gamma: float, seed: int = 0,
    greedy: bool = False, max_steps: int = 10_000,
) -> tuple[float, float]:
    """The discounted return of a table's policy estimated from ``episodes`` episodes of a
    gymnasium env (for an env with no model, where :class:`ExactEvaluation` cannot be used).

    Args:
        make_env: makes the gymnasium env (``Discrete`` spaces).
        table: ``[S, A]`` the policy's probabilities.
        episodes: episodes averaged.
        gamma: the discount.
        seed: seeds the env's resets and the action draws.
        greedy: act with each row's most probable action instead of sampling.
        max_steps: a cap on the steps of an episode, for an env without its own.

    Returns:
        The mean and its standard error.

    Examples:
        >>> import gymnasium as gym, torch
        >>> from erpo_torchrl.trainers.evaluation import monte_carlo_return
        >>> make = lambda: gym.make("FrozenLake-v1", is_slippery=False)
        >>> down = torch.zeros(16, 4); down[:, 1] = 1  # always down: into a hole
        >>> monte_carlo_return(make, down, episodes=10, gamma=0.99)
        (0.0, 0.0)
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    probs = table.detach().double().cpu().numpy()
    cdf = np.cumsum(probs / probs.sum(-1, keepdims=True), axis=-1)
    env = make_env()
    returns = np.zeros(episodes)
    try:
        for episode in range(episodes):
            state, _ = env.reset(seed=seed + episode)
            discount, total = 1.0, 0.0
            for _ in range(max_steps):
                row = cdf[int(state)]
                action = int(probs[int(state)].argmax()) if greedy else int(
                    min(np.searchsorted(row, rng.random(), side="right"), len(row) - 1))
                state, reward, terminated, truncated, _ = env.step(action)
                total += discount * float(reward)
                discount *= gamma
                if terminated or truncated:
                    break
            returns[episode] = total
    finally:
        env.close()
    stderr = float(returns.std(ddof=1) / np.sqrt(episodes)) if episodes > 1 else float("nan")
    return float(returns.mean()), stderr


#: episodes of each Monte-Carlo estimate of a result (an env with no model)
MONTE_CARLO_EPISODES = 1_000
#: steps an episode of an env with no cap may take in an estimate; also the steps every env
#: copy of a run on such an env may go without an episode end
UNCAPPED_LIMIT = 10_000


def episode_cap(env_id: str) -> int | None:
    """The ``TimeLimit`` of a gymnasium id, ``None`` if it has none."""
    import gymnasium as gym

    return gym.spec(env_id).max_episode_steps


def monte_carlo_estimates(env_id: str, tables: dict[str, torch.Tensor], *, gamma: float,
                          seed: int = 0, greedy: tuple[str, ...] = ()
                          ) -> dict[str, tuple[float, float]]:
    """``{name: (mean, stderr)}`` of :func:`monte_carlo_return` for each table, from
    :data:`MONTE_CARLO_EPISODES` episodes of the gymnasium id ``env_id`` (its cap, else
    :data:`UNCAPPED_LIMIT` steps); the tables named in ``greedy`` act greedily."""
    import gymnasium as gym

    cap = episode_cap(env_id) or UNCAPPED_LIMIT
    return {name: monte_carlo_return(lambda: gym.make(env_id), table,
                                     episodes=MONTE_CARLO_EPISODES, gamma=gamma, seed=seed,
                                     greedy=name in greedy, max_steps=cap)
            for name, table in tables.items()}


class NoEpisodeEndedError(ValueError):
    """A run in which no episode ends: ERPO learns from whole episodes, so it learns nothing."""


class EpisodeEndWatch(TrainerHookBase):
    """Ends a run whose episodes do not end: an error once every env copy has gone ``limit``
    steps without a done flag (an env with no episode cap, or a cap over ``limit``: episodes
    that never finish give the paper's rule nothing to learn from), and :meth:`check` at the end
    of a run in which no episode ended at all (a cap longer than the frame budget).

    Registered at the trainer's ``batch_process`` stage; it reads ``("next", "done")`` of the
    collector's ``[num_envs, T]`` batches.

    Args:
        limit: steps of every env copy without an episode end after which the run stops.
        cap: the env's episode cap (``None``: it has none), named in the messages.
    """

    def __init__(self, *, limit: int, cap: int | None = None) -> None:
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise ValueError(f"limit must be a positive integer, got {limit!r}.")
        self.limit = limit
        self.cap = cap
        self.steps_without_end = 0
        self.steps = 0  # of every env copy, in all
        self.any_ended = False

    def __call__(self, batch):
        if self.any_ended and self.cap is not None:
            return batch  # a cap ends every episode: nothing more to watch
        done = batch.get(("next", "done"))
        done = done.reshape(*done.shape[: batch.batch_dims], -1).any(-1)
        steps = done.shape[-1] if done.dim() > 1 else done.numel()
        ended = bool(done.any())
        self.any_ended = self.any_ended or ended
        self.steps += steps
        self.steps_without_end = 0 if ended else self.steps_without_end + steps
        if self.steps_without_end >= self.limit:
            raise NoEpisodeEndedError(
                f"no episode ended in {self.steps_without_end} steps of any env copy: "
                f"{self._cap_text()}, so its episodes may never end; give it a shorter one "
                "(--max-steps, or register it with max_episode_steps)."
            )
        return batch

    def check(self) -> None:
        """Raises :class:`NoEpisodeEndedError` if no episode ended in the whole run."""
        if self.steps and not self.any_ended:
            raise NoEpisodeEndedError(
                f"no episode ended in the whole run ({self.steps} steps of each env copy; "
                f"{self._cap_text()}): ERPO learns from whole episodes, so the policy did not "
                "change; give a shorter cap (--max-steps) or more frames (--total-frames)."
            )

    def _cap_text(self) -> str:
        return ("the env has no episode cap (no TimeLimit)" if self.cap is None
                else f"the env's episode cap is {self.cap} steps")

    def register(self, trainer, name: str = "episode_end_watch") -> None:
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"steps_without_end": self.steps_without_end, "steps": self.steps,
                "any_ended": self.any_ended}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.steps_without_end = int(state_dict["steps_without_end"])
        self.steps = int(state_dict.get("steps", 0))  # absent from older checkpoints
        self.any_ended = bool(state_dict.get("any_ended", True))
