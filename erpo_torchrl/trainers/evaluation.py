"""Exact evaluation of a tabular policy during training, on the environment's tabular model."""

from __future__ import annotations

from typing import Any

import torch
from torchrl.trainers import TrainerHookBase

from erpo_torchrl.tabular import TabularModel, evaluate_policy, greedy_policy, value_iteration

__all__ = ["ExactEvaluation", "is_converged"]


def is_converged(value: float, optimal: float, rel_tol: float = 0.01) -> bool:
    """Whether ``value`` lies within ``rel_tol * |optimal|`` of ``optimal``."""
    return abs(value - optimal) <= rel_tol * abs(optimal)


class ExactEvaluation(TrainerHookBase):
    """Evaluates the policy exactly on the tabular model after every ``interval`` updates.

    It records, against the collected frames, the exact expected return of the training policy
    (``return``) and of its greedy policy (``greedy_return``), and measures ``frames_to_converge``:
    the frames collected at the first evaluation from which the greedy return stayed within
    ``rel_tol`` of ``V*`` up to the latest evaluation (``None`` while it is not).

    Args:
        model (TabularModel): the exact model of the environment being trained on.
        policy_getter (callable): returns the ``[S, A]`` table to evaluate, e.g.
            ``policy.training_policy`` of a :class:`~erpo_torchrl.modules.TabularPolicy`.

    Keyword Args:
        interval (int): evaluate after every ``interval``-th call. Default: 1.
        rel_tol (float): relative tolerance of convergence. Default: 0.01.
        stop_at_optimum (bool): ask the trainer to stop as soon as the greedy policy is within
            ``rel_tol`` of ``V*`` (the time to reach the optimum, measured with the exact model as
            the judge; the run then says nothing about staying there). Default: ``False``.
    """

    STOP_REASON = "exact optimum reached"

    def __init__(
        self,
        model: TabularModel,
        policy_getter,
        *,
        interval: int = 1,
        rel_tol: float = 0.01,
        stop_at_optimum: bool = False,
    ) -> None:
        if isinstance(interval, bool) or not isinstance(interval, int) or interval < 1:
            raise ValueError(f"interval must be a positive integer, got {interval!r}.")
        if not isinstance(stop_at_optimum, bool):
            raise ValueError(f"stop_at_optimum must be True or False, got {stop_at_optimum!r}.")
        self.stop_at_optimum = stop_at_optimum
        self.model = model
        self.policy_getter = policy_getter
        self.interval = interval
        self.rel_tol = rel_tol
        self.optimal_return = value_iteration(model).optimal_return
        self.history: list[dict[str, float]] = []
        self.frames_to_converge: int | None = None
        self._calls = 0
        self._trainer = None
        self._last = None

    def evaluate(self, frames: int) -> dict[str, float]:
        """Evaluates the current policy now and records it at ``frames``."""
        table = self.policy_getter().detach().double()
        last = self._last
        if last is not None and torch.equal(table, last[0]):
            ret, greedy = last[2:]  # batches without an update leave the table as it was
        else:
            ret = evaluate_policy(self.model, table)
            actions = table.argmax(-1)
            if last is not None and torch.equal(actions, last[1]):
                greedy = last[3]  # most updates leave the greedy policy as it was
            else:
                greedy = evaluate_policy(self.model, greedy_policy(table))
            self._last = (table.clone(), actions, ret, greedy)
        if is_converged(greedy, self.optimal_return, self.rel_tol):
            if self.frames_to_converge is None:
                self.frames_to_converge = frames
        else:
            self.frames_to_converge = None
        record = {"frames": frames, "return": ret, "greedy_return": greedy}
        self.history.append(record)
        return record

    @property
    def min_greedy_return(self) -> float | None:
        """The lowest greedy return of every evaluation so far (``None`` before the first): on a
        level where the base policy is still optimal, the harm a run did on its way."""
        return min((r["greedy_return"] for r in self.history), default=None)

    def __call__(self, batch: Any = None) -> dict[str, float] | None:
        self._calls += 1
        if self._calls % self.interval:
            return None
        record = self.evaluate(self._trainer.collected_frames)
        if self.stop_at_optimum and self.frames_to_converge is not None:
            self._trainer.request_stop(self.STOP_REASON)
        return {"eval/return": record["return"], "eval/greedy_return": record["greedy_return"]}

    def register(self, trainer, name: str = "exact_evaluation") -> None:
        self._trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {
            "history": list(self.history),
            "frames_to_converge": self.frames_to_converge,
            "calls": self._calls,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.history = list(state_dict["history"])
        self.frames_to_converge = state_dict["frames_to_converge"]
        self._calls = int(state_dict["calls"])

