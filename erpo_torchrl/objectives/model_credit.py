"""The default credit (``credit="model"``): action values on an empirical model of the change.

Every step ``(s, a, r, s')`` of a batch is counted into an empirical model of the environment
(:class:`~erpo_torchrl.objectives.transition_model.TransitionModel`, all batches so far). The
fitness of a tried pair is its action value ``Q(s, a)`` under the improved table ``pi`` on that
model, and the replicator step moves ``pi`` towards the better pairs::

    pi(s, a) <- pi(s, a) * exp(eta * A(s, a) / regret(s))        (selection="exponential")

(:func:`~erpo_torchrl.objectives.selection.exponential_update`; ``A`` the advantage, optionally
on confidence bounds). The collector then samples ``pi`` with exploration added: an optimistic
(R-max) planner's action, and a floor on every entry (``optimism``, ``exploration``,
``behaviour``). No episode needs to end; the batch must hold ``("next", observation)``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from erpo_torchrl.modules.tabular_policy import TabularPolicy
from erpo_torchrl.objectives.credit import Credit, CreditStep
from erpo_torchrl.objectives.episodes import per_step
from erpo_torchrl.objectives.selection import (
    behaviour_policy,
    confident_values,
    exponential_update,
    planner_actions,
    ratio_update,
    safe_actions,
    tied_best,
)
from erpo_torchrl.objectives.transition_model import TransitionModel
from erpo_torchrl.options import LossOptions

__all__ = ["SETTLE_TOLERANCE", "ModelCredit"]

# an update that moves no entry of the table by more than this has settled on the model
SETTLE_TOLERANCE = 1e-4


class ModelCredit(Credit):
    """Fitness of a pair: its action value under the improved table on the empirical model.

    Args:
        policy: the policy being adapted; the improved table starts as ``prior * pi_star +
            (1 - prior) * pi_new``.

    Keyword Args:
        options: the loss's options (the model credit's are read: ``eta``, ``sweeps``,
            ``confidence``, ``optimism``, ``replan``, ``behaviour``, ``bonus``,
            ``exploration``, ``exploration_states``, ``planner_ties``, ``explorers``,
            ``prior``, and ``selection``, ``alpha``, ``min_prob``).
        gamma: the discount of the values.
    """

    def __init__(self, policy: TabularPolicy, *, options: LossOptions, gamma: float):
        super().__init__()
        self.options = options
        self.gamma = gamma
        n_states, n_actions = policy.pi_new.shape
        self.transitions = TransitionModel(n_states, n_actions)
        # the values of the improved table, warm-starting the next update's backups
        self.register_buffer("state_values", torch.zeros(n_states, dtype=torch.float64))
        start = options.prior * policy.pi_star + (1 - options.prior) * policy.pi_new
        self.register_buffer("improved_table", start.detach().clone())
        self.register_buffer("optimistic_state_values", torch.zeros(n_states, dtype=torch.float64))
        # the replan schedule: the pairs' tries at the last update, and whether it settled
        self.register_buffer("planned_tries", torch.zeros(n_states * n_actions, dtype=torch.float64))
        self.register_buffer("settled", torch.zeros((), dtype=torch.bool))
        # the last table the collector was given (rebuilt whole at the first update of a
        # process: not in checkpoints)
        self._sampled: torch.Tensor | None = None
        self._explore: torch.Tensor | None = None  # the exploring copies' table, kept likewise
        if options.safe_report > 0:  # the reported policy: the base's actions, until beaten
            self.register_buffer("reported_actions", policy.pi_star.argmax(-1).clone())
            self.register_buffer("reported_state_values",
                                 torch.zeros(n_states, dtype=torch.float64))

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self._sampled = None  # rows of another run's tables: rebuilt whole at the next update
        self._explore = None

    def improved(self, policy: TabularPolicy) -> torch.Tensor:
        return self.improved_table

    def step_on_episodes(self, episodes: TensorDictBase, *, policy: TabularPolicy,
                         keys) -> CreditStep | None:
        return self.step(episodes, policy=policy, keys=keys)  # transitions need no episodes

    def step(self, batch: TensorDictBase, *, policy: TabularPolicy, keys) -> CreditStep | None:
        """The batch's transitions join the model; if that calls for an update (``replan``),
        the improved table takes a replicator step on its action values, and the table the
        collector samples is it with exploration added."""
        n_new = self._count(batch, policy, keys)
        if not self._update_due(n_new):
            return None
        o, model, table = self.options, self.transitions, self.improved_table
        # on the rows of the states acted from: the others hold no tried pair and do not move
        rows, q, known, v = model.acted_action_values(table, self.state_values, gamma=self.gamma,
                                                      sweeps=o.sweeps)
        self.state_values.copy_(v)
        old_rows = table[rows]
        selected = q
        if o.confidence > 0:
            errors = model.standard_errors(q, v, gamma=self.gamma, acted_rows=True)
            selected = confident_values(q, errors, old_rows, confidence=o.confidence)
        if o.selection == "exponential":
            new_rows, n_pairs = exponential_update(old_rows, selected, known, eta=o.eta,
                                                   min_prob=o.min_prob)
        else:
            new_rows, n_pairs = ratio_update(old_rows, selected, known, alpha=o.alpha,
                                             min_prob=o.min_prob)
        settled = not rows.numel() or bool((new_rows - old_rows).abs().max() <= SETTLE_TOLERANCE)
        table[rows] = new_rows
        if o.safe_report > 0:
            self._update_report(table)
        sampled, sampled_rows = self._exploring(table)
        self.settled.fill_(settled)
        # the tries of the rows acted from (the others are 0 now and were at the last update)
        self.planned_tries.view(-1, model.n_actions)[rows] = model.acted_tries()
        n_done = int(per_step(batch.get(("next", keys.done)), batch.batch_size, torch.any).sum())
        return CreditStep(sampled, fitness=q[known], mean_return=v[rows].mean().item(),
                          n_episodes=n_done, n_pairs=n_pairs, rows=sampled_rows,
                          explore=self._explore if o.explorers > 0 else None)

    def _update_report(self, table: torch.Tensor) -> None:
        """``safe_report``: each state's reported action becomes the improved table's best
        where that is better on the model by more than the noise, both valued under the
        reported policy itself (a policy-improvement step of the reported policy, so that the
        reported actions improve together)."""
        model, n_actions = self.transitions, table.shape[-1]
        reported = torch.nn.functional.one_hot(self.reported_actions, n_actions).double()
        q, _, v = model.action_values(reported, self.reported_state_values, gamma=self.gamma,
                                      sweeps=self.options.sweeps)
        self.reported_state_values.copy_(v)
        errors = model.standard_errors(q, v, gamma=self.gamma)
        # one try shows no spread, whatever the dynamics: a challenger needs two
        verified = model.pair_tries().view_as(table) >= 2
        self.reported_actions.copy_(safe_actions(table.argmax(-1), self.reported_actions, q,
                                                 errors, verified,
                                                 confidence=self.options.safe_report))

    def _pending(self, table: torch.Tensor) -> torch.Tensor | None:
        """``safe_report``: the pairs the report waits on, the improved table's best actions
        that differ from the reported ones and were tried once (a second try shows whether
        their outcome varies), for the planner to head for as it heads for untried pairs."""
        if self.options.safe_report <= 0:
            return None
        best = table.argmax(-1)
        once = self.transitions.pair_tries().view_as(table) == 1
        waiting = torch.nn.functional.one_hot(best, table.shape[-1]).bool()
        return waiting & once & (best != self.reported_actions).unsqueeze(-1)

    def reported(self, policy: TabularPolicy) -> torch.Tensor:
        """The ``[S, A]`` table whose greedy policy is reported: the improved table, or with
        ``safe_report`` the one-hot table of the actions that passed the safe test."""
        if self.options.safe_report > 0:
            return torch.nn.functional.one_hot(self.reported_actions,
                                               self.improved_table.shape[-1]).to(policy.pi_new)
        return self.improved_table

    def _count(self, batch: TensorDictBase, policy: TabularPolicy, keys) -> int:
        """Counts the batch's transitions into the model; returns how many were never seen."""
        lead = batch.batch_size
        if batch.get(("next", keys.observation), None) is None:
            raise KeyError(
                f"credit='model' needs the next observation of every step, "
                f"{('next', keys.observation)!r}, which this batch lacks (TorchRL collectors "
                "write it); credit='episode' needs only rewards and done flags."
            )
        with torch.inference_mode(False):  # the model's buffers stay ordinary tensors
            return self.transitions.add(
                states=policy.state_index(batch.get(keys.observation)).reshape(-1),
                actions=policy.action_index(batch.get(keys.action)).reshape(-1),
                rewards=per_step(batch.get(("next", keys.reward)), lead, torch.sum).reshape(-1),
                next_states=policy.state_index(batch.get(("next", keys.observation))).reshape(-1),
                terminated=per_step(batch.get(("next", keys.terminated)), lead, torch.any)
                .reshape(-1),
            )

    def _exploring(self, table: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The table the collector samples: ``table`` mixed with the optimistic planner's
        action (share ``optimism``; ``behaviour="planner"``: the planner's action, its ties
        broken towards the table's best), every entry at least the exploration floor; and the
        states whose rows were computed again (``None``: every row).

        A state never acted from has a fixed row here (its table row, its planner's choice
        and its floor do not move until it is acted from), so after the first update only the
        rows of the states acted from are computed again."""
        o, model = self.options, self.transitions
        explore = None
        planner = o.behaviour == "planner"
        rows = model.acted_states() if self._sampled is not None else None

        def of(tensor):  # the rows computed this time
            return tensor if rows is None else tensor[rows]
        if o.optimism > 0 or planner or o.explorers > 0:
            q_opt, v_opt = model.optimistic_values(self.optimistic_state_values,
                                                   gamma=self.gamma, sweeps=o.sweeps,
                                                   bonus=o.bonus, pending=self._pending(table),
                                                   acted_rows=rows is not None)
            self.optimistic_state_values.copy_(v_opt)
            if o.optimism > 0 or planner:
                ties_to_table = planner or o.planner_ties == "table"
                explore = (planner_actions(q_opt, of(table)) if ties_to_table
                           else q_opt.argmax(-1))
            if o.explorers > 0:  # the exploring copies: the planner alone
                self._exploring_rows(q_opt, of(table), rows)
        floor = o.min_prob
        if o.exploration > 0:
            visits = model.state_visits() if rows is None else model.acted_tries().sum(-1)
            floor = (o.exploration / (1.0 + visits.unsqueeze(-1)).sqrt()).clamp(
                o.min_prob, 1.0 / table.shape[-1])
            if o.exploration_states == "visited":  # a state never visited follows the table
                floor = torch.where(visits.unsqueeze(-1) > 0, floor, o.min_prob)
        sampled = behaviour_policy(of(table), explore=explore, floor=floor, cap=not planner,
                                   optimism=1.0 if planner else o.optimism)
        if rows is None:
            self._sampled = sampled
        else:  # in place: the loss copies the changed rows into the policy
            self._sampled[rows] = sampled
        return self._sampled, rows

    def _exploring_rows(self, q_opt: torch.Tensor, table_rows: torch.Tensor,
                        rows: torch.Tensor | None) -> None:
        """The exploring copies' table (``explorers``): the optimistic planner's best actions,
        every entry at least ``min_prob``; kept as the sampled table is (only ``rows``, the
        states acted from, computed again). Where several untried pairs tie, a state acted from
        spreads its mass evenly over them, so that the copies, drawing apart, head for
        different ones (clones otherwise, on a single-start level); a state never acted from
        (every pair tied) takes the table's best action, as the base policy would."""
        if rows is None:  # the first update: every state, ties to the table's best
            explore = torch.nn.functional.one_hot(planner_actions(q_opt, table_rows),
                                                  q_opt.shape[-1]).double()
        else:
            explore = tied_best(q_opt).double()
        explore = behaviour_policy(explore / explore.sum(-1, keepdim=True),
                                   floor=self.options.min_prob, cap=False).to(table_rows.dtype)
        if rows is None:
            self._explore = explore
        else:
            self._explore[rows] = explore

    def _update_due(self, n_new: int) -> bool:
        """Whether the batch warrants an update (``replan``): always, or under ``"changes"``
        when the model changed enough to change the values (a transition never seen before,
        or a pair whose tries doubled since the last update, as UCRL2 starts its episodes) or
        the last update still moved the table (it has not settled on the model)."""
        if self.options.replan == "every" or n_new > 0 or not bool(self.settled):
            return True
        model = self.transitions
        tries = model.acted_tries()  # the rows never acted from are 0 in both
        planned = self.planned_tries.view(-1, model.n_actions)[model.acted_states()]
        return bool((tries >= 2 * planned).logical_and_(planned > 0).any())
