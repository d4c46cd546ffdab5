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
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.objectives import LossModule

from erpo_torchrl.modules.tabular_policy import TabularPolicy
from erpo_torchrl.objectives.selection import (
    behaviour_policy,
    confident_values,
    exponential_update,
    ratio_update,
)
from erpo_torchrl.objectives.transition_model import TransitionModel

__all__ = ["ERPOLoss", "episode_returns", "replicator_update"]

Counting = Literal["unique", "occurrence"]
FitnessTransform = Literal["shift", "none"]
AlphaScope = Literal["informative", "visited"]
StoppingRule = Literal["patience", "paper", "never"]
Credit = Literal["episode", "model"]
Selection = Literal["ratio", "exponential"]

# the per-step view ERPOLoss builds from a batch (ERPOLoss._steps), also the carry-over layout
_STEP_DTYPES = {
    "state": torch.long,
    "action": torch.long,
    "reward": torch.float64,
    "done": torch.bool,
    "traj": torch.long,
}


def episode_returns(
    episode: torch.Tensor, reward: torch.Tensor, n_episodes: int, gamma: float
) -> torch.Tensor:
    """Discounted return of each episode from its steps.

    Args:
        episode: ``[M]`` episode index in ``[0, n_episodes)`` of each step, steps of one episode
            in time order (not necessarily contiguous). Index ``n_episodes`` marks a step of no
            finished episode: it is ignored.
        reward: ``[M]`` reward of each step.
        n_episodes: number of episodes.
        gamma: discount factor.

    Returns:
        ``[n_episodes]`` float64 returns ``sum_t gamma^t r_t``.
    """
    # only rewarded steps add to a return (few of them in sparse-reward tasks), so only their
    # time index t is needed: their rank among the episode's steps
    rewarded = (reward != 0).nonzero().squeeze(1)
    ep = episode[rewarded]
    t = _ranks_in_episodes(episode, rewarded, n_episodes)
    return _discounted_returns(ep, reward[rewarded], t, n_episodes, gamma)


def _ranks_in_episodes(episode: torch.Tensor, at: torch.Tensor, n_episodes: int) -> torch.Tensor:
    """The time index of the steps ``at`` in their episodes (steps of one episode in time order
    in ``episode``, not necessarily contiguous)."""
    lengths = torch.bincount(episode, minlength=n_episodes + 1)
    first = torch.cumsum(lengths, 0) - lengths
    return _stable_rank(episode, at) - first[episode[at]]


def _discounted_returns(episode, reward, t, n_episodes, gamma) -> torch.Tensor:
    """``[n_episodes]`` sums of ``gamma^t r`` over steps (in this order) of the episodes
    ``episode`` (the no-episode index ``n_episodes`` ignored)."""
    device = reward.device
    discount = torch.pow(torch.tensor(gamma, dtype=torch.float64, device=device), t.double())
    returns = torch.zeros(n_episodes + 1, dtype=torch.float64, device=device).index_add_(
        0, episode, reward.double() * discount
    )
    return returns[:n_episodes]


def _stable_rank(key: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
    """Where the elements ``key[at]`` land in a stable sort of ``key``.

    Sorts the runs of equal consecutive keys rather than the elements: the steps of an episode
    come in a few runs (one per collector batch it spans), and the result is right for any order.
    """
    n = key.numel()
    new_run = torch.ones(n, dtype=torch.bool, device=key.device)
    torch.ne(key[1:], key[:-1], out=new_run[1:])
    start = new_run.nonzero().squeeze(1)
    length = torch.diff(start, append=start.new_tensor([n]))
    order = torch.argsort(key[start], stable=True)
    # a run begins in the sorted list after all runs sorted before it
    sorted_start = torch.empty_like(start)
    sorted_start[order] = torch.cumsum(length[order], 0) - length[order]
    run = torch.searchsorted(start, at, right=True) - 1
    return sorted_start[run] + at - start[run]


def _presence(keys, bits, n_index, fitness):
    """Sum of fitness and count of episodes containing each index, from the sorted distinct keys
    ``episode << bits | index`` (so each episode counts once, and sums run in episode order)."""
    idx = keys & ((1 << bits) - 1)
    f = fitness.index_select(0, keys >> bits)
    total = torch.zeros(n_index, dtype=torch.float64, device=fitness.device).index_add_(0, idx, f)
    count = torch.bincount(idx, minlength=n_index)
    return total, count


@torch.no_grad()
def replicator_update(
    pi: torch.Tensor,
    states: torch.Tensor,
    actions: torch.Tensor,
    episodes: torch.Tensor,
    fitness: torch.Tensor,
    *,
    alpha: float,
    counting: Counting = "unique",
    alpha_scope: AlphaScope = "informative",
    min_prob: float = 0.0,
) -> tuple[torch.Tensor, int]:
    """Line 11 of Algorithm 1 on a table, for one batch of episodes (a pure function).

    Args:
        pi: ``[S, A]`` the policy to update (rows are distributions).
        states, actions, episodes: ``[M]`` state, action and episode index of every step;
            episode index ``E`` marks a step of no finished episode, which is ignored.
        fitness: ``[E]`` non-negative fitness of every episode.
        alpha: the replicator gain, > 0.
        counting: ``"unique"`` multiplies each visited pair once per batch; ``"occurrence"``
            multiplies it once per occurrence in the batch (the pseudo-code's loop), i.e. by the
            factor to the power of its number of occurrences.
        alpha_scope: ``"informative"`` updates only pairs at states whose episodes have
            positive mean fitness; ``"visited"`` also multiplies by ``alpha`` the pairs at states
            where ``E[f(tau_s)] = 0`` (ratio 0/0 read as 1), as a literal reading of the paper does.
        min_prob: probability floor of every entry of the updated rows (then renormalised), so
            no action loses all support.

    Returns:
        The updated ``[S, A]`` table (a new tensor) and the number of ``(s, a)`` pairs updated.
    """
    keys = _step_keys(states, actions, episodes, pi.shape, fitness.numel())
    return _replicator_update_on_keys(
        pi, keys, fitness, alpha=alpha, counting=counting, alpha_scope=alpha_scope,
        min_prob=min_prob,
    )


def _step_keys(states, actions, episodes, table_shape, n_episodes, out=None) -> torch.Tensor:
    """The key ``(episode, state, action)`` of every step, packed in bit fields (so that
    splitting a key is a shift and a mask; a division costs several times more) and ordered as
    that triple; int32 where they fit (:func:`_key_dtype`), written to ``out`` if given."""
    n_states, n_actions = table_shape
    a_bits, s_bits = (n_actions - 1).bit_length(), (n_states - 1).bit_length()
    if out is None:
        out = torch.empty(states.shape, dtype=_key_dtype(table_shape, n_episodes),
                          device=states.device)
    # two passes, the first straight from the int64 indices into the key's dtype
    torch.add(actions, states, alpha=1 << a_bits, out=out)
    return out.add_(episodes, alpha=1 << (s_bits + a_bits))


def _key_dtype(table_shape, n_episodes) -> torch.dtype:
    """int32 where the keys of :func:`_step_keys` fit (they sort about twice as fast)."""
    bits = sum((n - 1).bit_length() for n in table_shape)
    return torch.int32 if (n_episodes + 1) << bits <= torch.iinfo(torch.int32).max else torch.int64


def _replicator_update_on_keys(
    pi, keys, fitness, *, alpha, counting, alpha_scope, min_prob
) -> tuple[torch.Tensor, int]:
    """:func:`replicator_update` on the steps' keys from :func:`_step_keys` (in any order)."""
    n_states, n_actions = pi.shape
    n_episodes = fitness.numel()
    a_bits, s_bits = (n_actions - 1).bit_length(), (n_states - 1).bit_length()
    pair_span = n_states << a_bits  # pair s * 2^a_bits + a indexes a [S, 2^a_bits] table
    # the sorted keys; those of the no-episode index E come last and are cut off
    keys = torch.sort(keys).values
    limit = torch.tensor(n_episodes << (s_bits + a_bits), dtype=keys.dtype, device=keys.device)
    keys = keys[: int(torch.searchsorted(keys, limit))]
    if counting == "occurrence":
        pairs = torch.bincount(keys & ((1 << (s_bits + a_bits)) - 1), minlength=pair_span)
        occurrences = pairs.view(n_states, 1 << a_bits)[:, :n_actions]
    # the distinct keys: a pass dropping repeats (a sort then this is faster than torch.unique)
    keys = torch.unique_consecutive(keys)
    sum_sa, n_sa = _presence(keys, s_bits + a_bits, pair_span, fitness)
    # the (episode, state) keys, still sorted: no second sort
    state_keys = torch.unique_consecutive(keys >> a_bits)
    sum_s, n_s = _presence(state_keys, s_bits, n_states, fitness)
    sum_sa = sum_sa.view(n_states, 1 << a_bits)[:, :n_actions]
    n_sa = n_sa.view(n_states, 1 << a_bits)[:, :n_actions]
    mean_sa = sum_sa / n_sa.clamp_min(1)
    mean_s = (sum_s / n_s.clamp_min(1)).unsqueeze(-1)
    visited = n_sa > 0
    informative = visited & (mean_s > 0)

    # log of the factor alpha * E[f(tau_sa)] / E[f(tau_s)] where updated (-inf where the ratio
    # is 0), else 0
    log_factor = torch.where(
        informative, math.log(alpha) + torch.log(mean_sa / mean_s.clamp_min(1e-300)), 0.0
    )
    updated = informative
    if alpha_scope == "visited":
        log_factor = torch.where(visited & ~informative, math.log(alpha), log_factor)
        updated = visited
    if counting == "occurrence":
        log_factor = log_factor * occurrences.to(log_factor.dtype)

    rows = updated.any(-1)
    old = pi.double()
    log_pi = torch.log(old) + log_factor  # log 0 = -inf: a zero entry stays zero
    # normalise in log space: factors ** occurrences overflow a float64 otherwise
    log_norm = torch.logsumexp(log_pi, -1, keepdim=True)
    new_rows = torch.exp(log_pi - log_norm)
    if min_prob > 0:
        new_rows = new_rows.clamp_min(min_prob)
        new_rows = new_rows / new_rows.sum(-1, keepdim=True)
    # a row whose mass would vanish (every entry 0) keeps its old values
    keep = ~rows | ~torch.isfinite(log_norm.squeeze(-1))
    out = torch.where(keep.unsqueeze(-1), old, new_rows).to(pi.dtype)
    return out, int(updated[~keep].sum())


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
        # steps of episodes not finished yet, in time order per episode
        self.pending = self._pending_buffer(min(max_pending_steps, 1 << 16))
        # stopping-rule state, as buffers so that checkpoints carry it
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("recent_returns", torch.zeros(window, dtype=torch.float64))
        self.register_buffer("best_average", torch.tensor(-math.inf, dtype=torch.float64))
        self.register_buffer("stale_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("stop_flag", torch.zeros((), dtype=torch.bool))
        # done steps among the carried-over ones (episodes that ended while an update waited)
        self._pending_ends = 0
        # for data without trajectory ids, the number of rows the carried-over steps continue
        # (their "traj" is then their row); None when they are keyed by trajectory ids
        self._pending_rows: int | None = None
        # (table, its version, its mean row entropy) when last measured
        self._entropy: tuple | None = None
        # memory for the joined steps, kept from one batch to the next: fresh megabytes for
        # every batch cost more in page faults than the work done in them
        self._workspace: dict[str, TensorDict] = {}

    @staticmethod
    def _pending_buffer(capacity: int, device: torch.device | str = "cpu") -> ReplayBuffer:
        """An empty carry-over buffer of ``capacity`` steps on ``device``, its tensor storage
        allocated here (a lazy storage allocates on its first write, and logs it)."""
        # ordinary tensors even when grown inside forward's inference mode: a user's own
        # writes to the buffer, outside that mode, must stay possible
        with torch.inference_mode(False):
            storage = TensorDict(
                {key: torch.empty(capacity, dtype=dtype, device=device)
                 for key, dtype in _STEP_DTYPES.items()},
                [capacity],
                device=device,
            )
            buffer = ReplayBuffer(storage=TensorStorage(storage, device=device), batch_size=1)
        buffer.empty()  # a storage built on given tensors counts them as written
        return buffer

    def _scratch(self, name: str, n: int, dtypes: dict, device: torch.device) -> TensorDict:
        """``n`` steps of the entries ``dtypes`` in the workspace ``name`` (grown as needed)."""
        buffer = self._workspace.get(name)
        if (
            buffer is None
            or buffer.shape[0] < n
            or buffer.device != device
            or any(buffer.get(key).dtype != d for key, d in dtypes.items())
        ):
            size = 1 << max(n - 1, 0).bit_length()
            with torch.inference_mode(False):  # as the carry-over buffer (_pending_buffer)
                buffer = TensorDict(
                    {key: torch.empty(size, dtype=d, device=device) for key, d in dtypes.items()},
                    [size],
                    device=device,
                )
            self._workspace[name] = buffer
        return TensorDict._new_unsafe(  # buffer[:n], without TensorDict indexing's checks
            {key: value[:n] for key, value in buffer.items()},
            batch_size=torch.Size([n]),
            device=buffer.device,
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """ERPO has no value estimator: nothing to forward."""

    @property
    def should_stop(self) -> bool:
        """Whether the stopping rule is met (``w <= epsilon`` and no more improvement)."""
        return bool(self.stop_flag)

    @property
    def pending_steps(self) -> int:
        """Number of steps carried over, waiting for their episode to end."""
        return len(self.pending)

    # ---- episode assembly -------------------------------------------------------------------
    def _steps(self, batch: TensorDictBase, traj: torch.Tensor) -> TensorDict:
        """The compact per-step view ERPO needs of a batch with trajectory ids, flattened."""
        return _flat(self._row_streams(batch)).set("traj", traj.reshape(-1).long())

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
        reward = _per_step(batch.get(("next", keys.reward)), lead, torch.sum)
        done = _per_step(batch.get(("next", keys.done)), lead, torch.any)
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

    def _check_layout(self, rows: int | None) -> None:
        """Refuses a batch of another layout than the one the carried-over steps continue:
        ``rows`` rows of consecutive steps, or (``None``) steps keyed by trajectory ids."""
        if not len(self.pending) or self._pending_rows == rows:
            return
        if self._pending_rows is None:
            theirs = "episodes keyed by trajectory ids"
        else:
            theirs = f"{self._pending_rows} rows"
            if rows is None:
                theirs += " of a batch without them"
        this = "trajectory ids" if rows is None else f"{rows} rows of steps"
        raise ValueError(
            f"this batch has {this}, but the {len(self.pending)} carried-over steps continue "
            f"{theirs}: keep the layout of the batches of a run the same."
        )

    def _complete_row_episodes(
        self, streams: TensorDict
    ) -> tuple[torch.Tensor, torch.Tensor, int] | None:
        """:meth:`_complete_episodes` for rows of consecutive steps (no trajectory ids).

        The carried-over steps hold their row as ``"traj"``. The episodes are numbered row by
        row, then in time order: counts of done flags give every step its episode, so there is
        no id table, no sort of the batch and no join of the carried-over steps with it.
        """
        n_rows, n_time = streams.shape
        self._check_layout(n_rows)
        done = streams["done"]
        flat = _flat(streams)
        if self._pending_ends + int(done.sum()) < self.episodes_per_batch:
            # too few episodes end (each ends with one done step): the batch waits, appended
            rows = torch.arange(n_rows, device=done.device).repeat_interleave(n_time)
            self._carry_over(flat.set("traj", rows), append=True, rows=n_rows)
            return None
        pending = self.pending[:]
        if self._pending_ends:
            # batches appended while the update waited: their episodes are numbered from counts
            # of done flags along each row, so the rows' steps go in row-major time order
            pending = _take(pending, torch.sort(pending["traj"], stable=True).indices)
        episode, pending_episode, n_episodes, tails = _row_episodes(
            done, pending["traj"], pending["done"] if self._pending_ends else None
        )
        episode = episode.reshape(-1)
        # keys and returns first: the storage the pending view reads is rewritten below
        table_shape = self.actor_network.pi_new.shape
        n_pending = pending.shape[0]
        # the carried-over steps' keys, then the batch's, written in place into one buffer
        keys = self._scratch(
            "keys", n_pending + episode.numel(), {"key": _key_dtype(table_shape, n_episodes)},
            done.device,
        )["key"]
        _step_keys(pending["state"], pending["action"], pending_episode, table_shape,
                   n_episodes, out=keys[:n_pending])
        _step_keys(flat["state"], flat["action"], episode, table_shape, n_episodes,
                   out=keys[n_pending:])
        returns = _row_returns(done, episode, flat["reward"], pending_episode, pending["reward"],
                               n_episodes, self.gamma)
        # what waits: the steps after the last done of their row (the batch's tail of the row,
        # and in a row with no done yet, its carried-over steps too)
        waiting = _take(flat, tails).set("traj", tails // n_time)
        row_rest = (pending_episode == n_episodes).nonzero().squeeze(1)
        if row_rest.numel():
            # in each row its carried-over steps first: the rows' steps stay in time order
            waiting = torch.cat([_take(pending, row_rest), waiting])
        self._carry_over(waiting, rows=n_rows)
        return keys, returns, n_episodes

    def _complete_episodes(
        self, steps: TensorDict
    ) -> tuple[torch.Tensor, torch.Tensor, int] | None:
        """Joins carried-over steps with new ones and stores the steps of unfinished episodes for
        later.

        Returns:
            What :meth:`_update` takes: the key of every step (:func:`_step_keys`) and the
            return of every finished episode, the episodes numbered ``0, ..., n - 1`` in the
            order of their trajectory ids (steps of unfinished ones read ``n``: no episode), and
            the number ``n`` of finished episodes. ``None`` (everything waits) when fewer than
            ``episodes_per_batch`` episodes finished.
        """
        if self._pending_ends + int(steps["done"].sum()) < self.episodes_per_batch:
            # too few episodes end (each ends with one done step): everything waits, unjoined
            self._carry_over(steps, append=True)
            return None
        self._check_layout(None)
        if len(self.pending):
            n = len(self.pending) + steps.shape[0]
            joined = self._scratch("joined", n, _STEP_DTYPES, steps["traj"].device)
            steps = torch.cat([self.pending[:], steps], out=joined)
        ended, slot = _trajectory_ends(steps)
        n_complete = int(ended.sum())
        if n_complete < self.episodes_per_batch:
            self._carry_over(steps)
            return None
        unfinished = ~ended.index_select(0, slot)
        self._carry_over(_take(steps, unfinished.nonzero().squeeze(1)))
        # the finished trajectories numbered 0, 1, ... in the order of their ids; the steps of
        # the others stay where they are, marked n_complete: no compaction of the finished ones
        episode = (torch.cumsum(ended, 0) - 1).index_select(0, slot)
        episode.masked_fill_(unfinished, n_complete)
        return self._keys_and_returns(steps, episode, n_complete)

    def _carry_over(
        self, waiting: TensorDict, *, append: bool = False, rows: int | None = None
    ) -> None:
        """Replaces the carried-over steps with ``waiting``, or appends ``waiting`` to them
        (left as they are on refusal); ``rows`` is the number of rows they continue, ``None``
        for steps keyed by trajectory ids."""
        kept = len(self.pending) if append else 0
        total = kept + waiting.shape[0]
        if total > self.max_pending_steps:
            raise RuntimeError(
                f"{total} steps of unfinished episodes exceed max_pending_steps="
                f"{self.max_pending_steps}: episodes this long need a step cap (TimeLimit) or a "
                "larger max_pending_steps."
            )
        device = waiting["state"].device
        if total > self.pending.storage.max_size or device != self.pending.storage.device:
            # a larger buffer, or one where the batches are (the steps join them there)
            grown = 1 << (max(total, self.pending.storage.max_size) - 1).bit_length()
            old = self.pending
            self.pending = self._pending_buffer(min(grown, self.max_pending_steps), device)
            if kept:
                self._store(old[:].to(device), 0)
        elif not append:
            self.pending.empty()
        if waiting.shape[0]:
            # written in the storage's dtypes (a float32 reward is kept as float64, exactly)
            self._store(waiting, kept)
        self._pending_ends = (self._pending_ends if append else 0) + int(waiting["done"].sum())
        self._pending_rows = rows

    def _store(self, steps: TensorDict, start: int) -> None:
        """Writes ``steps`` to the carry-over buffer after its first ``start`` steps, as its
        ``extend`` would (the buffer's length, then its writer's cursor, move past them) but as
        one slice of its tensor storage: ``extend`` writes through an index tensor, several
        times slower."""
        end = start + steps.shape[0]
        self.pending.storage.set(slice(start, end), steps)
        writer = self.pending.writer
        cursor = end % self.pending.storage.max_size
        writer.load_state_dict({**writer.state_dict(), "_cursor": cursor})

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
                finished = self._complete_row_episodes(self._row_streams(tensordict))
            else:
                finished = self._complete_episodes(self._steps(tensordict, traj))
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
                rewards=_per_step(batch.get(("next", keys.reward)), lead, torch.sum).reshape(-1),
                next_states=policy.state_index(batch.get(("next", keys.observation))).reshape(-1),
                terminated=_per_step(batch.get(("next", keys.terminated)), lead, torch.any)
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
        n_done = int(_per_step(batch.get(("next", keys.done)), lead, torch.any).sum())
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
                streams = self._row_streams(episodes)
                done = streams["done"]
                no_rows = torch.zeros(0, dtype=torch.long, device=done.device)
                episode, _, n_episodes, tails = _row_episodes(done, no_rows, None)
                unfinished = tails.numel()
                if unfinished:
                    raise ValueError(
                        f"update_from_episodes needs complete episodes; the last {unfinished} "
                        "steps of some rows have no done step after them."
                    )
                steps = _flat(streams)
                return self._update(*self._keys_and_returns(steps, episode.reshape(-1), n_episodes))
            steps = self._steps(episodes, traj)
            ended, slot = _trajectory_ends(steps)
            unfinished = ~ended[slot]
            if unfinished.any():
                raise ValueError(
                    f"update_from_episodes needs complete episodes; {int(unfinished.sum())} steps "
                    f"belong to episodes with no done step (trajectory ids "
                    f"{torch.unique(steps['traj'][unfinished])[:5].tolist()}...)."
                )
            # every trajectory ended: number them 0, 1, ... in the order of their ids
            episode = (torch.cumsum(ended, 0) - 1)[slot]
            return self._update(*self._keys_and_returns(steps, episode, int(ended.sum())))

    def _keys_and_returns(
        self, steps: TensorDict, episode: torch.Tensor, n_episodes: int
    ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """What :meth:`_update` takes, from steps in time order with their episode index."""
        keys = _step_keys(steps["state"], steps["action"], episode,
                          self.actor_network.pi_new.shape, n_episodes)
        returns = episode_returns(episode, steps["reward"], n_episodes, self.gamma)
        return keys, returns, n_episodes

    def _update(self, keys: torch.Tensor, returns: torch.Tensor, n_episodes: int) -> TensorDict:
        """The update on ``n_episodes`` complete episodes: the key of every step from
        :func:`_step_keys` (of the no-episode index ``n_episodes`` for steps of unfinished
        episodes) and the return of every episode."""
        new_pi, n_pairs = _replicator_update_on_keys(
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
                "pending_steps": torch.tensor(len(self.pending)),
            },
            batch_size=torch.Size([]),
        )


def _trajectory_ends(steps: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """Which trajectories of ``steps`` end there, in a table in the order of their ids.

    The table has a slot per id from the lowest to the highest when the ids are that dense (the
    collector's trajectory ids count up: no sort needed), else one per distinct id (one sort).
    Slots of ids absent from ``steps`` read ``False``.

    Returns:
        ``ended`` (``[n_slots]``) and ``slot`` (``[M]``, each step's slot).
    """
    traj = steps["traj"]
    lowest, highest = (int(x) for x in torch.aminmax(traj)) if traj.numel() else (0, 0)
    if highest - lowest < 2 * traj.numel():
        slot, n_slots = traj - lowest, highest - lowest + 1
    else:
        ids, slot = torch.unique(traj, return_inverse=True)
        n_slots = ids.numel()
    ended = torch.zeros(n_slots, dtype=torch.bool, device=traj.device)
    return ended.index_fill_(0, slot[steps["done"]], True), slot


def _row_returns(
    done: torch.Tensor,
    episode: torch.Tensor,
    reward: torch.Tensor,
    pending_episode: torch.Tensor,
    pending_reward: torch.Tensor,
    n_episodes: int,
    gamma: float,
) -> torch.Tensor:
    """:func:`episode_returns` of rows of consecutive steps: the carried-over steps (in
    row-major time order) then the batch's ``[R, T]`` rows, which come after them in time.

    In the batch, a step's time index comes from the layout (steps since the last done before
    it in its row, plus the episode's carried-over steps), not from a sort of the episodes.
    """
    n_time = done.shape[1]
    episode, reward = episode.reshape(-1), reward.reshape(-1)
    rewarded = (reward != 0).nonzero().squeeze(1)
    ep = episode[rewarded]
    done_at = done.reshape(-1).nonzero().squeeze(1)
    # the last done before each rewarded step, if in the same row, ends the episode before it
    before = torch.searchsorted(done_at, rewarded) - 1
    last = torch.where(before >= 0, done_at[before.clamp_min(0)], -1) if done_at.numel() \
        else torch.full_like(rewarded, -1)
    row_start = rewarded - rewarded % n_time
    t = rewarded - torch.where(last >= row_start, last + 1, row_start)
    rewarded_reward = reward[rewarded]
    if pending_episode.numel():
        if rewarded.numel():
            carried = torch.bincount(pending_episode, minlength=n_episodes + 1)
            t = t + carried[ep]  # zero but for a row's first episode of the batch
        at = (pending_reward != 0).nonzero().squeeze(1)
        if at.numel():  # none where rewards come only with the end of an episode
            # the carried-over contributions first, as in time
            t = torch.cat([_ranks_in_episodes(pending_episode, at, n_episodes), t])
            ep = torch.cat([pending_episode[at], ep])
            rewarded_reward = torch.cat([pending_reward[at], rewarded_reward.double()])
    return _discounted_returns(ep, rewarded_reward, t, n_episodes, gamma)


def _row_episodes(
    done: torch.Tensor, pending_rows: torch.Tensor, pending_done: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, int, torch.Tensor]:
    """The episode of every step of rows of consecutive steps, numbered row by row in time order.

    Args:
        done: ``[R, T]`` done flags of the batch.
        pending_rows: ``[P]`` rows of the steps carried over from earlier batches, which come
            before the batch in their rows; in time order within each row (and in row-major
            order if some of their done flags are set).
        pending_done: ``[P]`` their done flags, or ``None`` when none is set.

    Returns:
        ``[R, T]`` and ``[P]`` episode indices, the number ``n`` of finished episodes (steps
        after the last done of their row read ``n``: no finished episode), and the flat indices
        (``r * T + t``, row-major) of the batch's steps after the last done of their row.
    """
    # int32 counts where they fit: half the memory traffic of int64
    small = done.numel() + pending_rows.numel() <= torch.iinfo(torch.int32).max
    # done flags before each step in its row: the row's episode the step belongs to
    before = torch.cumsum(done, -1, dtype=torch.int32 if small else torch.int64)
    n_batch = before[:, -1].clone()
    before.sub_(done.view(torch.uint8))  # a bool tensor takes no part in a subtraction
    if pending_done is None:
        n_pending = torch.zeros_like(n_batch)
        pending_before = torch.zeros_like(pending_rows)
    else:
        flags = pending_done.to(n_batch.dtype)
        n_pending = torch.zeros_like(n_batch).index_add_(0, pending_rows, flags)
        rows_before = torch.cumsum(n_pending, 0) - n_pending
        pending_before = torch.cumsum(flags, 0) - flags - rows_before[pending_rows]
    n_ends = n_pending + n_batch
    n = int(n_ends.sum())
    # number of each row's first episode (in the counts' dtype: a wider one would have every
    # step's count converted to it)
    first = torch.cumsum(n_ends, 0, dtype=n_ends.dtype) - n_ends
    # a row's count of earlier done flags reaches its total just after its last done: the rows'
    # unfinished tails, found by a search per row instead of a pass over every step
    tails = _row_suffixes(torch.searchsorted(before, n_batch.unsqueeze(-1)).squeeze(-1),
                          done.shape[1])
    episode = before.add_((first + n_pending).unsqueeze(-1))
    episode.view(-1).index_fill_(0, tails, n)
    pending_episode = pending_before + first[pending_rows]
    pending_episode.masked_fill_(pending_before >= n_ends[pending_rows], n)
    return episode, pending_episode, n, tails


def _row_suffixes(start: torch.Tensor, n_time: int) -> torch.Tensor:
    """The flat indices ``r * n_time + t`` of the steps ``t >= start[r]`` of every row,
    row-major."""
    lengths = n_time - start
    total = int(lengths.sum())
    # each suffix's first flat index less the suffixes before it, over its length, plus a count
    shift = torch.arange(start.numel(), device=start.device) * n_time + start
    shift -= torch.cumsum(lengths, 0) - lengths
    return torch.repeat_interleave(shift, lengths, output_size=total) + torch.arange(
        total, device=start.device
    )


def _per_step(value: torch.Tensor, lead: torch.Size, reduce) -> torch.Tensor:
    """One value per step of a ``lead``-shaped batch from an entry of shape ``lead + (...)``: a
    view when the entry holds one value per step, else ``reduce`` over its trailing dims."""
    value = value.reshape(*lead, -1)
    return value[..., 0] if value.shape[-1] == 1 else reduce(value, -1)


def _take(steps: TensorDict, index: torch.Tensor) -> TensorDict:
    """The steps at ``index`` (an index select per entry: cheaper than indexing by a mask)."""
    return TensorDict._new_unsafe(
        {key: value.index_select(0, index) for key, value in steps.items()},
        batch_size=torch.Size([index.numel()]),
        device=steps.device,
    )


def _flat(steps: TensorDict) -> TensorDict:
    """``[R, T]`` steps as ``[R * T]``, row-major (views): TensorDict.reshape, without its
    checks of every entry."""
    return TensorDict._new_unsafe(
        {key: value.reshape(-1) for key, value in steps.items()},
        batch_size=torch.Size([steps.numel()]),
        device=steps.device,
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
