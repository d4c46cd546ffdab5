"""PPO-DR, PPO with domain randomisation: ``--algo ppo-dr``.

PPO (``hparams/ppo.yaml``) trains on a mixture of the family's levels: every episode is played
on one level drawn uniformly at the episode's start, and the policy sees the state only, never
which level it is on. It is then evaluated exactly on every level of the family. The level asked
for (``env_id``) is the one the result's returns and ``frames_to_converge`` refer to; it is one
of the mixture's levels, so there is no phase before it: ``pretrain_frames`` is 0 and ``frames``
counts every frame of the mixture.

With the tabular backend the mixture is itself a finite MDP: its states are the pairs
(level, state), its start distribution picks a level uniformly, and a transform hides the
level from the observation (:func:`mixture_model`, :class:`HideLevel`). With the gym backend a
gymnasium env draws the level at every reset (:class:`LevelMixture`).
"""

from __future__ import annotations

import gymnasium as gym
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, OneHot
from torchrl.envs import GymWrapper, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Transform

from erpo_torchrl.baselines import register_baseline
from erpo_torchrl.baselines.common import actor_table, family_levels
from erpo_torchrl.baselines.ppo import train_ppo
from erpo_torchrl.envs import TabularEnv, tabular_model
from erpo_torchrl.builders import BACKENDS
from erpo_torchrl.tabular import TabularModel, evaluate_policy, greedy_policy, value_iteration

__all__ = ["HideLevel", "LevelMixture", "make_mixture_env", "mixture_model", "train_ppo_dr"]


def mixture_model(env_ids: list[str]) -> TabularModel:
    """The MDP of playing one of ``env_ids``' models, drawn uniformly per episode.

    State ``k * S + s`` is state ``s`` of level ``k``; transitions never leave a level.
    """
    models = [tabular_model(i) for i in env_ids]
    S, A = models[0].n_states, models[0].n_actions
    if any((m.n_states, m.n_actions) != (S, A) for m in models):
        raise ValueError(f"the levels {env_ids} do not all have {S} states and {A} actions.")
    L, K = len(models), max(m.n_successors for m in models)

    def padded(m, tensor):  # every level's successors padded to the most any level has
        return torch.nn.functional.pad(tensor, (0, K - m.n_successors))
    parts = [[padded(m, m.next_states) + k * S, padded(m, m.next_probs),
              padded(m, m.next_rewards), padded(m, m.next_terminated)]
             for k, m in enumerate(models)]
    next_states, probs, rewards, terminated = (torch.cat(column) for column in zip(*parts))
    start = torch.cat([m.start for m in models]) / L
    return TabularModel.from_successors(next_states, probs, rewards, terminated, start,
                                        models[0].gamma, models[0].max_steps)


class HideLevel(Transform):
    """Maps the one-hot observation of a mixture state ``k * S + s`` to the one-hot of ``s``.

    Args:
        n_states (int): ``S``, the states of one level.
    """

    def __init__(self, n_states: int) -> None:
        super().__init__(in_keys=["observation"], out_keys=["observation"])
        self.n_states = n_states

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        return observation.unflatten(-1, (-1, self.n_states)).sum(-2)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        old = observation_spec["observation"]
        observation_spec["observation"] = OneHot(
            self.n_states, shape=(*old.shape[:-1], self.n_states), dtype=old.dtype, device=old.device
        )
        return observation_spec


class LevelMixture(gym.Env):
    """A gymnasium env that plays one of ``env_ids`` per episode, drawn uniformly at each reset.

    Args:
        env_ids (list of str): registered levels with the same spaces.
    """

    def __init__(self, env_ids: list[str]) -> None:
        self.envs = [gym.make(i) for i in env_ids]
        self.observation_space = self.envs[0].observation_space
        self.action_space = self.envs[0].action_space
        self.current = self.envs[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.current = self.envs[int(self.np_random.integers(len(self.envs)))]
        return self.current.reset(seed=None if seed is None else int(self.np_random.integers(2**31)))

    def step(self, action):
        return self.current.step(action)


def make_mixture_env(env_ids: list[str], *, backend: str, num_envs: int):
    """A TorchRL env of ``num_envs`` copies of the mixture of ``env_ids`` on ``backend``, with the
    specs of one level (one-hot state, one-hot action)."""
    if backend == "tabular":
        env = TabularEnv(mixture_model(env_ids), num_envs=num_envs)
        return TransformedEnv(env, HideLevel(tabular_model(env_ids[0]).n_states))
    if backend == "gym":
        def make():
            return GymWrapper(LevelMixture(env_ids))

        return make() if num_envs == 1 else SerialEnv(num_envs, make)
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")


def train_ppo_dr(env_id: str, *, backend: str = "tabular", **options) -> dict:
    """PPO on the mixture of ``env_id``'s family levels, evaluated exactly on each of them.

    Args:
        env_id: the level the result's returns and ``frames_to_converge`` refer to.
        backend: the backend of the mixture env.
        **options: PPO's other options (:func:`~erpo_torchrl.baselines.ppo.train_ppo`).

    Returns:
        PPO's result dict (returns and ``frames_to_converge`` on ``env_id``) with ``algo``
        ``"ppo-dr"``, ``pretrain_frames`` 0, ``levels`` (the mixture's ids) and ``per_level``
        (for each level: ``return``, ``greedy_return``, ``optimal_return``).

    Examples:
        >>> from erpo_torchrl.baselines.ppo_dr import train_ppo_dr
        >>> result = train_ppo_dr("erpo/FrozenLake-L1-v0", hparams={"total_frames": 512, "n_steps": 64})
        >>> result["algo"], sorted(result["per_level"])[0]
        ('ppo-dr', 'erpo/FrozenLake-L0-v0')
    """
    levels = family_levels(env_id)
    if env_id not in levels:
        levels = [*levels, env_id]  # a user's layout joins its family's levels
    def make_env(num_envs: int):
        return make_mixture_env(levels, backend=backend, num_envs=num_envs)

    result, actor, _ = train_ppo(
        env_id, algo="ppo-dr", backend=backend, make_env=make_env, **options
    )
    per_level = {}
    for level in levels:
        model = tabular_model(level)
        table = actor_table(actor, model.n_states).double()
        per_level[level] = {
            "return": evaluate_policy(model, table),
            "greedy_return": evaluate_policy(model, greedy_policy(table)),
            "optimal_return": value_iteration(model).optimal_return,
        }
    result.update(pretrain_frames=0, levels=levels, per_level=per_level)
    return result


# the baselines of `erpo train --algo` this module trains (read by erpo_torchrl.baselines)
register_baseline(train_ppo_dr, name="ppo-dr", summary="PPO on a mixture of the family's levels",
                  hparams="ppo")
