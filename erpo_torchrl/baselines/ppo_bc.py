"""PPO-BC, a fair warm start for PPO: ``--algo ppo-bc``.

PPO's actor is first fitted, by behaviour cloning, to the family's base policy ``pi_star`` (the
same base policy ERPO adapts, from value iteration on level 0): cross-entropy between the actor
and ``(1 - bc_smoothing) * pi_star + bc_smoothing / n_actions`` at every state of the tabular
model, for ``bc_steps`` Adam steps. The smoothing keeps every action possible, as ERPO's mixture
``w * pi_star + (1 - w) * pi_new`` does, so that PPO can still explore. The critic starts fresh.
Then PPO trains on the new level with ``hparams/ppo.yaml``. Cloning uses the model, not the
environment: ``pretrain_frames`` is 0.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.common import (
    actor_table,
    load_hparams,
    make_actor_critic,
    positive_float,
    positive_int,
    resolve_env_factory,
    unit_float,
)
from erpo_torchrl.baselines.ppo import train_ppo
from erpo_torchrl.envs import base_policy, get_level, tabular_model
from erpo_torchrl.tabular import evaluate_policy

__all__ = ["behaviour_clone", "train_ppo_bc"]


def behaviour_clone(actor, target: torch.Tensor, *, steps: int, learning_rate: float) -> float:
    """Fits a categorical actor's probabilities to ``target`` [S, A] at every state.

    Minimises the cross-entropy ``-sum_a target(s, a) log pi(a | s)``, averaged over the states,
    with Adam. Returns the final cross-entropy.
    """
    n_states = target.shape[0]
    observation = torch.eye(n_states, dtype=torch.int64)
    logits_module = actor.module[0]  # the TensorDictModule writing "logits"
    optimizer = torch.optim.Adam(logits_module.parameters(), lr=learning_rate)
    for _ in range(steps):
        td = logits_module(TensorDict({"observation": observation}, batch_size=[n_states]))
        loss = -(target * td.get("logits").log_softmax(-1)).sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return float(loss.detach())


def train_ppo_bc(
    env_id: str, *, seed: int = 0, hparams: dict | None = None, backend: str = "tabular", **options
) -> dict:
    """Clones the base policy into PPO's actor, then trains PPO on ``env_id``.

    Args:
        env_id: the new level.
        seed: seeds the cloned actor, then PPO.
        hparams: overrides of ``hparams/ppo.yaml`` and its ``ppo-bc`` variant (its keys only).
        backend: the backend of the env PPO trains on.
        **options: PPO's other options (:func:`~erpo_torchrl.baselines.ppo.train_ppo`).

    Returns:
        PPO's result dict with ``algo`` ``"ppo-bc"``, ``pretrain_frames`` 0 and
        ``bc_return`` (the exact return of the cloned actor on ``env_id`` before training).

    Examples:
        >>> from erpo_torchrl.baselines.ppo_bc import train_ppo_bc
        >>> result = train_ppo_bc("erpo/FrozenLake-L1-v0",
        ...                       hparams={"total_frames": 512, "n_steps": 64, "bc_steps": 50})
        >>> result["algo"], result["pretrain_frames"]
        ('ppo-bc', 0)
    """
    spec = get_level(env_id)
    hp = load_hparams("ppo", spec.family, variant="ppo-bc", overrides=hparams)
    steps = positive_int(hp, "bc_steps")
    learning_rate = positive_float(hp, "bc_learning_rate")
    smoothing = unit_float(hp, "bc_smoothing")
    env = resolve_env_factory(env_id, backend, None)(1)
    torch.manual_seed(seed)
    actor, critic = make_actor_critic(env, hidden=hp["hidden"])
    pi_star = base_policy(env_id)
    target = (1 - smoothing) * pi_star + smoothing / pi_star.shape[1]
    behaviour_clone(actor, target, steps=steps, learning_rate=learning_rate)
    bc_return = evaluate_policy(tabular_model(env_id), actor_table(actor, pi_star.shape[0]))
    result = train_ppo(
        env_id, seed=seed, hparams=hparams, backend=backend, actor=actor, critic=critic,
        algo="ppo-bc", variant="ppo-bc", **options,
    )[0]
    result["pretrain_frames"] = 0
    result["bc_return"] = bc_return
    return result


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_ppo_bc, name="ppo-bc",
                  summary="PPO whose actor starts as the cloned base policy", hparams="ppo")
