"""What every baseline shares: hyperparameter files, networks, exact evaluation and the result.

Every baseline is measured the way ERPO is: its policy is tabulated (the action probabilities,
or the greedy action of its Q-values, at every state of the level's tabular model) and that table
is evaluated exactly with :func:`~erpo_torchrl.tabular.evaluate_policy` by
:class:`~erpo_torchrl.trainers.ExactEvaluation`, every ``eval_interval_frames`` frames during
training. ``frames_to_converge`` is therefore the same quantity for every algorithm: the frames
collected at the first evaluation from which the greedy policy stayed within 1% of ``V*``.
"""

from __future__ import annotations

import copy
import math
import os
import shutil
import time
from typing import Any, Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import OneHotCategorical, ProbabilisticActor, ValueOperator

from erpo_torchrl.envs import base_policy, get_level, level_ids, tabular_model
from erpo_torchrl.modules.tabular_policy import discrete_encoding
from erpo_torchrl.baselines.hparams import HPARAM_FILES, load_hparams
from erpo_torchrl.builders import BACKENDS, make_env_for
from erpo_torchrl.run_result import RunResult, exact_returns
from erpo_torchrl.tabular import TabularModel, table_sha256
from erpo_torchrl.trainers import ExactEvaluation

__all__ = [
    "HPARAM_FILES",
    "MLP",
    "EpochMinibatches",
    "UpdateCounter",
    "actor_critic_loss",
    "actor_table",
    "compiles",
    "env_sizes",
    "epsilon_greedy_table",
    "evaluation_for",
    "family_levels",
    "load_hparams",
    "make_actor_critic",
    "make_result",
    "resolve_env_factory",
    "start_evaluation",
    "tabulate",
]

def positive_int(hparams: dict, name: str) -> int:
    """``hparams[name]`` checked to be a positive integer (a clear error naming it if not)."""
    value = hparams[name]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}.")
    return value


def positive_float(hparams: dict, name: str, *, allow_zero: bool = False) -> float:
    """``hparams[name]`` checked to be a finite float ``> 0`` (or ``>= 0`` with ``allow_zero``)."""
    value = hparams[name]
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}.")
    return float(value)


def unit_float(hparams: dict, name: str) -> float:
    """``hparams[name]`` checked to lie in ``[0, 1]``."""
    value = hparams[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}.")
    return float(value)


# where compiling PPO's loss pays back the time it takes (docs/performance.md): from about
# 150,000 frames with a cold compile cache, on one thread here
COMPILE_FROM_FRAMES = 250_000


def compiles(setting, total_frames: int) -> bool:
    """Whether a run of ``total_frames`` compiles its loss, by its ``compile`` setting: ``true``
    or ``false``, or ``"auto"``: from :data:`COMPILE_FROM_FRAMES` frames, where a C++ compiler
    (what ``torch.compile`` builds its CPU kernels with) is found. Hydra gives a string field's
    ``true``/``false`` as text, so those are read too."""
    text = str(setting).lower() if isinstance(setting, (bool, str)) else None
    if text not in ("true", "false", "auto"):
        raise ValueError(f"compile must be true, false or 'auto', got {setting!r}.")
    if text != "auto":
        return text == "true"
    compiler = os.environ.get("CXX") or "g++"
    return total_frames >= COMPILE_FROM_FRAMES and shutil.which(compiler) is not None


def family_levels(env_id: str) -> list[str]:
    """The ids of the numbered levels (L0, L1, ...) of ``env_id``'s family, in level order."""
    family = get_level(env_id).family
    levels = [level for level in map(get_level, level_ids())
              if level.family == family and level.level >= 0]
    return [level.env_id for level in sorted(levels, key=lambda level: level.level)]


class MLP(nn.Module):
    """A multilayer perceptron over a one-hot (integer) observation.

    The observation is cast to float first, so it takes the ``int64`` one-hot observations of
    ``GymEnv`` and of the batched tabular env as they are. Weights are initialised orthogonally
    with gain ``hidden_gain`` in the hidden layers and ``output_gain`` in the last one, biases at
    zero (the initialisation of stable-baselines3's on-policy networks), unless ``init`` is
    ``"default"`` (PyTorch's, as stable-baselines3's Q-networks).

    Args:
        in_features (int): size of the observation.
        out_features (int): size of the output.

    Keyword Args:
        hidden (list of int): sizes of the hidden layers. Default: ``[64, 64]``.
        activation (str): ``"tanh"`` or ``"relu"``. Default: ``"tanh"``.
        init (str): ``"orthogonal"`` or ``"default"``. Default: ``"orthogonal"``.
        hidden_gain (float): orthogonal gain of the hidden layers. Default: ``sqrt(2)``.
        output_gain (float): orthogonal gain of the output layer. Default: 1.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        hidden: list[int] | tuple[int, ...] = (64, 64),
        activation: str = "tanh",
        init: str = "orthogonal",
        hidden_gain: float = math.sqrt(2),
        output_gain: float = 1.0,
    ) -> None:
        super().__init__()
        activations = {"tanh": nn.Tanh, "relu": nn.ReLU}
        if activation not in activations:
            raise ValueError(f"activation must be one of {sorted(activations)}, got {activation!r}.")
        if init not in ("orthogonal", "default"):
            raise ValueError(f"init must be 'orthogonal' or 'default', got {init!r}.")
        if not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden):
            raise ValueError(f"hidden must be a list of positive integers, got {hidden!r}.")
        sizes = [in_features, *hidden]
        layers: list[nn.Module] = []
        for n_in, n_out in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(n_in, n_out), activations[activation]()]
        layers.append(nn.Linear(sizes[-1], out_features))
        self.net = nn.Sequential(*layers)
        if init == "orthogonal":
            linears = [m for m in self.net if isinstance(m, nn.Linear)]
            for i, layer in enumerate(linears):
                nn.init.orthogonal_(layer.weight, output_gain if i == len(linears) - 1 else hidden_gain)
                nn.init.zeros_(layer.bias)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation.float())


@torch.no_grad()
def tabulate(module, n_states: int, out_key: str, *, in_key: str = "observation") -> torch.Tensor:
    """Runs a TensorDict module on the one-hot observation of every state; returns ``out_key``.

    Args:
        module: a ``TensorDictModule`` reading ``in_key`` (one-hot, ``int64``, as the envs give).
        n_states: the number of states of the tabular model.
        out_key: what to return, e.g. ``"logits"`` or ``"action_value"``: ``[n_states, ...]``.
    """
    observation = torch.eye(n_states, dtype=torch.int64)
    td = TensorDict({in_key: observation}, batch_size=[n_states])
    return module(td).get(out_key).detach().float()


def env_sizes(env: EnvBase) -> tuple[int, int]:
    """``(n_states, n_actions)`` of a TorchRL env with one-hot (or categorical) discrete specs."""
    n_states, _ = discrete_encoding(env.observation_spec_unbatched["observation"], "observation")
    n_actions, _ = discrete_encoding(env.action_spec_unbatched, "action")
    return n_states, n_actions


def make_actor_critic(env: EnvBase, *, hidden: list[int]) -> tuple[ProbabilisticActor, ValueOperator]:
    """The actor and critic of PPO and A2C: separate tanh MLPs over the one-hot observation.

    The actor writes ``"logits"`` and samples a one-hot ``"action"`` (with its log-probability);
    the critic writes ``"state_value"``. Initialised as stable-baselines3's ``MlpPolicy``
    (orthogonal, gain 0.01 on the logits and 1 on the value).
    """
    n_states, n_actions = env_sizes(env)
    logits = TensorDictModule(
        MLP(n_states, n_actions, hidden=hidden, output_gain=0.01),
        in_keys=["observation"], out_keys=["logits"],
    )
    actor = ProbabilisticActor(
        logits,
        in_keys=["logits"],
        out_keys=["action"],
        distribution_class=OneHotCategorical,
        return_log_prob=True,
        spec=env.action_spec_unbatched,
    )
    critic = ValueOperator(MLP(n_states, 1, hidden=hidden, output_gain=1.0), in_keys=["observation"])
    return actor, critic


def actor_critic_loss(loss_cls: type, actor, critic, *, ent_coef: float, vf_coef: float, **kwargs):
    """TorchRL's ``loss_cls`` (``ClipPPOLoss``, ``A2CLoss``) with stable-baselines3's terms: an
    entropy bonus only with a positive ``ent_coef``, the critic's L2 loss weighted by
    ``vf_coef``; ``kwargs`` are the algorithm's own options.

    The loss works on the networks' own parameters, not functional copies: a third of the cost
    per step, and the actor the collector runs is the one being trained.
    """
    return loss_cls(
        actor,
        critic,
        entropy_bonus=ent_coef > 0,
        entropy_coeff=ent_coef,
        critic_coeff=vf_coef,
        loss_critic_type="l2",
        functional=False,
        **kwargs,
    )


def actor_table(actor, n_states: int) -> torch.Tensor:
    """``[S, A]`` action probabilities of a categorical actor (one writing ``"logits"``)."""
    return tabulate(actor, n_states, "logits").softmax(-1)


EnvFactory = Callable[[int], EnvBase]


def resolve_env_factory(env_id: str, backend: str, make_env: EnvFactory | None) -> EnvFactory:
    """``make_env`` if given, else ``num_envs -> make_env_for(env_id, backend=backend, ...)``."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    if make_env is not None:
        return make_env
    return lambda num_envs: make_env_for(env_id, backend=backend, num_envs=num_envs)


class EpochMinibatches:
    """Trainer hooks that cut each batch into shuffled minibatches, afresh every epoch.

    At the start of every epoch (after the trainer's advantage hook has written the advantages)
    the batch is flattened and its frames shuffled; each optimisation step then takes the next
    ``batch_size`` of them, so an epoch is one pass over the batch, as in stable-baselines3's
    PPO. (TorchRL's ``ReplayBufferTrainer`` with ``iterate=True`` raises ``StopIteration`` at the
    first draw after a full pass, which with one pass per epoch skips every other epoch.) It
    also counts the optimizer steps (``updates``).

    Args:
        batch_size (int): frames per minibatch; must divide the frames of a batch.
    """

    def __init__(self, batch_size: int) -> None:
        self.batch_size = batch_size
        self.updates = 0
        self._frames = None
        self._position = 0

    def start_epoch(self, batch):
        # one gather per epoch: the minibatches are then slices of the shuffled frames (views),
        # not a gather of every entry at every step
        frames = batch.reshape(-1)
        self._frames = frames[torch.randperm(frames.numel())]
        self._position = 0
        return batch

    def next_minibatch(self, batch):
        start, self._position = self._position, self._position + self.batch_size
        return self._frames[start:self._position]

    def count_update(self) -> None:
        self.updates += 1

    def register(self, trainer, name: str = "epoch_minibatches") -> None:
        trainer.register_op("pre_epoch", self.start_epoch)
        trainer.register_op("process_optim_batch", self.next_minibatch)
        trainer.register_op("post_optim", self.count_update)


class UpdateCounter:
    """A trainer hook counting optimizer steps (``updates``)."""

    def __init__(self) -> None:
        self.updates = 0

    def __call__(self) -> None:
        self.updates += 1

    def register(self, trainer, name: str = "update_counter") -> None:
        trainer.register_op("post_optim", self)


def epsilon_greedy_table(q_values: torch.Tensor, epsilon: float) -> torch.Tensor:
    """``[S, A]`` probabilities of acting epsilon-greedily on ``q_values``: ``1 - epsilon`` shared
    by the greedy actions of each row (ties split evenly), ``epsilon`` spread over all actions."""
    q = q_values.to(torch.float64)
    best = (q == q.max(-1, keepdim=True).values).to(torch.float64)
    greedy = best / best.sum(-1, keepdim=True)
    return (1 - epsilon) * greedy + epsilon / q.shape[-1]


def evaluation_for(
    env_id: str, policy_table: Callable[[], torch.Tensor], *, eval_interval_frames: int,
    frames_per_batch: int, stop_at_optimum: bool = False, stop_when_stable: int | None = None
) -> ExactEvaluation:
    """An :class:`~erpo_torchrl.trainers.ExactEvaluation` of ``env_id`` that evaluates the table
    ``policy_table()`` every ``eval_interval_frames`` frames (rounded to whole batches); with
    ``stop_at_optimum`` it stops the trainer once the greedy policy is within 1% of ``V*``
    (pretraining on level 0), with ``stop_when_stable`` once it has stayed there that many
    frames."""
    interval = max(1, round(eval_interval_frames / frames_per_batch))
    return ExactEvaluation(
        tabular_model(env_id), policy_table, interval=interval, stop_at_optimum=stop_at_optimum,
        stop_when_stable=stop_when_stable,
    )


def start_evaluation(evaluation: ExactEvaluation) -> torch.Tensor:
    """Evaluates the policy before any training (at frame 0: a policy that starts converged,
    e.g. a warm start, has ``frames_to_converge`` 0) and returns its table."""
    evaluation.evaluate(0)
    return evaluation.policy_getter().detach().float().clone()


def check_level_size(env_id: str, model: TabularModel) -> None:
    """A level must have the size of its family's base level (its base policy's shape)."""
    pi_star = base_policy(env_id)
    if pi_star.shape != (model.n_states, model.n_actions):
        raise ValueError(
            f"{env_id} has {model.n_states} states and {model.n_actions} actions, its base level "
            f"has {pi_star.shape[0]} and {pi_star.shape[1]}: a layout must have the size of its "
            "family's base level."
        )


def train_and_report(trainer, evaluation: ExactEvaluation, *, updates, **result_fields) -> dict:
    """Trains a TorchRL trainer, timed, between an exact evaluation at frame 0
    (:func:`start_evaluation`) and the final one, and returns :func:`make_result`.

    Args:
        trainer: the TorchRL trainer, its hooks registered.
        evaluation: the run's exact evaluation.
        updates: called after training for the number of updates made.
        **result_fields: the other keyword arguments of :func:`make_result`.
    """
    initial = start_evaluation(evaluation)
    clock = Stopwatch()
    trainer.train()
    return make_result(
        frames=trainer.collected_frames, wall_s=clock(), evaluation=evaluation,
        initial_policy=initial, updates=updates(), **result_fields,
    )


def make_result(
    *,
    env_id: str,
    algo: str,
    seed: int,
    frames: int,
    wall_s: float,
    evaluation: ExactEvaluation,
    updates: int,
    backend: str,
    hparams: dict,
    initial_policy: torch.Tensor,
    pretrain_frames: int | None = None,
    extra: dict | None = None,
) -> dict[str, Any]:
    """The result dict of a baseline run, with the fields of :func:`erpo_torchrl.run.adapt`:
    the :meth:`~erpo_torchrl.run_result.RunResult.to_dict` of its
    :class:`~erpo_torchrl.run_result.RunResult`.

    The policy is evaluated once more at the end (``final_return``: the training policy, e.g.
    the stochastic PPO actor or the epsilon-greedy Q policy; ``greedy_return``: its greedy
    policy); ``policy`` is the final ``[S, A]`` table and ``initial_policy`` the one training
    started from (see :func:`start_evaluation`); ``extra`` holds keys of one algorithm only.
    """
    level = get_level(env_id)
    returns = exact_returns(evaluation, frames=frames, base_policy=base_policy(env_id))
    policy = evaluation.policy_getter().detach().float()
    return RunResult(
        env=env_id,
        algo=algo,
        seed=seed,
        frames=int(frames),
        wall_s=round(wall_s, 3),
        table_sha256=table_sha256(policy),
        updates=int(updates),
        stopped_by=evaluation.stopped_by or "frame budget",
        gamma=level.gamma,
        max_steps=level.max_steps,
        backend=backend,
        config=copy.deepcopy(hparams),
        policy=policy,
        initial_policy=initial_policy,
        pretrain_frames=None if pretrain_frames is None else int(pretrain_frames),
        extra=dict(extra or {}),
        **returns,
    ).to_dict()


class Stopwatch:
    """Wall-clock seconds since construction."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.start
