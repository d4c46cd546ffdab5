"""Tabular Q-learning over a TorchRL collector: ``--algo qlearning`` and ``qlearning-b``.

The Q table lives in :class:`QTablePolicy` (a buffer, so that TorchRL's weight sync carries it to
the collector's copy), :class:`QLearningLoss` updates it from each collected batch with one-step
TD targets, and :class:`QLearningTrainer` drives both with TorchRL's ``Trainer`` loop, annealing
epsilon by the frames collected. ``qlearning-b`` starts from ``Q*`` of the family's base level
(value iteration on its exact model) instead of zeros.
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule
from torchrl.record.loggers import Logger
from torchrl.trainers import OptimizationStepper, Trainer, UpdateWeights

from erpo_torchrl.baselines.common import (
    check_level_size,
    epsilon_greedy_table,
    evaluation_for,
    load_hparams,
    positive_float,
    positive_int,
    train_and_report,
    unit_float,
)
from erpo_torchrl.envs import get_level, tabular_model
from erpo_torchrl.modules.tabular_policy import discrete_encoding
from erpo_torchrl.builders import BACKENDS, make_collector, make_env_for
from erpo_torchrl.tabular import value_iteration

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


class QLearningTrainer(Trainer):
    """TorchRL's ``Trainer`` loop for :class:`QLearningLoss`.

    Per batch: one table update, then epsilon annealed by the frames collected
    (:class:`LinearEpsilon`), then the table and epsilon pushed to the collector's policy with
    TorchRL's ``UpdateWeights``.

    Keyword Args:
        collector: a TorchRL collector running (a copy of) ``loss_module.actor_network``.
        total_frames (int): frame budget.
        loss_module (QLearningLoss): the objective.
        epsilon_schedule (LinearEpsilon): the exploration schedule.
        logger (Logger, optional): a TorchRL logger.
        progress_bar (bool): show a progress bar. Default: False.
        seed (int, optional): seeds torch, numpy and the collector.
        hooks (list, optional): more hooks with a ``register(trainer)`` method.
    """

    def __init__(
        self,
        *,
        collector,
        total_frames: int,
        loss_module: QLearningLoss,
        epsilon_schedule: LinearEpsilon,
        logger: Logger | None = None,
        progress_bar: bool = False,
        seed: int | None = None,
        hooks: list[Any] | None = None,
    ) -> None:
        if not isinstance(loss_module, QLearningLoss):
            raise TypeError(f"loss_module must be a QLearningLoss, got {type(loss_module).__name__}.")
        super().__init__(
            collector=collector,
            total_frames=total_frames,
            frame_skip=1,
            optim_steps_per_batch=1,
            loss_module=loss_module,
            optimizer=None,
            optimization_stepper=_TableStepper(),
            logger=logger,
            progress_bar=progress_bar,
            seed=seed,
            log_interval=0,
        )
        epsilon_schedule.register(self)
        weights = partial(TensorDict.from_module, loss_module.actor_network)
        update_weights = UpdateWeights(collector, 1, policy_weights_getter=weights)
        self.register_op("post_steps", update_weights)
        for hook in hooks or ():
            hook.register(self)


def train_qlearning(
    env_id: str,
    *,
    seed: int = 0,
    warm_start: bool = False,
    hparams: dict | None = None,
    logger: Logger | None = None,
    backend: str = "tabular",
    progress_bar: bool = False,
) -> dict:
    """Tabular Q-learning on ``env_id``, from zeros or (``warm_start``) from ``Q*`` of the
    family's base level; evaluated exactly every ``eval_interval_frames`` frames.

    Args:
        env_id: a registered level.
        seed: seeds torch and the collector.
        warm_start: start from the base level's ``Q*`` (``--algo qlearning-b``).
        hparams: overrides of ``hparams/qlearning.yaml`` (its keys only).
        logger: a TorchRL logger, or ``None``.
        backend: ``"tabular"`` (the batched env) or ``"gym"`` (``GymEnv``).
        progress_bar: show a progress bar.

    Returns:
        The dict of :func:`~erpo_torchrl.baselines.common.make_result`, ``algo`` ``"qlearning"``
        or ``"qlearning-b"`` (with ``pretrain_frames`` 0: ``Q*`` comes from the model).

    Examples:
        >>> from erpo_torchrl.baselines.qlearning import train_qlearning
        >>> result = train_qlearning("erpo/FrozenLake-L1-v0", hparams={"total_frames": 2048})
        >>> result["frames"], result["algo"]
        (2048, 'qlearning')
    """
    algo = "qlearning-b" if warm_start else "qlearning"
    spec = get_level(env_id)
    hp = load_hparams("qlearning", spec.family, variant=algo, overrides=hparams)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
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
    model = tabular_model(env_id)
    check_level_size(env_id, model)

    torch.manual_seed(seed)
    env = make_env_for(env_id, backend=backend, num_envs=num_envs)
    n_states, _ = discrete_encoding(env.observation_spec_unbatched["observation"], "observation")
    n_actions, _ = discrete_encoding(env.action_spec_unbatched, "action")
    q0 = value_iteration(tabular_model(spec.base_id)).q_values if warm_start else None
    policy = QTablePolicy(n_states, n_actions, q=q0, epsilon=eps0)
    loss = QLearningLoss(policy, learning_rate=learning_rate, gamma=gamma)
    collector = make_collector(env, policy, frames_per_batch)
    evaluation = evaluation_for(env_id, policy.table, eval_interval_frames=eval_interval,
                                frames_per_batch=frames_per_batch)
    schedule = LinearEpsilon(policy, initial=eps0, final=eps1, frames=exploration_frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        trainer = QLearningTrainer(
            collector=collector, total_frames=total_frames, loss_module=loss,
            epsilon_schedule=schedule, logger=logger, progress_bar=progress_bar, seed=seed,
            hooks=[evaluation],
        )
    return train_and_report(
        trainer, evaluation, updates=lambda: loss.updates,
        env_id=env_id, algo=algo, seed=seed, backend=backend, hparams=hp,
        pretrain_frames=0 if warm_start else None,
    )
