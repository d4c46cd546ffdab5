"""Hyperparameters of ERPO runs, with per-family defaults."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["PAPER_VALUES", "PRESETS", "ERPOConfig", "default_config"]


# fields of ERPOConfig that configure the run (collection, schedule start, evaluation), not ERPOLoss
_RUN_FIELDS = frozenset(
    {"total_frames", "num_envs", "frames_per_batch", "w", "eval_interval", "stop_at_optimum"}
)


@dataclass
class ERPOConfig:
    """Everything an ERPO run needs besides the environment id and the seed.

    The objective's options are documented in :class:`~erpo_torchrl.objectives.ERPOLoss` and
    ``docs/algorithm.md``.
    """

    total_frames: int = 250_000
    num_envs: int = 30
    frames_per_batch: int = 300
    episodes_per_batch: int = 30
    w: float = 0.3
    alpha: float = 3.0
    nu: float = 0.01
    epsilon: float = 0.01
    delta: float = 1e-3
    counting: str = "unique"
    fitness_transform: str = "shift"
    alpha_scope: str = "informative"
    min_prob: float = 1e-3
    stopping: str = "never"
    # exact evaluation after every eval_interval-th batch (frames_to_converge is measured at
    # that resolution); larger for big models, where an evaluation costs more than a batch
    eval_interval: int = 1
    # end the run once the greedy policy is exactly optimal (judged on the model): for timing how
    # fast the optimum is reached; by default the run spends its budget, showing it stays there
    stop_at_optimum: bool = False
    window: int = 20
    patience: int = 100
    # credit="model" and what only it reads (docs/algorithm.md): the defaults for every family
    credit: str = "model"
    selection: str = "exponential"
    eta: float = 1.0
    sweeps: int = 20
    confidence: float = 2.0
    optimism: float = 0.5
    exploration: float = 0.3
    prior: float = 0.9

    def loss_kwargs(self) -> dict:
        """The keyword arguments of :class:`~erpo_torchrl.objectives.ERPOLoss`: every field but
        the run's own (and the discount, which is the environment's)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in _RUN_FIELDS}

    def replace(self, **changes) -> ERPOConfig:
        """A copy with some fields changed (``None`` values are ignored)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


# Per family: the paper's appendix values (episodes per batch, w, epsilon, alpha, nu), except
# where we measured better ones (docs/results.md): on FrozenLake, w = 0.3 and nu = 0.01 (the
# appendix has 0.2 and 0.05) keep the base policy in the mix for 30 updates instead of 4.
PAPER_VALUES: dict[str, dict] = {
    "FrozenLake": dict(episodes_per_batch=30, w=0.2, epsilon=0.01, alpha=3.0, nu=0.05),
    "CliffWalking": dict(episodes_per_batch=50, w=0.3, epsilon=0.01, alpha=2.0, nu=0.05),
    "Taxi": dict(episodes_per_batch=20, w=0.5, epsilon=0.01, alpha=3.0, nu=0.01),
    "DistributionShift": dict(episodes_per_batch=50, w=0.3, epsilon=0.01, alpha=2.0, nu=0.01),
    "WallsLava": dict(episodes_per_batch=30, w=0.5, epsilon=0.01, alpha=2.0, nu=0.01),
}
PAPER_VALUES["FrozenLakeSlippery"] = PAPER_VALUES["FrozenLake"]
# The frame budget of each family: twice the paper's ERPO column (FrozenLake 1.25e5,
# CliffWalking 9e4, Taxi 1e5, DistributionShift 1e4, WallsLava 1e5 timesteps); 2e6 on the
# slippery lake. Only the budget and the evaluation interval (larger where an exact evaluation
# costs more than a batch) differ per family beyond the paper's appendix values.
_FAMILY_DEFAULTS: dict[str, dict] = {
    "FrozenLake": dict(PAPER_VALUES["FrozenLake"], w=0.3, nu=0.01, total_frames=250_000),
    "FrozenLakeSlippery": dict(PAPER_VALUES["FrozenLake"], w=0.3, nu=0.01,
                               total_frames=2_000_000),
    "CliffWalking": dict(PAPER_VALUES["CliffWalking"], eval_interval=10, total_frames=180_000),
    "Taxi": dict(PAPER_VALUES["Taxi"], eval_interval=10, total_frames=200_000),
    "DistributionShift": dict(PAPER_VALUES["DistributionShift"], total_frames=20_000),
    "WallsLava": dict(PAPER_VALUES["WallsLava"], total_frames=200_000),
}

# Named settings of the objective (``erpo train --preset``, ``preset=`` in a sweep variant),
# applied over a family's defaults. "model" is the default; "episode" is the paper's rule with
# this project's answers to its open points (the default before credit="model"); "paper" is its
# literal reading.
PRESETS: dict[str, dict] = {
    "model": {},
    "episode": dict(credit="episode"),
    "paper": dict(credit="episode", counting="occurrence", alpha_scope="visited", min_prob=0.0,
                  stopping="paper"),
}


def preset(name: str) -> dict:
    """The option values of the preset ``name`` (see :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {name!r}.")
    return dict(PRESETS[name])


def default_config(family: str) -> ERPOConfig:
    """The default configuration of a family (the paper's values where it gives them)."""
    return ERPOConfig(**_FAMILY_DEFAULTS.get(family, {}))
