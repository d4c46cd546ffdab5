"""DQN with TorchRL's ``DQNLoss`` and ``DQNTrainer``: ``--algo dqn``.

A ReLU MLP Q-network over the one-hot observation, epsilon-greedy exploration annealed linearly
over ``exploration_fraction`` of the budget (TorchRL's ``EGreedyModule``), a uniform replay
buffer, the Huber TD loss against a hard-updated target network, and uniformly random actions
for the first ``learning_starts`` frames before any update, as in stable-baselines3's DQN, whose
hyperparameters (the paper's appendix A.1) are in ``hparams/dqn.yaml``. The ratio of gradient
steps to frames is stable-baselines3's: ``gradient_steps`` per ``num_envs * train_freq`` frames.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.trainers.algorithms import DQNTrainer

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.common import (
    MLP,
    UpdateCounter,
    env_sizes,
    epsilon_greedy_table,
    positive_float,
    positive_int,
    tabulate,
    unit_float,
)
from erpo_torchrl.baselines.skeleton import BaselineSetup
from erpo_torchrl.builders import make_collector

__all__ = ["make_q_network", "train_dqn"]


def make_q_network(env, *, hidden: list[int]) -> QValueActor:
    """A ``QValueActor`` over a ReLU MLP (PyTorch's default initialisation, as
    stable-baselines3's ``QNetwork``): writes ``"action_value"`` and the greedy one-hot
    ``"action"``."""
    n_states, n_actions = env_sizes(env)
    net = MLP(n_states, n_actions, hidden=hidden, activation="relu", init="default")
    return QValueActor(net, in_keys=["observation"], spec=env.action_spec_unbatched,
                       action_space="one-hot")


def _compact_observations(batch):
    """One-hot observations as ``uint8`` before they enter the replay buffer (an eighth of
    the memory of ``int64``; the network casts them to float anyway)."""
    for key in ("observation", ("next", "observation")):
        batch.set(key, batch.get(key).to(torch.uint8))
    return batch


def train_dqn(
    env_id: str, *, q_network: QValueActor | None = None, algo: str = "dqn", **options
) -> tuple[dict, QValueActor]:
    """Trains DQN on ``env_id`` and evaluates it exactly every ``eval_interval_frames`` frames.

    The arguments are those of :func:`~erpo_torchrl.baselines.ppo.train_ppo`, with
    ``hparams/dqn.yaml``; ``q_network`` is the network to start from (DQN-B). The table
    evaluated is the epsilon-greedy policy of the Q-values at the current epsilon
    (``final_return``) and its greedy policy (``greedy_return``).

    Returns:
        ``(result, q_network)``.

    Examples:
        >>> from erpo_torchrl.baselines.dqn import train_dqn
        >>> result, q_network = train_dqn("erpo/FrozenLake-L1-v0", hparams={"total_frames": 2048})
        >>> # 8 updates per batch of 256 frames, from the batch that completes 1000 random frames on
        >>> result["frames"], result["updates"]
        (2048, 40)
    """
    run = BaselineSetup(env_id=env_id, algo=algo, **options)
    hp = run.load_hparams("dqn")
    names = ("num_envs", "buffer_size", "batch_size", "train_freq", "gradient_steps",
             "target_update_interval", "total_frames", "eval_interval_frames", "frames_per_batch")
    num_envs, buffer_size, batch_size, train_freq, gradient_steps, target_interval, budget, \
        eval_interval, frames_per_batch = (positive_int(hp, k) for k in names)
    learning_starts = hp["learning_starts"]
    if isinstance(learning_starts, bool) or not isinstance(learning_starts, int) or learning_starts < 0:
        raise ValueError(f"learning_starts must be a non-negative integer, got {learning_starts!r}.")
    learning_rate = positive_float(hp, "learning_rate")
    max_grad_norm = positive_float(hp, "max_grad_norm")
    gamma, fraction, eps0, eps1 = (unit_float(hp, k) for k in (
        "gamma", "exploration_fraction", "exploration_initial_eps", "exploration_final_eps"))
    if hp["tau"] != 1.0:
        raise ValueError(f"tau must be 1.0 (hard target updates), got {hp['tau']!r}.")
    frames_per_update = num_envs * train_freq
    if frames_per_batch % frames_per_update:
        raise ValueError(
            f"frames_per_batch must be a multiple of num_envs * train_freq = {frames_per_update}, "
            f"got {frames_per_batch}."
        )

    env, model = run.build_env(num_envs)
    if q_network is None:
        q_network = make_q_network(env, hidden=hp["hidden"])
    greedy = EGreedyModule(
        env.action_spec_unbatched, eps_init=eps0, eps_end=eps1,
        annealing_num_steps=max(1, int(fraction * budget)),
    )
    policy = TensorDictSequential(q_network, greedy)
    loss = DQNLoss(q_network, loss_function="smooth_l1", delay_value=True, action_space="one-hot")
    loss.make_value_estimator(gamma=gamma)
    # stable-baselines3 counts the target interval in frames; here it is in gradient steps
    target_steps = max(1, round(target_interval / frames_per_update * gradient_steps))
    target_updater = HardUpdate(loss, value_network_update_interval=target_steps)
    optimizer = torch.optim.Adam(loss.parameters(), lr=learning_rate, fused=True)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(min(buffer_size, budget)), batch_size=batch_size
    )
    # uniformly random actions for the first learning_starts frames (the trainer makes no
    # update before them either)
    collector = make_collector(env, policy, frames_per_batch, init_random_frames=learning_starts)

    def table() -> torch.Tensor:  # the epsilon-greedy policy at the current epsilon
        q_values = tabulate(q_network, model.n_states, "action_value")
        return epsilon_greedy_table(q_values, float(greedy.eps))

    evaluation = run.evaluation(
        table, eval_interval_frames=eval_interval, frames_per_batch=frames_per_batch
    )
    result = run.train(
        DQNTrainer, hparams=hp, evaluation=evaluation, update_counter=UpdateCounter(),
        batch_process=_compact_observations,
        collector=collector, total_frames=budget, loss_module=loss, optimizer=optimizer,
        optim_steps_per_batch=frames_per_batch // frames_per_update * gradient_steps,
        clip_norm=max_grad_norm, replay_buffer=buffer, target_net_updater=target_updater,
        greedy_module=greedy, log_rewards=False,
    )
    return result, q_network


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_dqn, name="dqn", summary="TorchRL's DQNLoss and DQNTrainer", hparams="dqn")
