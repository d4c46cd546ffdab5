"""The result of one run, of ERPO and of every baseline alike: :class:`RunResult`."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from erpo_torchrl.trainers import ExactEvaluation

__all__ = ["RunResult", "exact_returns"]


@dataclass(kw_only=True, eq=False)
class RunResult(Mapping):
    """What a run reports: the same fields for ERPO (:func:`~erpo_torchrl.run.adapt`) and for
    every baseline (:func:`~erpo_torchrl.baselines.train_baseline`), measured the same way.

    It reads as the dict it stands for (``result["frames"]``, ``"curve" in result``,
    ``result.get(...)``, ``result.keys()``, ``{**result}``); :meth:`to_dict` is that dict, the
    one the run functions return and ``erpo train --json`` prints. The optional fields below are
    keys of the dict only where they are set (not ``None``, or not empty).

    Attributes:
        env: the env id the run was on.
        algo: ``"erpo"``, or the baseline's name (``"ppo"``, ``"qlearning-b"``, ...).
        seed: the run's seed.
        frames: the frames collected.
        frames_to_converge: the frames at the first evaluation from which the greedy policy
            stayed within 1% of ``V*``; ``None`` if it never did (or without a model).
        wall_s: the training's wall-clock seconds, rounded to milliseconds.
        final_return: the exact return of the training policy at the end.
        greedy_return: the exact return of its greedy policy.
        optimal_return: ``V*``, the optimum of the env's tabular model (``None`` without one).
        base_return: the exact return of the base policy.
        converged: whether ``greedy_return`` is within 1% of ``V*`` (``None`` without a model).
        min_greedy_return: the lowest greedy return of any evaluation (``None`` without a
            model).
        table_sha256: the digest of the final training policy's table.
        updates: the policy updates (ERPO's replicator steps, a baseline's optimizer steps).
        stopped_by: what ended the run, e.g. ``"frame budget"`` or ``"stopping rule"``.
        gamma: the discount the returns are computed with.
        max_steps: the episode cap (``None``: uncapped).
        backend: ``"tabular"`` or ``"gym"``.
        config: the run's settings: ERPO's options, or a baseline's hyperparameters.
        policy: the final policy: ERPO's :class:`~erpo_torchrl.modules.TabularPolicy`, a
            baseline's ``[S, A]`` table.
        evaluation: optional, ERPO only: ``"exact"`` or ``"monte-carlo"`` (an env with no
            model, whose returns are then estimates).
        estimates: optional: the standard errors and settings of Monte-Carlo estimates
            (``final_return_stderr``, ..., ``mc_episodes``, ``mc_max_steps``), first keys of
            the dict.
        curve: optional: the exact evaluations (``frames``, ``return``, ``greedy_return``).
        initial_policy: optional, baselines only: the ``[S, A]`` table training started from.
        pretrain_frames: optional: the frames a warm-started baseline trained before the
            new level.
        extra: optional: keys of one algorithm only (R-max's ``acting_return``, ...), last
            keys of the dict.
    """

    env: str
    algo: str
    seed: int
    frames: int
    frames_to_converge: int | None
    wall_s: float
    final_return: float
    greedy_return: float
    optimal_return: float | None
    base_return: float
    converged: bool | None
    min_greedy_return: float | None
    table_sha256: str
    updates: int
    stopped_by: str
    gamma: float
    max_steps: int | None
    backend: str
    config: dict
    policy: Any
    evaluation: str | None = None
    estimates: dict[str, Any] = field(default_factory=dict)
    curve: dict | None = None
    initial_policy: torch.Tensor | None = None
    pretrain_frames: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The result as a plain dict, its keys in a fixed order (the optional ones only where
        set); the values are the fields themselves, not copies."""
        out = dict(self.estimates)
        if self.evaluation is not None:
            out["evaluation"] = self.evaluation
        out.update(
            env=self.env, algo=self.algo, seed=self.seed, frames=self.frames,
            frames_to_converge=self.frames_to_converge, wall_s=self.wall_s,
            final_return=self.final_return, greedy_return=self.greedy_return,
            optimal_return=self.optimal_return, base_return=self.base_return,
            converged=self.converged, min_greedy_return=self.min_greedy_return,
            table_sha256=self.table_sha256, updates=self.updates, stopped_by=self.stopped_by,
            gamma=self.gamma, max_steps=self.max_steps, backend=self.backend, config=self.config,
        )
        if self.curve is not None:
            out["curve"] = self.curve
        out["policy"] = self.policy
        if self.initial_policy is not None:
            out["initial_policy"] = self.initial_policy
        if self.pretrain_frames is not None:
            out["pretrain_frames"] = self.pretrain_frames
        out.update(self.extra)
        return out

    # read as the dict of to_dict (Mapping adds get, keys, items, values, `in` and ==)
    def __getitem__(self, key: str) -> Any:
        return self.to_dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())


def exact_returns(evaluation: ExactEvaluation, *, frames: int,
                  base_policy: torch.Tensor) -> dict[str, Any]:
    """The fields of a :class:`RunResult` that the run's exact evaluation gives, after a last
    evaluation at ``frames``: ``frames_to_converge``, the returns (``base_return``: of
    ``base_policy``, on the evaluation's model), ``converged``, ``min_greedy_return`` and
    ``curve``."""
    from erpo_torchrl.tabular import evaluate_policy
    from erpo_torchrl.trainers import is_converged

    final = evaluation.evaluate(frames)
    return {
        "frames_to_converge": evaluation.frames_to_converge,
        "final_return": final["return"],
        "greedy_return": final["greedy_return"],
        "optimal_return": evaluation.optimal_return,
        "base_return": evaluate_policy(evaluation.model, base_policy),
        "converged": is_converged(final["greedy_return"], evaluation.optimal_return),
        "min_greedy_return": evaluation.min_greedy_return,
        "curve": evaluation.curve(),
    }
