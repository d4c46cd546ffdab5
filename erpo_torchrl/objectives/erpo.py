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

import inspect
import math
import textwrap
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule

from erpo_torchrl import compat
from erpo_torchrl.modules.tabular_policy import TabularPolicy
from erpo_torchrl.objectives.episodes import EpisodeAssembler, flat_steps, per_step
from erpo_torchrl.objectives.replicator import replicator_update_on_keys
from erpo_torchrl.objectives.selection import (
    behaviour_policy,
    confident_values,
    exponential_update,
    planner_actions,
    ratio_update,
)
from erpo_torchrl.objectives.transition_model import TransitionModel
from erpo_torchrl.options import check_number, check_option, options

__all__ = ["ERPOLoss"]

# an update that moves no entry of the table by more than this has settled on the model
SETTLE_TOLERANCE = 1e-4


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
        gamma (float): discount of the fitness (discounted returns and values), in ``(0, 1]``;
            a run passes its environment's. Default: 0.99.
        <options>

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from erpo_torchrl.modules import TabularPolicy
        >>> from erpo_torchrl.objectives import ERPOLoss
        >>> policy = TabularPolicy(2, 2, observation_encoding="categorical",
        ...                        action_encoding="categorical")
        >>> loss = ERPOLoss(policy, credit="episode", episodes_per_batch=1, alpha=1.0,
        ...                 fitness_transform="none", min_prob=0.0)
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
        self, actor_network: TabularPolicy, *, gamma: float = 0.99, **options: Any
    ) -> None:
        if not isinstance(actor_network, TabularPolicy):
            raise TypeError(
                f"actor_network must be a TabularPolicy, got {type(actor_network).__name__}."
            )
        unknown = sorted(set(options) - set(_OPTION_DEFAULTS))
        if unknown:
            raise TypeError(f"ERPOLoss got unknown options {unknown}; its options: "
                            f"gamma, {', '.join(_OPTION_DEFAULTS)}.")
        settings = {**_OPTION_DEFAULTS, **options}
        for name, value in settings.items():
            check_option(name, value)
        check_number("gamma", gamma, low=0.0, high=1.0, low_open=True)
        check_number("min_prob", settings["min_prob"], low=0.0,
                     high=1.0 / actor_network.n_actions, high_open=True)
        super().__init__()
        self.actor_network = actor_network
        self.gamma = float(gamma)
        for name, value in settings.items():  # self.alpha, self.credit, ...
            setattr(self, name, float(value) if isinstance(_OPTION_DEFAULTS[name], float) else value)
        n_states, n_actions = actor_network.pi_new.shape
        if self.credit == "model":
            self.transitions = TransitionModel(n_states, n_actions)
            self.register_buffer("state_values", torch.zeros(n_states, dtype=torch.float64))
            # the policy being improved, before the exploration floor is added for sampling
            start = self.prior * actor_network.pi_star + (1 - self.prior) * actor_network.pi_new
            self.register_buffer("preference", start.detach().clone())
            self.register_buffer("optimistic_state_values",
                                 torch.zeros(n_states, dtype=torch.float64))
            # the replan schedule: the pairs' tries at the last update, and whether it settled
            self.register_buffer("planned_tries",
                                 torch.zeros(n_states * n_actions, dtype=torch.float64))
            self.register_buffer("settled", torch.zeros((), dtype=torch.bool))
        # the paper's credit assembles whole episodes; the model's reads transitions
        self.assembler = (
            EpisodeAssembler(table_shape=(n_states, n_actions), gamma=self.gamma,
                             episodes_per_batch=self.episodes_per_batch,
                             max_pending_steps=self.max_pending_steps)
            if self.credit == "episode" else None
        )
        # stopping-rule state, as buffers so that checkpoints carry it
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("recent_returns", torch.zeros(self.window, dtype=torch.float64))
        self.register_buffer("best_average", torch.tensor(-math.inf, dtype=torch.float64))
        self.register_buffer("stale_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("stop_flag", torch.zeros((), dtype=torch.bool))
        # (table, its version, its mean row entropy) when last measured
        self._entropy: tuple | None = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """ERPO has no value estimator: nothing to forward."""

    def reported_policy(self) -> torch.Tensor:
        """The ``[S, A]`` table whose greedy policy a run reports and deploys: with
        ``behaviour="planner"`` the improved table (:attr:`preference`), not the planner's
        actions that the collector follows; otherwise the training policy
        ``w * pi_star + (1 - w) * pi_new``, whose greedy policy is the improved table's once
        ``w`` is 0 (``behaviour="mixture"`` never changes its most probable actions)."""
        if self.credit == "model" and self.behaviour == "planner":
            return self.preference
        return self.actor_network.training_policy()

    @property
    def should_stop(self) -> bool:
        """Whether the stopping rule is met (``w <= epsilon`` and no more improvement)."""
        return bool(self.stop_flag)

    def get_extra_state(self) -> dict:
        """What ``state_dict`` holds besides the buffers: the carried-over steps
        (``credit="episode"``)."""
        return {} if self.assembler is None else self.assembler.state_dict()

    def set_extra_state(self, state: dict) -> None:
        if self.assembler is not None:
            self.assembler.load_state_dict(state)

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
        return compat.unchecked_tensordict(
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
            n_new = model.add(
                states=policy.state_index(batch.get(keys.observation)).reshape(-1),
                actions=policy.action_index(batch.get(keys.action)).reshape(-1),
                rewards=per_step(batch.get(("next", keys.reward)), lead, torch.sum).reshape(-1),
                next_states=policy.state_index(batch.get(("next", keys.observation))).reshape(-1),
                terminated=per_step(batch.get(("next", keys.terminated)), lead, torch.any)
                .reshape(-1),
            )
        if not self._update_due(n_new):
            return self._metrics(torch.zeros(0, dtype=torch.float64), 0, 0.0,
                                 float(policy.w), updated=False)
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
        settled = bool((new_target - target).abs().max() <= SETTLE_TOLERANCE)
        target.copy_(new_target)
        explore = None
        planner = self.behaviour == "planner"
        if self.optimism > 0 or planner:
            q_opt, v_opt = model.optimistic_values(self.optimistic_state_values,
                                                   gamma=self.gamma, sweeps=self.sweeps,
                                                   bonus=self.bonus)
            self.optimistic_state_values.copy_(v_opt)
            explore = planner_actions(q_opt, target) if planner else q_opt.argmax(-1)
        floor = self.min_prob
        if self.exploration > 0:
            visits = model.state_visits().unsqueeze(-1)
            floor = (self.exploration / (1.0 + visits).sqrt()).clamp(self.min_prob,
                                                                      1.0 / target.shape[-1])
        new_pi = behaviour_policy(target, explore=explore, floor=floor, cap=not planner,
                                  optimism=1.0 if planner else self.optimism)
        self.settled.fill_(settled)
        self.planned_tries.copy_(model.pair_tries())
        n_done = int(per_step(batch.get(("next", keys.done)), lead, torch.any).sum())
        return self._commit(new_pi, fitness=q[known], mean_return=v[known.any(-1)].mean().item(),
                            n_episodes=n_done, n_pairs=n_pairs)

    def _update_due(self, n_new: int) -> bool:
        """Whether the batch warrants an update (``replan``): always, or under ``"changes"``
        when the model changed enough to change the values (a transition never seen before,
        or a pair whose tries doubled since the last update, as UCRL2 starts its episodes) or
        the last update still moved the table (it has not settled on the model)."""
        if self.replan == "every" or n_new > 0 or not bool(self.settled):
            return True
        tries = self.transitions.pair_tries()
        planned = self.planned_tries
        return bool((tries >= 2 * planned).logical_and_(planned > 0).any())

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
        return compat.unchecked_tensordict(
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


def _documented_options(doc: str) -> str:
    """``doc`` with its ``<options>`` line replaced by the schema's options of scope ``"loss"``
    (name, type, help, allowed values, default), as Google-style keyword arguments."""
    lines = []
    for option in options("loss"):
        text = f"{option.name} ({option.type.__name__}): {option.help}; {option.allowed()}. " \
               f"Default: {option.default!r}."
        lines += textwrap.wrap(text, 92, initial_indent=" " * 8, subsequent_indent=" " * 12)
    return doc.replace("        <options>\n", "\n".join(lines) + "\n")


def _signature() -> inspect.Signature:
    """``ERPOLoss.__init__``'s signature with every option of the schema, for ``help`` and
    IDEs (the constructor takes them as ``**options``)."""
    keyword = inspect.Parameter.KEYWORD_ONLY
    return inspect.Signature(
        [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD),
         inspect.Parameter("actor_network", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                           annotation=TabularPolicy),
         inspect.Parameter("gamma", keyword, default=0.99, annotation=float)]
        + [inspect.Parameter(o.name, keyword, default=o.default, annotation=o.type)
           for o in options("loss")],
        return_annotation=None,
    )


_OPTION_DEFAULTS = {o.name: o.default for o in options("loss")}
ERPOLoss.__doc__ = _documented_options(ERPOLoss.__doc__)
ERPOLoss.__init__.__signature__ = _signature()
