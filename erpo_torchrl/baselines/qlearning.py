"""Tabular Q-learning over a TorchRL collector: ``--algo qlearning`` and ``qlearning-b``.

The Q table lives in :class:`QTablePolicy` (a buffer, so that TorchRL's weight sync carries it to
the collector's copy), :class:`QLearningLoss` updates it from each collected batch with one-step
TD targets, and :class:`QLearningTrainer` drives both with TorchRL's ``Trainer`` loop, annealing
epsilon by the frames collected. ``qlearning-b`` starts from ``Q*`` of the family's base level
(value iteration on its exact model) instead of zeros.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule
from torchrl.trainers import OptimizationStepper, Trainer

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.common import (
    env_sizes,
    epsilon_greedy_table,
    positive_float,
    positive_int,
    unit_float,
)
from erpo_torchrl.baselines.skeleton import BaselineSetup, quiet_trainer_warnings
from erpo_torchrl.builders import make_collector
from erpo_torchrl.envs import get_level, tabular_model
from erpo_torchrl.tabular import value_iteration
from erpo_torchrl.trainers.erpo import TableTrainer

__all__ = ["QLearningLoss", "QLearningTrainer", "QTablePolicy", "train_qlearning"]


class QTablePolicy(TensorDictModuleBase):
    """Acts epsilon-greedily on a Q table: a uniformly random action with probability
    ``epsilon``, otherwise a greedy one (ties broken uniformly at random).

    Reads the one-hot ``"observation"`` and writes the one-hot ``"action"`` (the encodings of
    ``GymEnv`` and of the batched tabular env). ``q`` and ``epsilon`` are buffers.

    Args:
        n_states (int): number of states.
        n_actions (int): number of actions.

    Keyword Args:
        q (Tensor, optional): ``[n_states, n_actions]`` initial table. Default: zeros.
        epsilon (float): exploration probability in ``[0, 1]``. Default: 1.
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(
        self, n_states: int, n_actions: int, *, q: torch.Tensor | None = None, epsilon: float = 1.0
    ) -> None:
        super().__init__()
        for name, value in (("n_states", n_states), ("n_actions", n_actions)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if q is None:
            q = torch.zeros(n_states, n_actions)
        q = torch.as_tensor(q, dtype=torch.float32).clone()
        if q.shape != (n_states, n_actions):
            raise ValueError(f"q must have shape [{n_states}, {n_actions}], got {tuple(q.shape)}.")
        if not 0 <= epsilon <= 1:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}.")
        self.n_states, self.n_actions = n_states, n_actions
        self.register_buffer("q", q)
        self.register_buffer("epsilon", torch.tensor(float(epsilon)))

    def table(self) -> torch.Tensor:
        """``[S, A]`` probabilities of the acting policy (ties of the greedy part shared)."""
        return epsilon_greedy_table(self.q, float(self.epsilon))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get("observation")
        state = observation.argmax(-1)
        q = self.q[state]
        best = q == q.max(-1, keepdim=True).values
        # one uniform draw among the greedy actions, another among all of them
        greedy = torch.multinomial(best.reshape(-1, self.n_actions).float(), 1).reshape(state.shape)
        random = torch.randint(self.n_actions, state.shape, device=state.device)
        explore = torch.rand(state.shape, device=state.device) < self.epsilon
        action = torch.where(explore, random, greedy)
        one_hot = torch.nn.functional.one_hot(action, self.n_actions).to(observation.dtype)
        tensordict.set("action", one_hot)
        return tensordict


class QLearningLoss(LossModule):
    """The tabular Q-learning update, applied to a collected batch in time order.

    For every step ``(s, a, r, s')`` of the batch,
    ``Q(s, a) <- Q(s, a) + learning_rate * (target - Q(s, a))`` with the one-step TD target
    ``target = r + gamma * (1 - terminated) * max_a' Q(s', a')``.
    The env copies of a batch (its leading dimension) are updated together one time step at a
    time; when several copies visit the same ``(s, a)`` at the same time step, their TD errors
    are averaged. A truncated step (the episode cap) bootstraps from ``s'`` like any other
    non-terminal one. No gradient: the objective edits ``actor_network.q`` in place and returns
    metrics.

    Args:
        actor_network (QTablePolicy): the policy holding the table.

    Keyword Args:
        learning_rate (float): step size in ``(0, 1]``. Default: 0.1.
        gamma (float): discount in ``[0, 1]``. Default: 0.99.
    """

    def __init__(
        self, actor_network: QTablePolicy, *, learning_rate: float = 0.1, gamma: float = 0.99
    ) -> None:
        super().__init__()
        if not isinstance(actor_network, QTablePolicy):
            raise TypeError(
                f"actor_network must be a QTablePolicy, got {type(actor_network).__name__}."
            )
        if not 0 < learning_rate <= 1:
            raise ValueError(f"learning_rate must be in (0, 1], got {learning_rate!r}.")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}.")
        self.actor_network = actor_network
        self.learning_rate = float(learning_rate)
        self.gamma = float(gamma)
        self.updates = 0

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict if tensordict.ndim >= 2 else tensordict.unsqueeze(0)
        batch = batch.reshape(-1, batch.shape[-1])  # [copies, time]
        state = batch.get("observation").argmax(-1)
        action = batch.get("action").argmax(-1)
        reward = batch.get(("next", "reward")).squeeze(-1).to(torch.float32)
        next_state = batch.get(("next", "observation")).argmax(-1)
        continues = ~batch.get(("next", "terminated")).squeeze(-1)
        q = self.actor_network.q
        n_actions = q.shape[-1]
        td_errors = []
        for t in range(batch.shape[-1]):
            target = reward[:, t] + self.gamma * continues[:, t] * q[next_state[:, t]].max(-1).values
            cell = state[:, t] * n_actions + action[:, t]
            td_error = target - q.view(-1)[cell]
            total = torch.zeros(q.numel()).index_add_(0, cell, td_error)
            visits = torch.zeros(q.numel()).index_add_(0, cell, torch.ones_like(td_error))
            q.view(-1).add_(self.learning_rate * total / visits.clamp(min=1))
            td_errors.append(td_error)
        self.updates += 1
        td_errors = torch.cat(td_errors)
        return TensorDict(
            {"td_error_abs": td_errors.abs().mean(), "epsilon": self.actor_network.epsilon.clone()}
        )


class _TableStepper(OptimizationStepper):
    """One table update per collected batch; no optimizer, no backward pass."""

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        return trainer.compute_loss(sub_batch)


class LinearEpsilon:
    """Sets ``policy.epsilon`` from the frames collected: linear from ``initial`` to ``final``
    over ``frames``, then ``final`` (a trainer hook, run before the weights are pushed)."""

    def __init__(self, policy: QTablePolicy, *, initial: float, final: float, frames: int) -> None:
        self.policy, self.initial, self.final, self.frames = policy, initial, final, frames
        self._trainer = None

    def value(self, collected: int) -> float:
        progress = min(collected / self.frames, 1.0)
        return self.initial + progress * (self.final - self.initial)

    def __call__(self) -> None:
        self.policy.epsilon.fill_(self.value(self._trainer.collected_frames))

    def register(self, trainer: Trainer) -> None:
        self._trainer = trainer
        trainer.register_op("post_steps", self)


class QLearningTrainer(TableTrainer):
    """TorchRL's ``Trainer`` loop for :class:`QLearningLoss`, on the set-up of ERPO's
    (:class:`~erpo_torchrl.trainers.erpo.TableTrainer`).

    Per batch: one table update, then epsilon annealed by the frames collected
    (:class:`LinearEpsilon`), then the table and epsilon pushed to the collector's policy
    (:meth:`~erpo_torchrl.trainers.erpo.TableTrainer.push_table`).

    Keyword Args:
        loss_module (QLearningLoss): the objective.
        epsilon_schedule (LinearEpsilon): the exploration schedule.
        progress_bar (bool): show a progress bar. Default: False.
        hooks (list, optional): more hooks with a ``register(trainer)`` method.
        **kwargs: the other arguments of :class:`~erpo_torchrl.trainers.erpo.TableTrainer`:
            ``collector`` (running (a copy of) ``loss_module.actor_network``), ``total_frames``,
            ``logger``, ``seed`` (seeds torch, numpy and the collector), ...
    """

    def __init__(
        self,
        *,
        loss_module: QLearningLoss,
        epsilon_schedule: LinearEpsilon,
        progress_bar: bool = False,
        hooks: list[Any] | None = None,
        **kwargs,
    ) -> None:
        if not isinstance(loss_module, QLearningLoss):
            raise TypeError(f"loss_module must be a QLearningLoss, got {type(loss_module).__name__}.")
        super().__init__(
            loss_module=loss_module, optimization_stepper=_TableStepper(),
            progress_bar=progress_bar, **kwargs,
        )
        epsilon_schedule.register(self)  # before the push, which carries the new epsilon
        self.push_table()
        for hook in hooks or ():
            hook.register(self)


def train_qlearning(env_id: str, *, warm_start: bool = False, **options) -> dict:
    """Tabular Q-learning on ``env_id``, from zeros or (``warm_start``) from ``Q*`` of the
    family's base level; evaluated exactly every ``eval_interval_frames`` frames.

    Args:
        env_id: a registered level.
        warm_start: start from the base level's ``Q*`` (``--algo qlearning-b``).
        **options: the run's other options, those of
            :class:`~erpo_torchrl.baselines.skeleton.BaselineSetup`: ``seed`` (seeds torch and the
            collector), ``hparams`` (overrides of ``hparams/qlearning.yaml``), ``logger``,
            ``backend`` and ``progress_bar``.

    Returns:
        The dict of :func:`~erpo_torchrl.baselines.common.make_result`, ``algo`` ``"qlearning"``
        or ``"qlearning-b"`` (with ``pretrain_frames`` 0: ``Q*`` comes from the model).

    Examples:
        >>> from erpo_torchrl.baselines.qlearning import train_qlearning
        >>> result = train_qlearning("erpo/FrozenLake-L1-v0", hparams={"total_frames": 2048})
        >>> result["frames"], result["algo"]
        (2048, 'qlearning')
    """
    run = BaselineSetup(env_id=env_id, algo="qlearning-b" if warm_start else "qlearning", **options)
    hp = run.load_hparams("qlearning", variant=run.algo)
    num_envs = positive_int(hp, "num_envs")
    frames_per_batch = positive_int(hp, "frames_per_batch")
    total_frames = positive_int(hp, "total_frames")
    exploration_frames = positive_int(hp, "exploration_frames")
    eval_interval = positive_int(hp, "eval_interval_frames")
    learning_rate = positive_float(hp, "learning_rate")
    gamma, eps0, eps1 = (unit_float(hp, k) for k in
                         ("gamma", "exploration_initial_eps", "exploration_final_eps"))
    if frames_per_batch % num_envs:
        raise ValueError(
            f"frames_per_batch must be a multiple of num_envs ({num_envs}), got {frames_per_batch}."
        )

    env, _ = run.build_env(num_envs)
    n_states, n_actions = env_sizes(env)
    q0 = value_iteration(tabular_model(get_level(env_id).base_id)).q_values if warm_start else None
    policy = QTablePolicy(n_states, n_actions, q=q0, epsilon=eps0)
    loss = QLearningLoss(policy, learning_rate=learning_rate, gamma=gamma)
    collector = make_collector(env, policy, frames_per_batch)
    evaluation = run.evaluation(
        policy.table, eval_interval_frames=eval_interval, frames_per_batch=frames_per_batch
    )
    schedule = LinearEpsilon(policy, initial=eps0, final=eps1, frames=exploration_frames)
    with quiet_trainer_warnings():
        trainer = QLearningTrainer(
            collector=collector, total_frames=total_frames, loss_module=loss,
            epsilon_schedule=schedule, logger=run.logger, progress_bar=run.progress_bar,
            seed=run.seed, hooks=[evaluation],
        )
    return run.report(
        trainer, evaluation, hparams=hp, updates=lambda: loss.updates,
        pretrain_frames=0 if warm_start else None,
    )


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_qlearning, name="qlearning", summary="tabular Q-learning from zeros",
                  hparams="qlearning", keywords={"warm_start": False})
register_baseline(train_qlearning, name="qlearning-b",
                  summary="tabular Q-learning from the base level's Q*", hparams="qlearning",
                  keywords={"warm_start": True})
