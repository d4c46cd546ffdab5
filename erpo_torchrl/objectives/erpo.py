"""ERPO: the loss-free objective of Evolutionary Robust Policy Optimization.

Each call of :class:`ERPOLoss` consumes one collector batch, asks its credit for a new table
and writes it, with no gradient (in place, under ``torch.inference_mode``; the returned
TensorDict holds metrics only). The credit is the fitness estimate of a pair
(:mod:`~erpo_torchrl.objectives.credit`):

- ``credit="model"`` (the default, :class:`~erpo_torchrl.objectives.model_credit.ModelCredit`):
  the pair's action value on an empirical model of the changed environment, improved with an
  exponential replicator step, sampled with exploration added;
- ``credit="episode"`` (the paper's Algorithm 1,
  :class:`~erpo_torchrl.objectives.episode_credit.EpisodeCredit`): the mean return of the
  batch's whole episodes that contain it, in line 11's replicator step
  ``pi_new(s, a) <- pi_new(s, a) * alpha * E[f(tau_{s,a})] / E[f(tau_s)]``.

Under both, the loss then moves the base policy's weight ``w`` down by ``nu`` and steps the
stopping rule. ``docs/algorithm.md`` states every option and why its default is what it is.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule

from erpo_torchrl import compat
from erpo_torchrl.modules.tabular_policy import TabularPolicy
from erpo_torchrl.objectives.credit import CreditStep
from erpo_torchrl.objectives.episode_credit import EpisodeCredit
from erpo_torchrl.objectives.model_credit import ModelCredit
from erpo_torchrl.options import LossOptions, check_number

__all__ = ["ERPOLoss"]


class ERPOLoss(LossModule):
    """Evolutionary Robust Policy Optimization as a loss-free TorchRL objective.

    Each call consumes one collector batch and updates ``actor_network.pi_new``, the table the
    collector samples (beside the base policy ``pi_star``, with weight ``w``), with its credit's
    replicator step (``credit``, :attr:`credit`):

    - ``"model"`` (the default): every step ``(s, a, r, s')`` of the batch is counted into an
      empirical model of the environment; the fitness of a pair is its action value under the
      improved table (:attr:`improved`) on that model, an exponential replicator step improves
      that table, and ``pi_new`` is it with exploration added (``optimism``, ``exploration``,
      ``behaviour``). No episode needs to end; the batch must hold ``("next", observation)``.
    - ``"episode"``: the paper's Algorithm 1. Steps of episodes that end in the batch
      (``("next", done)``) are grouped into episodes (with the steps of the same episodes
      carried over from earlier batches, keyed by the collector's trajectory ids or, in a batch
      without them, by the row of consecutive steps they continue), and ``pi_new`` (here the
      improved table itself) takes line 11's step on their returns.

    After each update ``w`` decreases by ``nu`` (not below 0), and :attr:`should_stop` says
    whether the stopping rule is met. The options are checked and kept, frozen, in
    :attr:`options` (a :class:`~erpo_torchrl.options.LossOptions`). There are no parameters and
    nothing to differentiate: the returned TensorDict holds metrics only (no ``loss_*`` entry).

    Args:
        actor_network (TabularPolicy): the policy to adapt; it holds ``pi_star``, ``pi_new``, ``w``.

    Keyword Args:
        gamma (float): discount of the fitness (discounted returns and values), in ``(0, 1]``;
            a run passes its environment's. Default: 0.99.
        credit (str): fitness of a pair: its action value on the empirical transition model
            ('model'), or the mean return of the episodes containing it ('episode', the
            paper's); one of ('episode', 'model'). Default: 'model'.
        selection (str): the step on the values: pi * exp(eta * A / regret) ('exponential'),
            or the paper's pi * alpha * f(s, a) / f(s) on shifted values ('ratio'); one of
            ('ratio', 'exponential'). Default: 'exponential'.
        alpha (float): replicator gain of credit='episode' and selection='ratio'; in (0,
            inf). Default: 3.0.
        nu (float): decrease of w after each update; in (0, 1). Default: 0.01.
        epsilon (float): w threshold of the stopping rule; in (0, 1). Default: 0.01.
        delta (float): improvement threshold of the stopping rule; in [0, inf). Default:
            0.001.
        min_prob (float): probability floor of every entry of an updated row (below 1 /
            n_actions); in [0, 1). Default: 0.001.
        stopping (str): stopping rule: 'paper' (w <= epsilon and the batch's mean return
            improved by at most delta), 'patience' (no gain of the windowed mean for
            patience updates), 'never' (the frame budget ends the run); one of ('patience',
            'paper', 'never'). Default: 'never'.
        window (int): batches averaged by stopping='patience'; a positive integer up to
            1,000,000. Default: 20.
        patience (int): informative updates without gain before stopping='patience' stops; a
            positive integer up to 1,000,000. Default: 100.
        episodes_per_batch (int): episodes that must end before an update of
            credit='episode' (the paper's episodes per batch); until then they are carried
            over; a positive integer up to 1,000,000. Default: 30.
        counting (str): credit='episode': one update per visited pair per batch ('unique'),
            or one per occurrence ('occurrence', the pseudo-code's loop); one of ('unique',
            'occurrence'). Default: 'unique'.
        fitness_transform (str): credit='episode': subtract the batch's lowest return
            ('shift', needed for negative rewards), or use returns as they are ('none'); one
            of ('shift', 'none'). Default: 'shift'.
        alpha_scope (str): credit='episode': alpha multiplies the pairs of states whose
            episodes have positive mean fitness ('informative'), or every visited pair
            ('visited', the literal reading); one of ('informative', 'visited'). Default:
            'informative'.
        max_pending_steps (int): credit='episode': most steps of unfinished episodes carried
            over; a positive integer up to 100,000,000. Default: 10000000.
        eta (float): credit='model': selection strength of the exponential step; in (0,
            inf). Default: 1.0.
        sweeps (int): credit='model': Bellman backups per update of each value estimate
            (warm-started); a positive integer up to 10,000. Default: 20.
        confidence (float): credit='model': select on confidence bounds, the incumbent at Q
            + c * standard error and the others at Q - c * standard error; 0 selects on Q;
            in [0, inf). Default: 2.0.
        safe_report (float): credit='model' with behaviour='planner': c of the test the
            improved table's best action must pass to replace a state's reported action (at
            first the base policy's): Q - c * se above the reported action's Q + c * se,
            both valued under the reported policy on the model (se: the standard errors of
            the confidence bounds), and the best action tried at least twice; 0: report the
            improved table's greedy policy; in [0, inf). Default: 0.0.
        optimism (float): credit='model': share of the sampling given to an optimistic
            (R-max) planner that heads for untried pairs; in [0, 1]. Default: 0.5.
        replan (str): credit='model': update after every batch ('every'), or only when the
            model changed enough to matter ('changes': a transition never seen, a pair whose
            tries doubled, or a table not yet settled on the model); one of ('every',
            'changes'). Default: 'every'.
        behaviour (str): credit='model': how the collector explores around the improved
            table: 'mixture' samples the table mixed with the optimistic planner's action
            (share optimism, never above the table's best action); 'planner' acts on the
            planner, its ties broken towards the table's best action (R-max's acting,
            ordered by the base policy), and the run reports the improved table's greedy
            policy; one of ('mixture', 'planner'). Default: 'mixture'.
        bonus (float): credit='model': the optimistic planner's bonus of a tried pair, bonus
            * (range of the rewards seen) / sqrt(tries) (MBIE-EB); 0: optimism on untried
            pairs only (R-max); in [0, inf). Default: 0.0.
        exploration (float): credit='model': c of the sampling floor c / sqrt(1 + visits of
            the state); in [0, inf). Default: 0.3.
        exploration_states (str): credit='model': where the sampling floor applies: on every
            state ('all': a state never visited is sampled uniformly, at most 1 / A an
            action) or on the states acted from ('visited': a state never visited follows
            the table, as the base policy would); one of ('all', 'visited'). Default: 'all'.
        planner_ties (str): credit='model' with behaviour='mixture': the optimistic
            planner's action where untried pairs tie ('first': the first of them, as every
            state never acted from ties; 'table': the table's best action if it is among
            them, as behaviour='planner' always breaks them); one of ('first', 'table').
            Default: 'first'.
        explorers (int): credit='model' with behaviour='mixture': env copies (the first of
            each batch of copies) that act on the optimistic planner alone, its ties broken
            towards the table's best action, for as long as the run lasts, while the others
            sample the mixture (a detour is then followed to its end, as R-max follows it);
            0: none; an integer >= 0 up to 100,000. Default: 0.
        prior (float): credit='model': weight of the base policy in the table the
            improvement starts from; in [0, 1). Default: 0.9.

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
        >>> [round(p, 4) for p in model_loss.improved[0].tolist()]  # exp(-1) : exp(1)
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
        gamma: float = 0.99,
        # <generated ERPOLoss keywords>
        credit: str = "model",
        selection: str = "exponential",
        alpha: float = 3.0,
        nu: float = 0.01,
        epsilon: float = 0.01,
        delta: float = 0.001,
        min_prob: float = 0.001,
        stopping: str = "never",
        window: int = 20,
        patience: int = 100,
        episodes_per_batch: int = 30,
        counting: str = "unique",
        fitness_transform: str = "shift",
        alpha_scope: str = "informative",
        max_pending_steps: int = 10_000_000,
        eta: float = 1.0,
        sweeps: int = 20,
        confidence: float = 2.0,
        safe_report: float = 0.0,
        optimism: float = 0.5,
        replan: str = "every",
        behaviour: str = "mixture",
        bonus: float = 0.0,
        exploration: float = 0.3,
        exploration_states: str = "all",
        planner_ties: str = "first",
        explorers: int = 0,
        prior: float = 0.9,
        # </generated ERPOLoss keywords>
    ) -> None:
        chosen = {name: value for name, value in locals().items() if name in _OPTION_NAMES}
        if not isinstance(actor_network, TabularPolicy):
            raise TypeError(
                f"actor_network must be a TabularPolicy, got {type(actor_network).__name__}."
            )
        checked = LossOptions(**chosen)
        if checked.safe_report > 0 and (checked.credit, checked.behaviour) != ("model", "planner"):
            raise ValueError(
                "safe_report applies to credit='model' with behaviour='planner' (the reported "
                "policy is then not the one sampled), got credit="
                f"{checked.credit!r}, behaviour={checked.behaviour!r}.")
        if checked.explorers > 0 and (checked.credit, checked.behaviour) != ("model", "mixture"):
            raise ValueError(
                "explorers applies to credit='model' with behaviour='mixture' (the other copies "
                f"sample the mixture), got credit={checked.credit!r}, "
                f"behaviour={checked.behaviour!r}.")
        check_number("gamma", gamma, low=0.0, high=1.0, low_open=True)
        check_number("min_prob", checked.min_prob, low=0.0,
                     high=1.0 / actor_network.n_actions, high_open=True)
        super().__init__()
        self.actor_network = actor_network
        self.gamma = float(gamma)
        self.options = checked
        self.credit = (
            ModelCredit(actor_network, options=self.options, gamma=self.gamma)
            if self.options.credit == "model"
            else EpisodeCredit(tuple(actor_network.pi_new.shape), options=self.options,
                               gamma=self.gamma)
        )
        # stopping-rule state, as buffers so that checkpoints carry it
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("recent_returns",
                             torch.zeros(self.options.window, dtype=torch.float64))
        self.register_buffer("best_average", torch.tensor(-math.inf, dtype=torch.float64))
        self.register_buffer("stale_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("stop_flag", torch.zeros((), dtype=torch.bool))
        # (table, its version, its mean row entropy) when last measured
        self._entropy: tuple | None = None
        self._register_load_state_dict_pre_hook(_renamed_old_keys, with_module=True)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """ERPO has no value estimator: nothing to forward."""

    def reported_policy(self) -> torch.Tensor:
        """The ``[S, A]`` table whose greedy policy a run reports and deploys: with
        ``behaviour="planner"`` the improved table (:attr:`improved`), not the planner's
        actions that the collector follows (with ``safe_report``, only its actions that passed
        the safe test, the base policy's elsewhere); otherwise the training policy
        ``w * pi_star + (1 - w) * pi_new``, whose greedy policy is the improved table's once
        ``w`` is 0 (``behaviour="mixture"`` never changes its most probable actions)."""
        if self.options.credit == "model" and self.options.behaviour == "planner":
            return self.credit.reported(self.actor_network)
        return self.actor_network.training_policy()

    @property
    def improved(self) -> torch.Tensor:
        """The ``[S, A]`` table the credit improves: ``pi_new`` under ``credit="episode"``;
        under ``credit="model"`` the table that ``pi_new`` adds exploration to
        (:mod:`~erpo_torchrl.objectives.credit`)."""
        return self.credit.improved(self.actor_network)

    @property
    def should_stop(self) -> bool:
        """Whether the stopping rule is met (``w <= epsilon`` and no more improvement)."""
        return bool(self.stop_flag)

    @property
    def pending(self) -> ReplayBuffer | None:
        """The steps carried over (``credit="episode"``; ``None`` for the model's credit)."""
        return self.credit.pending

    @property
    def pending_steps(self) -> int:
        """Number of steps carried over, waiting for their episode to end."""
        return self.credit.pending_steps

    # ---- the update ---------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Runs one ERPO update on a collector batch and returns its metrics."""
        _check_batch(tensordict)
        with torch.inference_mode():
            step = self.credit.step(tensordict, policy=self.actor_network, keys=self.tensor_keys)
            return self._commit(step)

    def update_from_episodes(self, episodes: TensorDictBase) -> TensorDictBase:
        """Runs one ERPO update on stored, complete episodes (a logged dataset, a replay buffer's
        content). Every episode must end with a done step; nothing is carried over.

        Examples:
            >>> # buffer = ReplayBuffer(storage=LazyTensorStorage(...)) filled by a collector
            >>> # metrics = loss.update_from_episodes(buffer[:])
        """
        _check_batch(episodes)
        with torch.inference_mode():
            step = self.credit.step_on_episodes(episodes, policy=self.actor_network,
                                                keys=self.tensor_keys)
            return self._commit(step)

    def _commit(self, step: CreditStep | None) -> TensorDict:
        """Writes the credit's new table, steps ``w`` and the stopping rule, and returns the
        metrics; with no step (the credit called for no update yet), the metrics only."""
        policy = self.actor_network
        w = float(policy.w)
        if step is None:
            return self._metrics(torch.zeros(0, dtype=torch.float64), 0, 0.0, w, updated=False)
        if step.rows is None:
            change = (step.table - policy.pi_new).abs().sum(-1).max().item()
            policy.pi_new.copy_(step.table)
        else:  # the other rows are those of the table given before: they did not change
            new_rows = step.table[step.rows]
            change = ((new_rows - policy.pi_new[step.rows]).abs().sum(-1).max().item()
                      if step.rows.numel() else 0.0)
            policy.pi_new[step.rows] = new_rows
        if step.explore is not None:
            policy.set_explorers(self.options.explorers, step.explore, rows=step.rows)
        self._entropy = _row_entropies(policy.pi_new, self._entropy, step.rows)
        policy.set_weight(max(w - self.options.nu, 0.0))
        self.updates += 1
        self._step_stopping_rule(step.mean_return, informative=step.n_pairs > 0)
        return self._metrics(step.fitness, step.n_episodes, change, w, updated=True,
                             n_pairs=step.n_pairs)

    def _step_stopping_rule(self, mean_return: float, informative: bool) -> None:
        o = self.options
        previous = self.recent_returns[(self.updates - 2) % o.window].item()
        self.recent_returns[(self.updates - 1) % o.window] = mean_return
        w_done = float(self.actor_network.w) <= o.epsilon
        if o.stopping == "paper":
            improved = self.updates.item() < 2 or mean_return - previous > o.delta
            self.stop_flag.fill_(w_done and not improved)
        elif o.stopping == "patience":
            n = min(int(self.updates), o.window)
            average = self.recent_returns[:n].mean()
            if average > self.best_average + o.delta:
                self.best_average.copy_(average)
                self.stale_updates.zero_()
            elif informative:
                # a batch that taught nothing (no episode fitter than the worst) is no evidence
                # that learning has stalled: ERPO is still searching
                self.stale_updates += 1
            self.stop_flag.fill_(
                w_done and int(self.updates) >= o.window and int(self.stale_updates) >= o.patience
            )

    def _metrics(self, returns, n_episodes, change, w, *, updated, n_pairs=0) -> TensorDict:
        self._entropy = _row_entropies(self.actor_network.pi_new, self._entropy)
        entropy = self._entropy[2].mean()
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


def _row_entropies(pi: torch.Tensor, cached: tuple | None,
                   rows: torch.Tensor | None = None) -> tuple:
    """``(pi, its version, [S] entropy of each row)``: from ``cached`` where it is still that
    of ``pi`` (its version counts in-place writes), or, just after ``rows`` of ``pi`` were
    written, ``cached`` with those rows computed again; otherwise every row."""
    def entropy(table):
        return -(table * torch.log(table.clamp_min(1e-12))).sum(-1)
    if cached is not None and cached[0] is pi:
        if cached[1] == pi._version:
            return cached
        if rows is not None and cached[1] == pi._version - 1:  # one write since: those rows
            cached[2][rows] = entropy(pi[rows])
            return pi, pi._version, cached[2]
    return pi, pi._version, entropy(pi)


def _check_batch(batch: TensorDictBase) -> None:
    if batch.batch_dims == 0:
        raise ValueError("ERPOLoss needs a batch of steps, got a TensorDict with no batch dim.")


# checkpoints written before the credits were modules of their own kept the credit's state on
# the loss itself: their keys, and the credit's key now
_OLD_KEYS = {
    "state_values": "credit.state_values",
    "preference": "credit.improved_table",
    "optimistic_state_values": "credit.optimistic_state_values",
    "planned_tries": "credit.planned_tries",
    "settled": "credit.settled",
}


def _renamed_old_keys(module, state_dict, prefix, *args) -> None:
    """Reads a checkpoint of the older layout (see :data:`_OLD_KEYS`) into this one."""
    for key in [k for k in state_dict if k.startswith(prefix)]:
        name = key[len(prefix):]
        if name in _OLD_KEYS or name.startswith("transitions."):
            new = _OLD_KEYS.get(name, "credit." + name)
            state_dict[prefix + new] = state_dict.pop(key)
        elif name == "_extra_state":  # the carried-over steps of the episode credit, or {}
            state = state_dict.pop(key)
            if isinstance(module.credit, EpisodeCredit):
                state_dict[prefix + "credit._extra_state"] = state


_OPTION_NAMES = frozenset(f.name for f in dataclasses.fields(LossOptions))
