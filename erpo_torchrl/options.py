"""ERPO's options, written once: name, type, default, allowed values and help of each.

:class:`ERPOConfig` is the one schema. Every entry point derives its options from it:

- :class:`~erpo_torchrl.objectives.ERPOLoss` takes the fields of scope ``"loss"`` as keyword
  arguments, with these defaults, and its docstring lists them with this help;
- ``erpo train`` has a ``--<name>`` option per field, with this help and the real default (the
  family's where the families differ);
- the Hydra nodes of :mod:`erpo_torchrl.hydra_configs` have a field per option, in the node named
  by its ``node`` (``loss``, ``trainer``, ``env``, ``collector`` or ``model``).

A new option is one field here (and the code that reads it). Per family, only the values of
``FAMILY_DEFAULTS`` differ; named settings of the objective are in ``PRESETS``. This module
imports neither torch nor TorchRL: ``erpo --help`` reads it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "FAMILY_DEFAULTS",
    "LossOptions",
    "PAPER_VALUES",
    "PRESETS",
    "ERPOConfig",
    "Option",
    "check_number",
    "check_option",
    "check_seed",
    "default_config",
    "options",
    "preset",
]


@dataclass(frozen=True)
class Option:
    """What the schema says of one option (the metadata of a field of :class:`ERPOConfig`).

    Attributes:
        name: the keyword (``erpo train --<name with dashes>``).
        type: ``int``, ``float``, ``bool`` or ``str``.
        default: the value when nothing sets it (a family's default may differ).
        help: one line for ``--help`` and the docstrings.
        scope: ``"loss"`` (an argument of ``ERPOLoss``) or ``"run"`` (collection, schedule
            start, evaluation).
        node: the Hydra node that holds it (``loss``, ``trainer``, ``env``, ``collector``,
            ``model``).
        choices: the allowed values of a ``str`` option.
        low, high: bounds of a number (``None``: none); ``low_open``/``high_open`` exclude them.
    """

    name: str
    type: type
    default: Any
    help: str
    scope: str
    node: str
    choices: tuple[str, ...] | None = None
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def allowed(self) -> str:
        """The allowed values in words, e.g. ``"in (0, 1)"`` or ``"one of ('a', 'b')"``."""
        if self.choices is not None:
            return f"one of {self.choices}"
        if self.type is bool:
            return "True or False"
        if self.type is int:
            kind = "a positive integer" if self.least_int() == 1 else (
                f"an integer >= {self.least_int()}")
            return kind + ("" if self.high is None else f" up to {self.high:,}")
        low = "(-inf" if self.low is None else ("(" if self.low_open else "[") + f"{self.low:g}"
        high = "inf)" if self.high is None else f"{self.high:g}" + (")" if self.high_open else "]")
        return f"in {low}, {high}"

    def least_int(self) -> int:
        """The least value of an ``int`` option: 1, or its ``low``."""
        return 1 if self.low is None else int(self.low)

    def check(self, value: Any) -> None:
        """Raises ``TypeError``/``ValueError`` naming the option, the value and what is allowed."""
        if self.choices is not None:
            if value not in self.choices:
                raise ValueError(f"{self.name} must be {self.allowed()}, got {value!r}.")
        elif self.type is bool:
            if not isinstance(value, bool):
                raise TypeError(f"{self.name} must be True or False, got {value!r}.")
        elif self.type is int:
            if isinstance(value, bool) or not isinstance(value, int) or value < self.least_int():
                kind = self.allowed().split(" up to")[0]
                raise ValueError(f"{self.name} must be {kind}, got {value!r}.")
            if self.high is not None and value > self.high:
                raise ValueError(f"{self.name} must be at most {self.high:,} (the limit this "
                                 f"version states), got {value:,}.")
        else:
            if isinstance(value, bool):  # a number to Python, never meant as one here
                raise TypeError(f"{self.name} must be a number, got {value!r}.")
            check_number(self.name, value, low=self.low, high=self.high,
                         low_open=self.low_open, high_open=self.high_open)


def check_number(name, value, *, low=None, high=None, low_open=False, high_open=False) -> None:
    """Raises ``TypeError`` if ``value`` is no number, ``ValueError`` if it is not finite or
    not within the bounds (``None``: none; ``*_open`` excludes a bound)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {value!r}.") from None
    low_ok = low is None or (number > low if low_open else number >= low)
    high_ok = high is None or (number < high if high_open else number <= high)
    if not (low_ok and high_ok and math.isfinite(number)):
        lo = "(-inf" if low is None else ("(" if low_open else "[") + f"{low:g}"
        hi = "inf)" if high is None else f"{high:g}" + (")" if high_open else "]")
        raise ValueError(f"{name} must be in {lo}, {hi}, got {number}.")


def check_seed(seed: Any) -> int:
    """``seed`` as an int, checked: torch seeds its generators with an integer in [0, 2**63).

    Raises:
        ValueError: a seed that is not such an integer, naming it.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ValueError(f"seed must be an integer in [0, 2**63), got {seed!r}.")
    return seed


# The stated limits of the counts, refused above them before any work: beyond them a run
# would not end in a day on one machine (frames), would not fit its memory (copies, a batch:
# about 0.2 kB per frame, so a batch of the largest is about 1 GB), or would spend minutes in
# one update (sweeps).
MAX_TOTAL_FRAMES = 10**10
MAX_NUM_ENVS = 100_000
MAX_FRAMES_PER_BATCH = 5_000_000
MAX_PENDING_STEPS = 100_000_000
MAX_SWEEPS = 10_000
MAX_COUNT = 1_000_000


def _option(default: Any, help: str, *, scope: str = "loss", node: str | None = None, **bounds):
    """A field of :class:`ERPOConfig` and its :class:`Option` (the name and type are the
    field's)."""
    return field(default=default, metadata={"help": help, "scope": scope,
                                            "node": node or scope, **bounds})


@dataclass
class ERPOConfig:
    """Every option of an ERPO run besides the environment id and the seed.

    ``docs/algorithm.md`` says what each option of the objective does and why its default is
    what it is. :func:`default_config` gives a family's defaults.
    """

    # the run: collection, the schedule's start, evaluation
    total_frames: int = _option(250_000, "frame budget", scope="run", node="trainer",
                                high=MAX_TOTAL_FRAMES)
    num_envs: int = _option(30, "env copies stepped together", scope="run", node="env",
                           high=MAX_NUM_ENVS)
    frames_per_batch: int = _option(300, "frames per collector batch, all copies together: a "
                                    "multiple of num_envs", scope="run", node="collector",
                                    high=MAX_FRAMES_PER_BATCH)
    w: float = _option(0.3, "initial weight of the base policy in the training policy",
                       scope="run", node="model", low=0.0, high=1.0)
    eval_interval: int = _option(
        1, "exact evaluation after every this many batches (frames to converge are measured at "
        "that resolution)", scope="run", node="trainer", high=MAX_COUNT)
    stop_at_optimum: bool = _option(
        False, "end the run once the greedy policy is exactly optimal (within 1% of V*, judged "
        "on the model): wall_s is then the time to reach the optimum", scope="run",
        node="trainer")

    # the objective, ERPOLoss: what both credits read
    credit: str = _option(
        "model", "fitness of a pair: its action value on the empirical transition model "
        "('model'), or the mean return of the episodes containing it ('episode', the paper's)",
        choices=("episode", "model"))
    selection: str = _option(
        "exponential", "the step on the values: pi * exp(eta * A / regret) ('exponential'), or "
        "the paper's pi * alpha * f(s, a) / f(s) on shifted values ('ratio')",
        choices=("ratio", "exponential"))
    alpha: float = _option(3.0, "replicator gain of credit='episode' and selection='ratio'",
                           low=0.0, low_open=True)
    nu: float = _option(0.01, "decrease of w after each update", low=0.0, high=1.0,
                        low_open=True, high_open=True)
    epsilon: float = _option(0.01, "w threshold of the stopping rule", low=0.0, high=1.0,
                             low_open=True, high_open=True)
    delta: float = _option(1e-3, "improvement threshold of the stopping rule", low=0.0)
    min_prob: float = _option(
        1e-3, "probability floor of every entry of an updated row (below 1 / n_actions)",
        low=0.0, high=1.0, high_open=True)
    stopping: str = _option(
        "never", "stopping rule: 'paper' (w <= epsilon and the batch's mean return improved by "
        "at most delta), 'patience' (no gain of the windowed mean for patience updates), "
        "'never' (the frame budget ends the run)", choices=("patience", "paper", "never"))
    window: int = _option(20, "batches averaged by stopping='patience'", high=MAX_COUNT)
    patience: int = _option(100, "informative updates without gain before stopping='patience' "
                            "stops", high=MAX_COUNT)
    # what only credit="episode" reads
    episodes_per_batch: int = _option(
        30, "episodes that must end before an update of credit='episode' (the paper's "
        "episodes per batch); until then they are carried over", high=MAX_COUNT)
    counting: str = _option(
        "unique", "credit='episode': one update per visited pair per batch ('unique'), or one "
        "per occurrence ('occurrence', the pseudo-code's loop)", choices=("unique", "occurrence"))
    fitness_transform: str = _option(
        "shift", "credit='episode': subtract the batch's lowest return ('shift', needed for "
        "negative rewards), or use returns as they are ('none')", choices=("shift", "none"))
    alpha_scope: str = _option(
        "informative", "credit='episode': alpha multiplies the pairs of states whose episodes "
        "have positive mean fitness ('informative'), or every visited pair ('visited', the "
        "literal reading)", choices=("informative", "visited"))
    max_pending_steps: int = _option(
        10_000_000, "credit='episode': most steps of unfinished episodes carried over",
        high=MAX_PENDING_STEPS)
    # what only credit="model" reads
    eta: float = _option(1.0, "credit='model': selection strength of the exponential step",
                         low=0.0, low_open=True)
    sweeps: int = _option(20, "credit='model': Bellman backups per update of each value "
                          "estimate (warm-started)", high=MAX_SWEEPS)
    confidence: float = _option(
        2.0, "credit='model': select on confidence bounds, the incumbent at Q + c * standard "
        "error and the others at Q - c * standard error; 0 selects on Q", low=0.0)
    safe_report: float = _option(
        0.0, "credit='model' with behaviour='planner': c of the test the improved table's best "
        "action must pass to replace a state's reported action (at first the base policy's): "
        "Q - c * se above the reported action's Q + c * se, both valued under the reported "
        "policy on the model (se: the standard errors of the confidence bounds), and the best "
        "action tried at least twice; 0: report the improved table's greedy policy",
        low=0.0)
    optimism: float = _option(
        0.5, "credit='model': share of the sampling given to an optimistic (R-max) planner that "
        "heads for untried pairs", low=0.0, high=1.0)
    replan: str = _option(
        "every", "credit='model': update after every batch ('every'), or only when the model "
        "changed enough to matter ('changes': a transition never seen, a pair whose tries "
        "doubled, or a table not yet settled on the model)", choices=("every", "changes"))
    behaviour: str = _option(
        "mixture", "credit='model': how the collector explores around the improved table: "
        "'mixture' samples the table mixed with the optimistic planner's action (share "
        "optimism, never above the table's best action); 'planner' acts on the planner, its "
        "ties broken towards the table's best action (R-max's acting, ordered by the base "
        "policy), and the run reports the improved table's greedy policy",
        choices=("mixture", "planner"))
    bonus: float = _option(
        0.0, "credit='model': the optimistic planner's bonus of a tried pair, bonus * (range of "
        "the rewards seen) / sqrt(tries) (MBIE-EB); 0: optimism on untried pairs only (R-max)",
        low=0.0)
    exploration: float = _option(
        0.3, "credit='model': c of the sampling floor c / sqrt(1 + visits of the state)", low=0.0)
    exploration_states: str = _option(
        "all", "credit='model': where the sampling floor applies: on every state ('all': a state "
        "never visited is sampled uniformly, at most 1 / A an action) or on the states acted "
        "from ('visited': a state never visited follows the table, as the base policy would)",
        choices=("all", "visited"))
    planner_ties: str = _option(
        "first", "credit='model' with behaviour='mixture': the optimistic planner's action "
        "where untried pairs tie ('first': the first of them, as every state never acted "
        "from ties; 'table': the table's best action if it is among them, as "
        "behaviour='planner' always breaks them)", choices=("first", "table"))
    explorers: int = _option(
        0, "credit='model' with behaviour='mixture': env copies (the first of each batch of "
        "copies) that act on the optimistic planner alone, its ties broken towards the table's "
        "best action, for as long as the run lasts, while the others sample the mixture (a "
        "detour is then followed to its end, as R-max follows it); 0: none", low=0,
        high=MAX_NUM_ENVS)
    prior: float = _option(0.9, "credit='model': weight of the base policy in the table the "
                           "improvement starts from", low=0.0, high=1.0, high_open=True)

    def __post_init__(self) -> None:
        for option in options():
            option.check(getattr(self, option.name))
        if self.frames_per_batch % self.num_envs:  # the collector would round it up, silently
            below = self.frames_per_batch // self.num_envs * self.num_envs
            near = " or ".join(str(n) for n in (below, below + self.num_envs) if n > 0)
            raise ValueError(f"frames_per_batch={self.frames_per_batch} is not a multiple of "
                             f"num_envs={self.num_envs}: the {self.num_envs} copies step "
                             f"together, so a batch is a multiple of {self.num_envs} frames; "
                             f"give {near}.")
        if self.explorers >= self.num_envs:
            raise ValueError(f"explorers={self.explorers} must be below num_envs={self.num_envs}: "
                             "at least one copy samples the table.")

    def loss_kwargs(self) -> dict:
        """The keyword arguments of :class:`~erpo_torchrl.objectives.ERPOLoss`: the options of
        scope ``"loss"`` (the discount is the environment's, not an option)."""
        return {o.name: getattr(self, o.name) for o in options("loss")}

    def replace(self, **changes) -> ERPOConfig:
        """A copy with some fields changed (``None`` values are ignored)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


@functools.cache
def options(scope: str | None = None) -> tuple[Option, ...]:
    """The options of the schema, in :class:`ERPOConfig`'s order (of one ``scope`` if given)."""
    found = tuple(
        Option(name=f.name, type=_TYPES[f.type], default=f.default, **f.metadata)
        for f in dataclasses.fields(ERPOConfig)
    )
    return found if scope is None else tuple(o for o in found if o.scope == scope)


# the fields' annotations are strings (postponed evaluation)
_TYPES = {"int": int, "float": float, "bool": bool, "str": str}


def check_option(name: str, value: Any) -> None:
    """Checks ``value`` for the option ``name`` (see :meth:`Option.check`)."""
    by_name = _options_by_name()
    if name not in by_name:
        raise TypeError(f"unknown ERPO option {name!r}; the options: {list(by_name)}.")
    by_name[name].check(value)


@functools.cache
def _options_by_name() -> dict[str, Option]:
    return {o.name: o for o in options()}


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
FAMILY_DEFAULTS: dict[str, dict] = {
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
# literal reading; "planner" the model credit's protocol for sample efficiency; "large" the
# default's exploration for maps whose states are mostly never visited, "detours" that with
# exploring copies.
PRESETS: dict[str, dict] = {
    "model": {},
    "episode": dict(credit="episode"),
    "paper": dict(credit="episode", counting="occurrence", alpha_scope="visited", min_prob=0.0,
                  stopping="paper"),
    # the model credit at frame resolution: one env copy, an update whenever a step changed the
    # model, acting on the optimistic planner (docs/algorithm.md, "Acting on the planner")
    "planner": dict(behaviour="planner", replan="changes", num_envs=1, frames_per_batch=1,
                    eval_interval=50, w=0.0, exploration=0.0),
    # the default where most states are never visited: exploration only where the copies have
    # been, the base policy's action elsewhere (docs/algorithm.md, "Large maps"); the training
    # table's exact return every 100 batches (the greedy policy's at every change, as always)
    "large": dict(exploration_states="visited", planner_ties="table", eval_interval=100),
    # "large" with ten copies that follow the optimistic planner (docs/algorithm.md, "Exploring
    # copies"): detours that disagree with the base policy step after step are completed
    "detours": dict(exploration_states="visited", planner_ties="table", eval_interval=100,
                    explorers=10),
}


def preset(name: str) -> dict:
    """The option values of the preset ``name`` (see :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {name!r}.")
    return dict(PRESETS[name])


def default_config(family: str | None) -> ERPOConfig:
    """The default configuration of a family (the paper's values where it gives them): its
    entry of :data:`FAMILY_DEFAULTS`, else the ``erpo_defaults`` its module declares
    (:func:`~erpo_torchrl.families.declare_family`); ``ERPOConfig()`` for ``None`` or a family
    of a user's."""
    values = FAMILY_DEFAULTS.get(family)
    if values is None and family is not None:
        from erpo_torchrl.families import family_declaration  # torch-free

        values = family_declaration(family).erpo_defaults
    return ERPOConfig(**(values or {}))


@dataclass(frozen=True)
class LossOptions:
    """The options of :class:`~erpo_torchrl.objectives.ERPOLoss`, checked and frozen (its
    ``options``): the fields of scope ``"loss"`` of :class:`ERPOConfig`, whose help says what each
    does. Written out from the schema by ``scripts/write_option_code.py``; a test checks that the
    two agree."""

    # <generated LossOptions fields>
    credit: str = "model"
    selection: str = "exponential"
    alpha: float = 3.0
    nu: float = 0.01
    epsilon: float = 0.01
    delta: float = 0.001
    min_prob: float = 0.001
    stopping: str = "never"
    window: int = 20
    patience: int = 100
    episodes_per_batch: int = 30
    counting: str = "unique"
    fitness_transform: str = "shift"
    alpha_scope: str = "informative"
    max_pending_steps: int = 10_000_000
    eta: float = 1.0
    sweeps: int = 20
    confidence: float = 2.0
    safe_report: float = 0.0
    optimism: float = 0.5
    replan: str = "every"
    behaviour: str = "mixture"
    bonus: float = 0.0
    exploration: float = 0.3
    exploration_states: str = "all"
    planner_ties: str = "first"
    explorers: int = 0
    prior: float = 0.9
    # </generated LossOptions fields>

    def __post_init__(self) -> None:
        for option in options("loss"):
            value = getattr(self, option.name)
            option.check(value)
            if option.type is float:  # an int given for a float option is kept as a float
                object.__setattr__(self, option.name, float(value))
