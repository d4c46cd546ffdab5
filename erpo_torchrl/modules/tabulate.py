"""A deep policy as a table: its action probabilities evaluated at every state, in one batch.

The paper assumes "a procedure that yields pi_star"; in practice the policy that was optimal
before the change is often a deep one (a TorchRL actor, a stable-baselines3 model) trained on the
old env. :func:`policy_table` turns it into the ``[n_states, n_actions]`` table ERPO adapts
(``TabularPolicy(pi_star=...)``, ``adapt(pi_star=...)``, or saved with
:func:`~erpo_torchrl.tabular.save_table` for ``erpo train --base-policy``).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

__all__ = ["policy_table"]


def policy_table(
    policy: Any, *, n_states: int, n_actions: int, one_hot: bool = True,
    in_key: str = "observation",
) -> torch.Tensor:
    """The ``[n_states, n_actions]`` action probabilities of ``policy`` at every state.

    Args:
        policy: one of
            - a TorchRL module reading ``in_key`` and writing ``"logits"`` or ``"probs"`` (a
              categorical actor's probabilities), or ``"action_value"`` (a Q-value actor: its
              greedy action, one-hot);
            - a stable-baselines3 model: its policy's probabilities (DQN: the greedy action of
              its Q-network, one-hot);
            - a callable from ``[n_states]`` state indices to ``[n_states, n_actions]``
              probabilities.
        n_states, n_actions: the env's sizes.
        one_hot: a TorchRL module reads one-hot ``int64`` observations (as ``GymEnv`` gives
            for ``Discrete`` spaces); ``False``: state indices.
        in_key: the observation key of a TorchRL module.

    Raises:
        ValueError: a policy of another kind, or probabilities of the wrong shape or not
            distributions, naming what was found and what was expected.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from erpo_torchrl.modules.tabulate import policy_table
        >>> q_values = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 1.0]])  # a Q-table as a net
        >>> q_net = TensorDictModule(lambda obs: obs.float() @ q_values, ["observation"],
        ...                          ["action_value"])
        >>> policy_table(q_net, n_states=3, n_actions=2)
        tensor([[1., 0.],
                [0., 1.],
                [1., 0.]])
    """
    states = torch.arange(n_states)
    with torch.no_grad():
        if isinstance(policy, TensorDictModuleBase):
            observation = torch.eye(n_states, dtype=torch.int64) if one_hot else states
            out = policy(TensorDict({in_key: observation}, batch_size=[n_states]))
            if "action_value" in out.keys():
                table = _greedy(out.get("action_value"), n_actions)
            elif "logits" in out.keys():
                table = out.get("logits").softmax(-1)
            elif "probs" in out.keys():
                table = out.get("probs")
            else:
                raise ValueError(
                    "a TorchRL policy must write 'logits', 'probs' or 'action_value'; this one "
                    f"writes {sorted(map(str, out.keys()))}."
                )
        elif hasattr(policy, "policy") and hasattr(policy, "predict"):  # stable-baselines3
            if hasattr(policy, "q_net"):
                obs = policy.q_net.obs_to_tensor(states.numpy())[0]
                table = _greedy(policy.q_net(obs), n_actions)
            else:
                obs, _ = policy.policy.obs_to_tensor(states.numpy())
                table = policy.policy.get_distribution(obs).distribution.probs
        elif callable(policy):
            table = torch.as_tensor(policy(states))
        else:
            raise ValueError(
                "policy must be a TorchRL module, a stable-baselines3 model or a callable of the "
                f"states, got {type(policy).__name__}."
            )
    table = table.detach().float().reshape(-1, table.shape[-1])
    if tuple(table.shape) != (n_states, n_actions):
        raise ValueError(f"the policy's probabilities have shape {list(table.shape)}, expected "
                         f"[{n_states}, {n_actions}] (the env's states and actions).")
    if (table < 0).any() or not torch.allclose(table.sum(-1), torch.ones(n_states), atol=1e-4):
        raise ValueError("the policy's rows are not probability distributions.")
    return table


def _greedy(action_values: torch.Tensor, n_actions: int) -> torch.Tensor:
    """One-hot rows of the highest action value of every state."""
    return torch.nn.functional.one_hot(action_values.argmax(-1), n_actions).float()
