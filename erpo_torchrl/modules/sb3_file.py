"""A stable-baselines3 model file (``.zip``) as a table, read without unpickling anything.

stable-baselines3 stores some entries of its ``data`` file pickled (the policy class, the spaces,
the schedules); its own ``load`` unpickles them, which runs whatever code the file holds.
:func:`sb3_table` reads only the plain JSON of ``data`` and the weights (``policy.pth``, with
``weights_only=True``), rebuilds the policy from its class's module name, the env's spaces and the
plain JSON of its ``policy_kwargs``, and evaluates it at every state. A model with a custom
network cannot be rebuilt so: tabulate it in Python instead
(:func:`~erpo_torchrl.modules.policy_table`).
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import torch

__all__ = ["is_sb3_file", "sb3_table"]


def is_sb3_file(path: str | Path) -> bool:
    """Whether ``path`` is a zip holding stable-baselines3's ``data`` and ``policy.pth``."""
    try:
        with zipfile.ZipFile(path) as archive:
            return {"data", "policy.pth"} <= set(archive.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def sb3_table(path: str | Path, *, n_states: int, n_actions: int) -> torch.Tensor:
    """The ``[n_states, n_actions]`` table of a stable-baselines3 model file: its policy's
    probabilities (PPO, A2C), or the greedy action of its Q-network (DQN), one-hot.

    Raises:
        ValueError: a file that is not such a model, of another policy than stable-baselines3's
            own, with pickled ``policy_kwargs``, or of other spaces than the env's; the message
            names the file and what was found.
    """
    import gymnasium as gym

    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
            weights = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True,
                                 map_location="cpu")
    except Exception as err:  # not a model file: named, nothing of it run
        raise ValueError(f"{path} is not a stable-baselines3 model file ({type(err).__name__}: "
                         f"{err}).") from None
    module = (data.get("policy_class") or {}).get("__module__", "")
    for name, expected in (("observation_space", n_states), ("action_space", n_actions)):
        space = data.get(name) or {}
        if not _space_type(space).endswith(".Discrete"):
            raise ValueError(f"{path}: the model's {name} is {_space_text(space)}; a table is "
                             "read from a model over Discrete observation and action spaces "
                             f"(the env's: Discrete({n_states}) and Discrete({n_actions})).")
        if str(space.get("n")) != str(expected):  # the JSON holds it as text
            raise ValueError(f"{path}: the model's {name} is {_space_text(space)}, the env's "
                             f"Discrete({expected}).")
    kwargs = _plain_policy_kwargs(data.get("policy_kwargs") or {}, path)
    spaces = (gym.spaces.Discrete(n_states), gym.spaces.Discrete(n_actions))
    states = torch.arange(n_states)
    if module == "stable_baselines3.dqn.policies":
        from stable_baselines3.dqn.policies import DQNPolicy

        policy = _rebuilt(DQNPolicy, spaces, kwargs, weights, path)
        with torch.no_grad():
            q = policy.q_net(policy.q_net.obs_to_tensor(states.numpy())[0])
        return torch.nn.functional.one_hot(q.argmax(-1), n_actions).float()
    if module == "stable_baselines3.common.policies":
        from stable_baselines3.common.policies import ActorCriticPolicy

        policy = _rebuilt(ActorCriticPolicy, spaces, kwargs, weights, path)
        with torch.no_grad():
            obs, _ = policy.obs_to_tensor(states.numpy())
            return policy.get_distribution(obs).distribution.probs.float()
    raise ValueError(f"{path}: a policy of module {module!r}; stable-baselines3's own MlpPolicy "
                     "of PPO, A2C or DQN is read (others: tabulate it in Python).")


def _space_type(space: dict) -> str:
    """The class of a space in a model's ``data`` (its ``:type:`` entry, a class's text), e.g.
    ``"gymnasium.spaces.box.Box"``; ``""`` where there is none."""
    text = str(space.get(":type:", ""))
    return text[len("<class '"):-len("'>")] if text.startswith("<class '") else text


def _space_text(space: dict) -> str:
    """A space of a model's ``data`` as gymnasium writes it, from the plain JSON beside its
    pickle: ``Discrete(16)``, ``Box(shape (4,), float32)``, or the class's name."""
    kind = _space_type(space).rsplit(".", 1)[-1] or "an unnamed space"
    if kind == "Discrete":
        return f"Discrete({space.get('n')})"
    shape = space.get("_shape")
    details = [f"shape {tuple(shape)}"] if isinstance(shape, list) else []
    details += [str(space["dtype"])] if space.get("dtype") else []
    return f"{kind}({', '.join(details)})" if details else kind


# activations stable-baselines3's networks take, by the name in the class's text
_ACTIVATIONS = ("Tanh", "ReLU", "LeakyReLU", "ELU", "GELU", "SiLU", "Sigmoid")


def _plain_policy_kwargs(kwargs: dict, path) -> dict:
    """The ``policy_kwargs`` a policy is rebuilt with, from the plain JSON stable-baselines3
    writes beside their pickle: the optimizer's entries dropped (not needed to act), an
    activation read by name; anything else a class (a custom network) is refused."""
    plain = {}
    for key, value in kwargs.items():
        if key in (":type:", ":serialized:", "optimizer_class", "optimizer_kwargs"):
            continue
        if isinstance(value, str) and value.startswith("<class "):
            name = value.rsplit(".", 1)[-1].rstrip("'>")
            if key != "activation_fn" or name not in _ACTIVATIONS:
                raise ValueError(f"{path}: its policy_kwargs hold {key} = {value} (a custom "
                                 "network): load the model in Python and tabulate it with "
                                 "erpo_torchrl.modules.policy_table.")
            value = getattr(torch.nn, name)
        plain[key] = value
    return plain


def _rebuilt(cls, spaces, kwargs, weights, path):
    """A policy of class ``cls`` on ``spaces`` with its weights loaded."""
    policy = cls(*spaces, lr_schedule=lambda _: 0.0, **kwargs)
    try:
        policy.load_state_dict(weights)
    except RuntimeError as err:
        raise ValueError(f"{path}: its weights do not fit a default {cls.__name__} "
                         f"({str(err).splitlines()[0]}).") from None
    return policy.eval()
