"""A saved TorchRL policy as a base policy: an MLP's state dict and the spec it needs, read
without pickle and tabulated over the env's one-hot states.

A TorchRL policy file is a ``torch.save``'d dict of plain tensors and strings:

- ``"state_dict"``: the policy's ``state_dict()``, an MLP (``torchrl.modules.MLP`` or any chain
  of ``torch.nn.Linear`` layers) under whatever prefix the actor gives it: a
  ``ProbabilisticActor`` of a categorical, or a ``QValueActor``;
- ``"kind"``: ``"categorical"`` (the MLP writes logits: the table is their softmax) or
  ``"q-value"`` (it writes action values: the table is the greedy action, one-hot);
- ``"activation"`` (optional): the class name of the activation between the layers, one of
  :data:`ACTIVATIONS`; default ``"Tanh"``, TorchRL's ``MLP``'s.

The MLP reads the one-hot observation (``GymEnv``'s for a ``Discrete`` space): its first layer
has ``n_states`` inputs and its last ``n_actions`` outputs. :func:`save_torchrl_policy` writes
such a file from the actor itself, reading its kind and activation off the module.
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["ACTIVATIONS", "KINDS", "is_torchrl_policy_file", "save_torchrl_policy",
           "torchrl_policy_table"]

KINDS = ("categorical", "q-value")
ACTIVATIONS = ("Tanh", "ReLU", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid", "Softplus", "Mish")


def save_torchrl_policy(actor: torch.nn.Module, path: str | Path, *, kind: str | None = None
                        ) -> Path:
    """Writes a TorchRL policy file of ``actor`` (see the module) to ``path``.

    Args:
        actor: a ``ProbabilisticActor`` writing ``"logits"`` or a ``QValueActor`` (or any module
            whose layers are ``Linear`` layers and one kind of activation).
        path: the file to write.
        kind: ``"categorical"`` or ``"q-value"``; ``None`` reads it off the actor's out keys
            (``"action_value"``: a Q-value actor, ``"logits"``: a categorical one).

    Raises:
        ValueError: a module with layers other than ``Linear`` and one activation of
            :data:`ACTIVATIONS`, or whose kind cannot be told, naming what was found.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP, QValueActor
        >>> from erpo_torchrl.modules.torchrl_file import save_torchrl_policy, torchrl_policy_table
        >>> actor = QValueActor(MLP(in_features=5, out_features=2, num_cells=[8]),
        ...                     in_keys=["observation"], spec=OneHot(2))
        >>> path = save_torchrl_policy(actor, tempfile.mkdtemp() + "/dqn.pt")
        >>> torchrl_policy_table(path, n_states=5, n_actions=2).sum(-1)
        tensor([1., 1., 1., 1., 1.])
    """
    if kind is None:
        out_keys = {str(k) for k in getattr(actor, "out_keys", ())}
        kind = ("q-value" if "action_value" in out_keys
                else "categorical" if "logits" in out_keys else None)
        if kind is None:
            raise ValueError(f"cannot tell the kind of a policy writing {sorted(out_keys)}: give "
                             f"kind, one of {KINDS}.")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}.")
    from tensordict.nn import TensorDictModuleBase

    # the network's own layers: leaves other than TorchRL's parameter-free heads (a QValueModule,
    # the distribution's module)
    leaves = [m for m in actor.modules()
              if not list(m.children()) and not isinstance(m, TensorDictModuleBase)]
    activations = {type(m).__name__ for m in leaves if not isinstance(m, torch.nn.Linear)}
    if not activations <= set(ACTIVATIONS) or len(activations) > 1:
        raise ValueError(f"the actor's layers besides Linear are {sorted(activations)}: a TorchRL "
                         f"policy file holds an MLP with one activation of {ACTIVATIONS}.")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()},
                "kind": kind, "activation": activations.pop() if activations else "Tanh"}, path)
    return path


def is_torchrl_policy_file(path: str | Path) -> bool:
    """Whether ``path`` is a TorchRL policy file (read with ``weights_only=True``)."""
    return _content(path) is not None


def _content(path: str | Path) -> dict | None:
    try:
        content = torch.load(path, weights_only=True, map_location="cpu")
    except Exception:  # noqa: BLE001  not a torch file, or one that needs pickle: not one
        return None
    is_one = isinstance(content, dict) and isinstance(content.get("state_dict"), dict) and (
        "kind" in content)
    return content if is_one else None


def torchrl_policy_table(path: str | Path, *, n_states: int, n_actions: int) -> torch.Tensor:
    """The ``[n_states, n_actions]`` table of a TorchRL policy file's policy.

    Raises:
        ValueError: a file that is not a TorchRL policy file, a kind or activation not allowed,
            a state dict that is not a chain of linear layers, or layer sizes that do not fit
            the env; the message names the file, what was found and what was expected.
    """
    content = _content(path)
    if content is None:
        raise ValueError(f"{path} is not a TorchRL policy file: a dict with 'state_dict' and "
                         "'kind' entries, read with no pickle.")
    kind, activation = content["kind"], content.get("activation", "Tanh")
    if kind not in KINDS:
        raise ValueError(f"{path}: kind must be one of {KINDS}, got {kind!r}.")
    if activation not in ACTIVATIONS:
        raise ValueError(f"{path}: activation must be one of {ACTIVATIONS}, got {activation!r}.")
    net = _mlp(path, content["state_dict"], n_states=n_states, n_actions=n_actions,
               activation=getattr(torch.nn, activation))
    with torch.no_grad():
        out = net(torch.eye(n_states))
    if kind == "q-value":
        return torch.nn.functional.one_hot(out.argmax(-1), n_actions).float()
    return out.softmax(-1)


def _mlp(path, state_dict: dict, *, n_states: int, n_actions: int,
         activation: type[torch.nn.Module]) -> torch.nn.Sequential:
    """The chain of ``Linear`` layers of ``state_dict`` (in its order), ``activation`` between."""
    weights = [k for k in state_dict if k.endswith(".weight") or k == "weight"]
    others = set(state_dict) - set(weights) - {k[: -len("weight")] + "bias" for k in weights}
    if not weights or others or any(state_dict[k].dim() != 2 for k in weights):
        raise ValueError(f"{path}: the state dict is not a chain of Linear layers (keys "
                         f"{sorted(state_dict)[:8]}).")
    shapes = [tuple(state_dict[k].shape) for k in weights]  # [out, in] each
    fits = all(shapes[i][1] == shapes[i - 1][0] for i in range(1, len(shapes)))
    if not fits or shapes[0][1] != n_states or shapes[-1][0] != n_actions:
        sizes = [shapes[0][1], *(out for out, _ in shapes)]
        raise ValueError(f"{path}: the network's layer sizes are {sizes}; the env has "
                         f"{n_states} states (one-hot inputs) and {n_actions} actions, so they "
                         f"must run from {n_states} to {n_actions}.")
    layers: list[torch.nn.Module] = []
    for i, key in enumerate(weights):
        out_features, in_features = shapes[i]
        bias_key = key[: -len("weight")] + "bias"
        linear = torch.nn.Linear(in_features, out_features, bias=bias_key in state_dict)
        linear.load_state_dict({"weight": state_dict[key],
                                **({"bias": state_dict[bias_key]} if linear.bias is not None
                                   else {})})
        layers += [linear, activation()] if i < len(weights) - 1 else [linear]
    return torch.nn.Sequential(*layers)
