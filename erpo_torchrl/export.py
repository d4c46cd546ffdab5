"""The adapted table as a deep policy again: a TorchRL actor fitted to it, saved without pickle,
or a stable-baselines3 PPO model (:func:`export_sb3`).

:func:`export_actor` distils a table into an MLP actor: a ``ProbabilisticActor`` over the
one-hot observation, the actor of this project's PPO and A2C, which TorchRL's PPO can go on
training. It is fitted by behaviour cloning to the table's greedy policy. The actor file holds
plain tensors, ints and strings only, written with ``torch.save``:
- ``"format"``: ``"erpo-torchrl-actor"``, and ``"version"``;
- ``"env"``, ``"n_states"``, ``"n_actions"`` and ``"hidden"``;
- ``"state_dict"``.

:func:`load_actor` rebuilds the actor from that file, read with ``weights_only=True``. Such a file
is also a ``--base-policy`` of ``erpo train``: the actor is then tabulated.
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchrl.data import Composite, OneHot

from erpo_torchrl.baselines.common import actor_table, make_actor_critic
from erpo_torchrl.baselines.ppo_bc import behaviour_clone
from erpo_torchrl.tabular import greedy_policy

__all__ = ["ACTOR_FORMAT", "export_actor", "export_sb3", "is_actor_file", "load_actor"]

ACTOR_FORMAT = "erpo-torchrl-actor"
_VERSION = 1


def export_actor(
    table: torch.Tensor,
    path: str | Path,
    *,
    env_id: str,
    hidden: tuple[int, ...] = (64, 64),
    steps: int = 2_000,
    learning_rate: float = 1e-2,
    seed: int = 0,
) -> tuple[torch.nn.Module, float]:
    """Fits an MLP actor to the greedy policy of ``table`` on ``env_id``'s states and writes it
    to ``path``; returns the actor and the final cross-entropy of the fit.

    Examples:
        >>> import tempfile, torch
        >>> from erpo_torchrl.export import export_actor, load_actor
        >>> table = torch.zeros(100, 4); table[:, 1] = 1.0  # always down
        >>> path = tempfile.mkdtemp() + "/actor.pt"
        >>> actor, loss = export_actor(table, path, env_id="erpo/FrozenLake-L1-v0", steps=300)
        >>> from erpo_torchrl.modules import policy_table
        >>> bool(policy_table(load_actor(path), n_states=100, n_actions=4).argmax(-1).eq(1).all())
        True
    """
    torch.manual_seed(seed)
    target = greedy_policy(table.double()).float()
    actor = _actor(*target.shape, hidden=list(hidden))
    loss = behaviour_clone(actor, target, steps=steps, learning_rate=learning_rate)
    n_states, n_actions = target.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"format": ACTOR_FORMAT, "version": _VERSION, "env": env_id, "n_states": n_states,
         "n_actions": n_actions, "hidden": list(hidden),
         "state_dict": {k: v.detach().clone() for k, v in actor.state_dict().items()}},
        path,
    )
    return actor, loss


def export_sb3(
    table: torch.Tensor,
    path: str | Path,
    *,
    env_id: str,
    steps: int = 2_000,
    learning_rate: float = 1e-2,
    seed: int = 0,
):
    """Fits a stable-baselines3 PPO's ``MlpPolicy`` to the greedy policy of ``table`` on
    ``env_id`` (a registered gymnasium id) and saves the model to ``path`` (a ``.zip`` that
    stable-baselines3's ``PPO.load`` reads, and that ``--base-policy`` reads without pickle);
    returns the model and the final cross-entropy of the fit."""
    import gymnasium as gym
    import numpy as np
    from stable_baselines3 import PPO

    torch.manual_seed(seed)
    model = PPO("MlpPolicy", gym.make(env_id), seed=seed, device="cpu")
    target = greedy_policy(table.double()).float()
    policy = model.policy
    obs, _ = policy.obs_to_tensor(np.arange(target.shape[0]))
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    for _ in range(steps):
        # the categorical's logits are its normalised log-probabilities
        log_probs = policy.get_distribution(obs).distribution.logits
        loss = -(target * log_probs).sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return model, float(loss.detach())


def is_actor_file(path: str | Path) -> bool:
    """Whether ``path`` is an actor file of :func:`export_actor` (read without pickle)."""
    return _actor_content(path) is not None


def load_actor(path: str | Path) -> torch.nn.Module:
    """The actor of an actor file (:func:`export_actor`), rebuilt and its weights loaded.

    Raises:
        ValueError: a file that is not an actor file of this format and version, named.
    """
    content = _actor_content(path)
    if content is None:
        raise ValueError(f"{path} is not an actor file of format {ACTOR_FORMAT!r}.")
    return _loaded(content)


def table_of_actor(path: str | Path) -> torch.Tensor | None:
    """The ``[n_states, n_actions]`` table of an actor file's actor; ``None`` for a file that
    is not an actor file (one read of the file either way)."""
    content = _actor_content(path)
    return None if content is None else actor_table(_loaded(content), content["n_states"])


def _actor_content(path: str | Path) -> dict | None:
    """The content of an actor file, ``None`` for any other file (nothing of it run).

    Raises:
        ValueError: an actor file of another version.
    """
    try:
        content = torch.load(path, weights_only=True, map_location="cpu")
    except Exception:  # not a torch file, or one that needs pickle: not ours
        return None
    if not isinstance(content, dict) or content.get("format") != ACTOR_FORMAT:
        return None
    if content.get("version") != _VERSION:
        raise ValueError(f"{path} is an actor file of version {content.get('version')!r}; this "
                         f"version of erpo-torchrl reads version {_VERSION}.")
    return content


def _loaded(content: dict) -> torch.nn.Module:
    """The actor of an actor file's content, its weights loaded."""
    actor = _actor(content["n_states"], content["n_actions"], hidden=content["hidden"])
    actor.load_state_dict(content["state_dict"])
    return actor


class _Specs:
    """What :func:`make_actor_critic` reads of an env: its one-hot observation and action specs."""

    def __init__(self, n_states: int, n_actions: int) -> None:
        self.observation_spec_unbatched = Composite(observation=OneHot(n_states, dtype=torch.int64))
        self.action_spec_unbatched = OneHot(n_actions)


def _actor(n_states: int, n_actions: int, *, hidden: list[int]) -> torch.nn.Module:
    """The MLP actor of this project's PPO over ``n_states`` one-hot states."""
    return make_actor_critic(_Specs(n_states, n_actions), hidden=hidden)[0]
