"""stable-baselines3 references: ``--algo sb3-ppo``, ``sb3-a2c``, ``sb3-dqn``.

stable-baselines3's PPO, A2C and DQN with the paper's appendix hyperparameters (the files
``hparams/ppo.yaml``, ``a2c.yaml`` and ``dqn.yaml`` that the TorchRL baselines read, whose names
are stable-baselines3's), on ``num_envs`` copies of the same gymnasium env id in a
``DummyVecEnv``. A callback tabulates the policy every ``eval_interval_frames`` frames (the
action probabilities of PPO and A2C at every state; the epsilon-greedy policy of DQN's Q-values
at the current exploration rate) and evaluates it exactly with the same
:class:`~erpo_torchrl.trainers.ExactEvaluation` as every other algorithm, and writes the
returns to the TorchRL logger.
"""

from __future__ import annotations

import torch
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger as SB3Logger
from stable_baselines3.common.env_util import make_vec_env
from torchrl.record.loggers import Logger

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.common import (
    Stopwatch,
    start_evaluation,
    check_level_size,
    epsilon_greedy_table,
    evaluation_for,
    load_hparams,
    make_result,
    positive_int,
)
from erpo_torchrl.envs import get_level, tabular_model

__all__ = ["SB3_ALGOS", "train_sb3"]

SB3_ALGOS = {"sb3-ppo": "ppo", "sb3-a2c": "a2c", "sb3-dqn": "dqn"}

# the keys of each file that stable-baselines3's constructor takes as they are
_SB3_KEYS = {
    "ppo": ("n_steps", "learning_rate", "batch_size", "n_epochs", "gamma", "gae_lambda",
            "clip_range", "normalize_advantage", "ent_coef", "vf_coef", "max_grad_norm"),
    "a2c": ("n_steps", "learning_rate", "rms_prop_eps", "gamma", "gae_lambda", "ent_coef",
            "vf_coef", "max_grad_norm", "normalize_advantage"),
    "dqn": ("learning_rate", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
            "gradient_steps", "target_update_interval", "exploration_fraction",
            "exploration_initial_eps", "exploration_final_eps", "max_grad_norm"),
}


def _policy_table(model, n_states: int) -> torch.Tensor:
    """``[S, A]`` acting probabilities of a stable-baselines3 model at every state."""
    observation = torch.arange(n_states)
    with torch.no_grad():
        if isinstance(model, DQN):
            q = model.q_net(model.q_net.obs_to_tensor(observation.numpy())[0])
            return epsilon_greedy_table(q, float(model.exploration_rate))
        obs, _ = model.policy.obs_to_tensor(observation.numpy())
        return model.policy.get_distribution(obs).distribution.probs.double()


class _ExactEvaluationCallback(BaseCallback):
    """Evaluates the model exactly once ``every`` frames (``num_timesteps``, all copies) have
    been collected since the last evaluation.

    It runs at the start of each rollout, after the model has learnt from every frame collected
    so far, so that the policy evaluated at ``F`` frames has been trained on ``F`` frames, as in
    the TorchRL trainers' hook (which runs after the batch's update).
    """

    def __init__(self, evaluation, n_states: int, every: int, logger: Logger | None) -> None:
        super().__init__()
        self.evaluation, self.n_states, self.every, self.torchrl_logger = (
            evaluation, n_states, every, logger)
        self.next_at = every
        self.table = None

    def _on_rollout_start(self) -> None:
        if self.num_timesteps >= self.next_at:
            self.next_at = self.num_timesteps + self.every
            self.table = _policy_table(self.model, self.n_states)
            record = self.evaluation.evaluate(self.num_timesteps)
            if self.torchrl_logger is not None:
                for key in ("return", "greedy_return"):
                    self.torchrl_logger.log_scalar(f"eval/{key}", record[key], step=self.num_timesteps)

    def _on_step(self) -> bool:
        return True


def train_sb3(
    env_id: str,
    algo: str,
    *,
    seed: int = 0,
    hparams: dict | None = None,
    logger: Logger | None = None,
    progress_bar: bool = False,
) -> dict:
    """Trains stable-baselines3's ``algo`` on ``env_id``, evaluated exactly during training.

    Args:
        env_id: a registered level.
        algo: ``"sb3-ppo"``, ``"sb3-a2c"`` or ``"sb3-dqn"``.
        seed: seeds the model and the envs.
        hparams: overrides of the algorithm's file (its keys only).
        logger: a TorchRL logger for the exact returns, or ``None``.
        progress_bar: stable-baselines3's progress bar (needs ``rich``).

    Returns:
        The dict of :func:`~erpo_torchrl.baselines.common.make_result` (``backend``
        ``"sb3"``).

    Examples:
        >>> from erpo_torchrl.baselines.sb3 import train_sb3
        >>> result = train_sb3("erpo/FrozenLake-L1-v0", "sb3-a2c", hparams={"total_frames": 2000})
        >>> result["frames"], result["algo"]
        (2000, 'sb3-a2c')
    """
    if algo not in SB3_ALGOS:
        raise ValueError(f"algo must be one of {sorted(SB3_ALGOS)}, got {algo!r}.")
    base = SB3_ALGOS[algo]
    spec = get_level(env_id)
    hp = load_hparams(base, spec.family, overrides=hparams)
    num_envs, budget = positive_int(hp, "num_envs"), positive_int(hp, "total_frames")
    eval_interval = positive_int(hp, "eval_interval_frames")
    model = tabular_model(env_id)
    check_level_size(env_id, model)
    kwargs = {k: hp[k] for k in _SB3_KEYS[base]}
    hidden = list(hp["hidden"])
    if base == "dqn":
        kwargs.update(buffer_size=min(positive_int(hp, "buffer_size"), budget),
                      policy_kwargs=dict(net_arch=hidden))
    else:
        kwargs.update(policy_kwargs=dict(net_arch=dict(pi=hidden, vf=hidden)))
    if base == "a2c":
        kwargs.update(use_rms_prop=True)
    torch.manual_seed(seed)
    # make_vec_env asks for rgb_array rendering by default, which the grid families do not offer
    envs = make_vec_env(env_id, n_envs=num_envs, seed=seed, env_kwargs={"render_mode": None})
    cls = {"ppo": PPO, "a2c": A2C, "dqn": DQN}[base]
    agent = cls("MlpPolicy", envs, seed=seed, device="cpu", verbose=0, **kwargs)
    # a logger with no outputs: SB3's default makes a folder in the temporary directory per run
    agent.set_logger(SB3Logger(folder=None, output_formats=[]))
    callback = None
    evaluation = evaluation_for(env_id, lambda: callback.table, eval_interval_frames=eval_interval,
                                frames_per_batch=1)
    callback = _ExactEvaluationCallback(evaluation, model.n_states, eval_interval, logger)
    callback.table = _policy_table(agent, model.n_states)
    initial = start_evaluation(evaluation)
    clock = Stopwatch()
    agent.learn(total_timesteps=budget, callback=callback, progress_bar=progress_bar)
    wall_s = clock()
    callback.table = _policy_table(agent, model.n_states)
    updates = int(getattr(agent, "_n_updates", 0))
    return make_result(
        env_id=env_id, algo=algo, seed=seed, frames=agent.num_timesteps, wall_s=wall_s,
        evaluation=evaluation, initial_policy=initial, updates=updates, backend="sb3", hparams=hp,
    )


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_sb3, name="sb3-ppo", summary="stable-baselines3's PPO", hparams="ppo",
                  backend=False, keywords={"algo": "sb3-ppo"})
register_baseline(train_sb3, name="sb3-a2c", summary="stable-baselines3's A2C", hparams="a2c",
                  backend=False, keywords={"algo": "sb3-a2c"})
register_baseline(train_sb3, name="sb3-dqn", summary="stable-baselines3's DQN", hparams="dqn",
                  backend=False, keywords={"algo": "sb3-dqn"})
