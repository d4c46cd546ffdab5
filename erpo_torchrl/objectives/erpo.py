"""ERPO: the loss-free objective of Evolutionary Robust Policy Optimization.

Per batch of completed episodes, Algorithm 1 of the paper multiplies the adapted policy by a
replicator factor and renormalises::

    pi_new(s, a) <- pi_new(s, a) * alpha * E[f(tau_{s,a})] / E[f(tau_s)]

where ``f`` is the (transformed) discounted return of an episode, ``tau_{s,a}`` the batch's
episodes that contain the pair ``(s, a)`` and ``tau_s`` those that contain ``s``. No gradient is
involved: :class:`ERPOLoss` applies the update in place under ``torch.inference_mode`` and
returns metrics only. ``docs/algorithm.md`` states every option and why its default is what it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule

from erpo_torchrl.modules.tabular_policy import TabularPolicy
from erpo_torchrl.objectives.episodes import EpisodeAssembler, flat_steps, per_step
from erpo_torchrl.objectives.replicator import AlphaScope, Counting, replicator_update_on_keys
from erpo_torchrl.objectives.selection import (
    behaviour_policy,
    confident_values,
    exponential_update,
    ratio_update,
)
from erpo_torchrl.objectives.transition_model import TransitionModel

__all__ = ["ERPOLoss"]

FitnessTransform = Literal["shift", "none"]
StoppingRule = Literal["patience", "paper", "never"]
Credit = Literal["episode", "model"]
Selection = Literal["ratio", "exponential"]


class ERPOLoss(LossModule):
    """Evolutionary Robust Policy Optimization as a loss-free TorchRL objective.

    Each call consumes one collector batch and updates ``actor_network.pi_new`` in place with a
    replicator step. Two fitness estimates (``credit``) are implemented:

    - ``"model"`` (the default): every step ``(s, a, r, s')`` of the batch is counted into an
      empirical model of the environment (:class:`~erpo_torchrl.objectives.transition_model.
      TransitionModel`, all batches so far); the fitness of a pair is its action value under
      the improved table (:attr:`preference`) on that model, and the exponential replicator step
      (:func:`~erpo_torchrl.objectives.selection.exponential_update`) improves the table; the
      collector then samples from it with exploration added (``optimism``, ``exploration``). No
      episode needs to end; the batch must hold ``("next", observation)``.
    - ``"episode"``: the paper's Algorithm 1, described next.

    With ``credit="episode"``, steps of episodes that end in the batch (``("next", done)``)
    are grouped into episodes (with the steps of the same episodes carried over from earlier
    batches), their fitness computed, and ``actor_network.pi_new`` updated in place with the
    replicator rule of Algorithm 1. Steps of episodes not finished yet are kept in a TorchRL
    :class:`~torchrl.data.ReplayBuffer` (tensor storage), keyed by the collector's trajectory ids
    (or, in a batch without them, by the row of consecutive steps they continue), and used once
    their episode ends: an episode cut at a batch boundary is never dropped and never used
    half. After each update ``w`` decreases by ``nu`` (not below 0), and :attr:`should_stop`
    says whether the stopping rule is met.

    There are no parameters and nothing to differentiate: the returned TensorDict holds metrics
    only (no ``loss_*`` entry).

    Args:
        actor_network (TabularPolicy): the policy to adapt; it holds ``pi_star``, ``pi_new``, ``w``.

    Keyword Args:
        alpha (float): replicator gain, > 0. Default: 3 (the paper's FrozenLake value).
        nu (float): decrease of ``w`` after each update, in ``(0, 1)``. Default: 0.05.
        epsilon (float): ``w`` threshold of the stopping rule, in ``(0, 1)``. Default: 0.01.
        delta (float): improvement threshold of the stopping rule, >= 0. Default: 1e-3.
        gamma (float): discount of the fitness (discounted return), in ``(0, 1]``. Default: 0.99.
        counting ("unique" or "occurrence"): one update per visited pair per batch, or one per
            occurrence. Default: ``"unique"``.
        fitness_transform ("shift" or "none"): ``"shift"`` subtracts the batch's lowest return
            from every return (needed for negative rewards, and a baseline as in the replicator
            equation); ``"none"`` uses returns as they are and refuses negative ones.
            Default: ``"shift"``.
        alpha_scope ("informative" or "visited"): where ``alpha`` applies, see
            :func:`replicator_update`. Default: ``"informative"``.
        min_prob (float): probability floor of updated rows, in ``[0, 1 / n_actions)``.
            Default: 1e-3.
        stopping ("patience", "paper" or "never"): the stopping rule. ``"paper"`` stops once
            ``w <= epsilon`` and the batch mean return improved by at most ``delta`` over the
            previous batch. ``"patience"`` stops once ``w <= epsilon`` and the mean return over the
            last ``window`` batches has not beaten its best by more than ``delta`` for
            ``patience`` informative updates (updates that changed some pair). ``"never"`` leaves
            the end to the frame budget. Default: ``"never"``: measured, both rules stop some runs
            before the optimum is reached (``docs/results.md``).
        window (int): batches averaged by the patience rule. Default: 20.
        patience (int): informative updates without improvement before the patience rule stops.
            Default: 100.
        episodes_per_batch (int): an update waits until at least this many episodes have finished
            (the paper's episodes per batch); until then they are carried over. Default: 1.
        max_pending_steps (int): most steps of unfinished episodes the carry-over buffer may hold
            (it grows up to this as needed). Default: 10,000,000.
        credit ("model" or "episode"): the fitness of a pair: its action value on the empirical
            transition model, or the mean return of the episodes containing it. ``alpha``,
            ``counting``, ``fitness_transform``, ``alpha_scope``, ``episodes_per_batch`` and
            ``max_pending_steps`` apply to ``"episode"`` only (and ``alpha`` to
            ``selection="ratio"``); the options below to ``"model"`` only. Default: ``"model"``.
        selection ("exponential" or "ratio"): the step on the values: ``pi * exp(eta * A / regret)``
            (:func:`~erpo_torchrl.objectives.selection.exponential_update`), or the paper's
            ``pi * alpha * f(s, a) / f(s)`` on shifted values. Default: ``"exponential"``.
        eta (float): selection strength of the exponential step, > 0. Default: 1.
        sweeps (int): Bellman backups per update of each value estimate (warm-started from the
            last update's), >= 1. Default: 20.
        confidence (float): select on confidence bounds ``Q -/+ confidence * standard error``
            (:func:`~erpo_torchrl.objectives.selection.confident_values`), >= 0; 0 selects on
            ``Q``. Default: 2.
        optimism (float): share of the sampling given to the action of an optimistic (R-max)
            planner on the model, which heads for untried pairs, in ``[0, 1]``. Default: 0.5.
        exploration (float): ``c`` of the sampling floor ``c / sqrt(1 + visits of the state)`` of
            every action, >= 0. Default: 0.3.
        prior (float): weight of ``pi_star`` in the table the improvement starts from (the rest
            is ``pi_new``), in ``[0, 1)``. Default: 0.9.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from erpo_torchrl.modules import TabularPolicy
        >>> from erpo_torchrl.objectives import ERPOLoss
        >>> policy = TabularPolicy(2, 2, observation_encoding="categorical",
        ...                        action_encoding="categorical")
        >>> loss = ERPOLoss(policy, credit="episode", alpha=1.0, fitness_transform="none",
        ...                 min_prob=0.0)
        >>> batch = TensorDict({  # two one-step episodes from state 0: action 1 pays, action 0 not
        ...     "observation": torch.tensor([0, 0]), "action": torch.tensor([0, 1]),
        ...     ("collector", "traj_ids"): torch.tensor([0, 1]),
        ...     "next": {"reward": torch.tensor([[0.], [1.]]), "done": torch.tensor([[True], [True]]),
        ...              "terminated": torch.tensor([[True], [True]]),
        ...              "truncated": torch.tensor([[False], [False]])}}, [2])
        >>> metrics = loss(batch)
        >>> policy.pi_new[0]
        tensor([0., 1.])
        >>> int(metrics["episodes"]), int(metrics["pairs_updated"])
        (2, 2)
        >>> # the default credit reads the same steps as transitions, with their next states
        >>> batch["next", "observation"] = torch.tensor([1, 1])
        >>> table = TabularPolicy(2, 2, observation_encoding="categorical",
        ...                       action_encoding="categorical")
        >>> model_loss = ERPOLoss(table)
        >>> _ = model_loss(batch)
        >>> [round(p, 4) for p in model_loss.preference[0].tolist()]  # exp(-1) : exp(1)
        [0.1192, 0.8808]
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with ``set_keys``).

        Attributes:
            observation (NestedKey): the observation. Default ``"observation"``.
            action (NestedKey): the action. Default ``"action"``.
            reward (NestedKey): the reward, read under ``"next"``. Default ``"reward"``.
            done (NestedKey): end of episode, read under ``"next"``. Default ``"done"``.
            terminated (NestedKey): read under ``"next"``. Default ``"terminated"``.
            truncated (NestedKey): read under ``"next"``. Default ``"truncated"``.
            traj_ids (NestedKey): the collector's trajectory ids.
                Default ``("collector", "traj_ids")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        truncated: NestedKey = "truncated"
        traj_ids: NestedKey = ("collector", "traj_ids")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: TabularPolicy,
        *,
        alpha: float = 3.0,
        nu: float = 0.05,
        epsilon: float = 0.01,
        delta: float = 1e-3,
        gamma: float = 0.99,
        counting: Counting = "unique",
        fitness_transform: FitnessTransform = "shift",
        alpha_scope: AlphaScope = "informative",
        min_prob: float = 1e-3,
        stopping: StoppingRule = "never",
        window: int = 20,
        patience: int = 100,
        episodes_per_batch: int = 1,
        max_pending_steps: int = 10_000_000,
        credit: Credit = "model",
        selection: Selection = "exponential",
        eta: float = 1.0,
        sweeps: int = 20,
        confidence: float = 2.0,
        optimism: float = 0.5,
        exploration: float = 0.3,
        prior: float = 0.9,
    ) -> None:
        if not isinstance(actor_network, TabularPolicy):
            raise TypeError(
                f"actor_network must be a TabularPolicy, got {type(actor_network).__name__}."
            )
        _check_range("alpha", alpha, low=0.0, low_open=True)
        _check_range("nu", nu, low=0.0, high=1.0, low_open=True, high_open=True)
        _check_range("epsilon", epsilon, low=0.0, high=1.0, low_open=True, high_open=True)
        _check_range("delta", delta, low=0.0)
        _check_range("gamma", gamma, low=0.0, high=1.0, low_open=True)
        _check_choice("counting", counting, ("unique", "occurrence"))
        _check_choice("fitness_transform", fitness_transform, ("shift", "none"))
        _check_choice("alpha_scope", alpha_scope, ("informative", "visited"))
        _check_choice("stopping", stopping, ("patience", "paper", "never"))
        _check_choice("credit", credit, ("episode", "model"))
        _check_choice("selection", selection, ("ratio", "exponential"))
        _check_range("eta", eta, low=0.0, low_open=True)
        _check_range("exploration", exploration, low=0.0)
        _check_range("optimism", optimism, low=0.0, high=1.0)
        _check_range("prior", prior, low=0.0, high=1.0, high_open=True)
        _check_range("confidence", confidence, low=0.0)
        _check_range(
            "min_prob", min_prob, low=0.0, high=1.0 / actor_network.n_actions, high_open=True
        )
        for name, value in (
            ("window", window),
            ("patience", patience),
            ("episodes_per_batch", episodes_per_batch),
            ("max_pending_steps", max_pending_steps),
            ("sweeps", sweeps),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        super().__init__()
        self.actor_network = actor_network
        self.alpha, self.nu, self.epsilon, self.delta = float(alpha), float(nu), epsilon, delta
        self.gamma = float(gamma)
        self.counting, self.fitness_transform = counting, fitness_transform
        self.alpha_scope, self.min_prob = alpha_scope, float(min_prob)
        self.stopping, self.window, self.patience = stopping, window, patience
        self.episodes_per_batch, self.max_pending_steps = episodes_per_batch, max_pending_steps
        self.credit, self.selection, self.eta, self.sweeps = credit, selection, float(eta), sweeps
        self.confidence, self.optimism = float(confidence), float(optimism)
        self.exploration, self.prior = float(exploration), float(prior)
        if credit == "model":
            n_states, n_actions = actor_network.pi_new.shape
            self.transitions = TransitionModel(n_states, n_actions)
            self.register_buffer("state_values", torch.zeros(n_states, dtype=torch.float64))
            # the policy being improved, before the exploration floor is added for sampling
            start = prior * actor_network.pi_star + (1 - prior) * actor_network.pi_new
            self.register_buffer("preference", start.detach().clone())
            self.register_buffer("optimistic_state_values", torch.zeros(n_states, dtype=torch.float64))
        # the paper's credit assembles whole episodes; the model's reads transitions
        self.assembler = (
            EpisodeAssembler(table_shape=actor_network.pi_new.shape, gamma=self.gamma,
                             episodes_per_batch=episodes_per_batch,
                             max_pending_steps=max_pending_steps)
            if credit == "episode" else None
        )
        # stopping-rule state, as buffers so that checkpoints carry it
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("recent_returns", torch.zeros(window, dtype=torch.float64))
        self.register_buffer("best_average", torch.tensor(-math.inf, dtype=torch.float64))
        self.register_buffer("stale_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("stop_flag", torch.zeros((), dtype=torch.bool))
        # (table, its version, its mean row entropy) when last measured
        self._entropy: tuple | None = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """ERPO has no value estimator: nothing to forward."""

    @property
    def should_stop(self) -> bool:
        """Whether the stopping rule is met (``w <= epsilon`` and no more improvement)."""
        return bool(self.stop_flag)

    @property
    def pending(self) -> ReplayBuffer | None:
        """The steps carried over (``credit="episode"``; ``None`` for the model's credit)."""
        return self.assembler.pending if self.assembler is not None else None

    @property
    def pending_steps(self) -> int:
        """Number of steps carried over, waiting for their episode to end."""
        return self.assembler.pending_steps if self.assembler is not None else 0

    # ---- reading a batch ----------------------------------------------------------------------
    def _steps(self, batch: TensorDictBase, traj: torch.Tensor) -> TensorDict:
        """The compact per-step view ERPO needs of a batch with trajectory ids, flattened."""
        return flat_steps(self._row_streams(batch)).set("traj", traj.reshape(-1).long())

    def _row_streams(self, batch: TensorDictBase) -> TensorDict:
        """The ``state``, ``action``, ``reward`` and ``done`` of every step of a batch, as
        ``[R, T]`` rows of consecutive steps (views where the batch allows).

        Each row of the last batch dim is one stream (a flat batch is one row): without
        trajectory ids, a new episode starts after every done, and a row's unfinished episode
        goes on in the same row of the next batch, as a TorchRL collector lays out the steps of
        a batched env.
        """
        keys = self.tensor_keys
        policy = self.actor_network
        lead = batch.batch_size
        shape = (1, lead[0]) if len(lead) == 1 else (math.prod(lead[:-1]), lead[-1])
        reward = per_step(batch.get(("next", keys.reward)), lead, torch.sum)
        done = per_step(batch.get(("next", keys.done)), lead, torch.any)
        # unchecked: every entry is one of the batch's, reshaped to the same [R, T]
        return TensorDict._new_unsafe(
            {
                "state": policy.state_index(batch.get(keys.observation)).reshape(shape),
                "action": policy.action_index(batch.get(keys.action)).reshape(shape),
                "reward": reward.reshape(shape),
                "done": done.reshape(shape),
            },
            batch_size=torch.Size(shape),
            device=batch.device,
        )

    # ---- the update -------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Runs one ERPO update on a collector batch and returns its metrics."""
        if tensordict.batch_dims == 0:
            raise ValueError("ERPOLoss needs a batch of steps, got a TensorDict with no batch dim.")
        with torch.inference_mode():
            if self.credit == "model":
                return self._model_update(tensordict)
            traj = tensordict.get(self.tensor_keys.traj_ids, None)
            if traj is None:
                finished = self.assembler.add_rows(self._row_streams(tensordict))
            else:
                finished = self.assembler.add_steps(self._steps(tensordict, traj))
            if finished is None:
                w = float(self.actor_network.w)
                return self._metrics(torch.zeros(0, dtype=torch.float64), 0, 0.0, w, updated=False)
            return self._update(*finished)

    def _model_update(self, batch: TensorDictBase) -> TensorDictBase:
        """``credit="model"``: the batch's transitions join the empirical model; the improved
        table's action values on it are the fitness of a replicator step on that table
        (:attr:`preference`); the collector then samples from it with exploration added
        (``optimism``, ``exploration``). No episode needs to end."""
        keys, policy, model = self.tensor_keys, self.actor_network, self.transitions
        lead = batch.batch_size
        if batch.get(("next", keys.observation), None) is None:
            raise KeyError(
                f"credit='model' needs the next observation of every step, "
                f"{('next', keys.observation)!r}, which this batch lacks (TorchRL collectors "
                "write it); credit='episode' needs only rewards and done flags."
            )
        with torch.inference_mode(False):  # the model's buffers stay ordinary tensors
            model.add(
                states=policy.state_index(batch.get(keys.observation)).reshape(-1),
                actions=policy.action_index(batch.get(keys.action)).reshape(-1),
                rewards=per_step(batch.get(("next", keys.reward)), lead, torch.sum).reshape(-1),
                next_states=policy.state_index(batch.get(("next", keys.observation))).reshape(-1),
                terminated=per_step(batch.get(("next", keys.terminated)), lead, torch.any)
                .reshape(-1),
            )
        target = self.preference
        q, known, v = model.action_values(target, self.state_values, gamma=self.gamma,
                                          sweeps=self.sweeps)
        self.state_values.copy_(v)
        selected = q
        if self.confidence > 0:
            errors = model.standard_errors(q, v, gamma=self.gamma)
            selected = confident_values(q, errors, target, confidence=self.confidence)
        if self.selection == "exponential":
            new_target, n_pairs = exponential_update(target, selected, known, eta=self.eta,
                                                     min_prob=self.min_prob)
        else:
            new_target, n_pairs = ratio_update(target, selected, known, alpha=self.alpha,
                                               min_prob=self.min_prob)
        target.copy_(new_target)
        explore = None
        if self.optimism > 0:
            q_opt, v_opt = model.optimistic_values(self.optimistic_state_values,
                                                   gamma=self.gamma, sweeps=self.sweeps)
            self.optimistic_state_values.copy_(v_opt)
            explore = q_opt.argmax(-1)
        floor = self.min_prob
        if self.exploration > 0:
            visits = model.state_visits().unsqueeze(-1)
            floor = (self.exploration / (1.0 + visits).sqrt()).clamp(self.min_prob,
                                                                      1.0 / target.shape[-1])
        new_pi = behaviour_policy(target, explore=explore, optimism=self.optimism, floor=floor)
        n_done = int(per_step(batch.get(("next", keys.done)), lead, torch.any).sum())
        return self._commit(new_pi, fitness=q[known], mean_return=v[known.any(-1)].mean().item(),
                            n_episodes=n_done, n_pairs=n_pairs)

    def update_from_episodes(self, episodes: TensorDictBase) -> TensorDictBase:
        """Runs one ERPO update on stored, complete episodes (a logged dataset, a replay buffer's
        content). Every episode must end with a done step; nothing is carried over.

        Examples:
            >>> # buffer = ReplayBuffer(storage=LazyTensorStorage(...)) filled by a collector
            >>> # metrics = loss.update_from_episodes(buffer[:])
        """
        if episodes.batch_dims == 0:
            raise ValueError("ERPOLoss needs a batch of steps, got a TensorDict with no batch dim.")
        with torch.inference_mode():
            if self.credit == "model":  # transitions need no episode structure
                return self._model_update(episodes)
            traj = episodes.get(self.tensor_keys.traj_ids, None)
            if traj is None:
                return self._update(*self.assembler.whole_rows(self._row_streams(episodes)))
            return self._update(*self.assembler.whole_steps(self._steps(episodes, traj)))

    def _update(self, keys: torch.Tensor, returns: torch.Tensor, n_episodes: int) -> TensorDict:
        """The update on ``n_episodes`` complete episodes (:class:`~erpo_torchrl.objectives.
        episodes.Episodes`)."""
        new_pi, n_pairs = replicator_update_on_keys(
            self.actor_network.pi_new,
            keys,
            self._fitness(returns),
            alpha=self.alpha,
            counting=self.counting,
            alpha_scope=self.alpha_scope,
            min_prob=self.min_prob,
        )
        return self._commit(new_pi, fitness=returns, mean_return=returns.mean().item(),
                            n_episodes=n_episodes, n_pairs=n_pairs)

    def _commit(self, new_pi, *, fitness, mean_return, n_episodes, n_pairs) -> TensorDict:
        """Writes the updated table, steps ``w`` and the stopping rule, and returns the
        metrics (``fitness``: the values reported as ``fitness_*``)."""
        policy = self.actor_network
        w = float(policy.w)
        change = (new_pi - policy.pi_new).abs().sum(-1).max().item()
        policy.pi_new.copy_(new_pi)
        policy.set_weight(max(w - self.nu, 0.0))
        self.updates += 1
        self._step_stopping_rule(mean_return, informative=n_pairs > 0)
        return self._metrics(fitness, n_episodes, change, w, updated=True, n_pairs=n_pairs)

    def _fitness(self, returns: torch.Tensor) -> torch.Tensor:
        if self.fitness_transform == "shift":
            return returns - returns.min()
        if (returns < 0).any():
            raise ValueError(
                f"fitness_transform='none' needs non-negative returns, got {returns.min().item():.4g}; "
                "use fitness_transform='shift' for environments with negative rewards."
            )
        return returns

    def _step_stopping_rule(self, mean_return: float, informative: bool) -> None:
        previous = self.recent_returns[(self.updates - 2) % self.window].item()
        self.recent_returns[(self.updates - 1) % self.window] = mean_return
        w_done = float(self.actor_network.w) <= self.epsilon
        if self.stopping == "paper":
            improved = self.updates.item() < 2 or mean_return - previous > self.delta
            self.stop_flag.fill_(w_done and not improved)
        elif self.stopping == "patience":
            n = min(int(self.updates), self.window)
            average = self.recent_returns[:n].mean()
            if average > self.best_average + self.delta:
                self.best_average.copy_(average)
                self.stale_updates.zero_()
            elif informative:
                # a batch that taught nothing (no episode fitter than the worst) is no evidence
                # that learning has stalled: ERPO is still searching
                self.stale_updates += 1
            self.stop_flag.fill_(
                w_done and int(self.updates) >= self.window and int(self.stale_updates) >= self.patience
            )

    def _metrics(self, returns, n_episodes, change, w, *, updated, n_pairs=0) -> TensorDict:
        pi = self.actor_network.pi_new
        # computed again only when the table changed (its version counts in-place writes)
        cached = self._entropy
        if cached is None or cached[0] is not pi or cached[1] != pi._version:
            self._entropy = (pi, pi._version, -(pi * torch.log(pi.clamp_min(1e-12))).sum(-1).mean())
        entropy = self._entropy[2]
        if returns.numel():
            low, high = torch.aminmax(returns)
            mean = returns.mean()
        else:
            mean, low, high = (torch.tensor(math.nan) for _ in range(3))
        # every entry is a scalar built here: the checks of a TensorDict's constructor would
        # cost more than the metrics themselves on a small batch
        return TensorDict._new_unsafe(
            {
                "fitness_mean": mean,
                "fitness_min": low,
                "fitness_max": high,
                "episodes": torch.tensor(n_episodes),
                "pairs_updated": torch.tensor(n_pairs),
                "w": torch.tensor(w),
                "entropy": entropy,
                "change": torch.tensor(change),
                "updated": torch.tensor(updated),
                "pending_steps": torch.tensor(self.pending_steps),
            },
            batch_size=torch.Size([]),
        )


def _check_range(name, value, *, low=None, high=None, low_open=False, high_open=False) -> None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {value!r}.") from None
    lo_ok = low is None or (value > low if low_open else value >= low)
    hi_ok = high is None or (value < high if high_open else value <= high)
    if not (lo_ok and hi_ok and math.isfinite(value)):
        lo = "" if low is None else ("(" if low_open else "[") + f"{low:g}"
        hi = "inf)" if high is None else f"{high:g}" + (")" if high_open else "]")
        raise ValueError(f"{name} must be in {lo or '(-inf'}, {hi}, got {value}.")


def _check_choice(name, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}.")
