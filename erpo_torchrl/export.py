"""The adapted table as a deep policy again, written exactly: a TorchRL actor file
(:func:`export_actor`) or a stable-baselines3 PPO model (:func:`export_sb3`).

A table is a linear layer on the one-hot observation: the logits of state ``s`` are the weights
of its column, and with no hidden layer a column can hold any row. Both exports set that layer's
weights to the table's log-probabilities, ``log(max(p, 1e-12))`` (:func:`table_logits`), and
its bias to 0, so the exported policy's probabilities are the table's, to about ``1e-12`` where
the table is 0. A one-hot (greedy) table's action gets logit 0 and every other action ``-27.6``:
probability ``1 - (n_actions - 1) * 1e-12``. Nothing is fitted, so an export takes the time to
build the network and write it (well under a second on 64 states).

:func:`check_export` compares what a file reads back as with the table, state by state: the
greedy action, and every probability to ``1e-6``.

The actor file of :func:`export_actor` is a ``ProbabilisticActor`` over the one-hot
observation, the actor of this project's PPO and A2C (TorchRL's PPO can go on training it). It
holds plain tensors, ints and strings only, written with ``torch.save``:
- ``"format"``: ``"erpo-torchrl-actor"``, and ``"version"``;
- ``"env"``, ``"n_states"``, ``"n_actions"`` and ``"hidden"`` (``[]`` for an exact export: the
  one linear layer);
- ``"state_dict"``.

:func:`load_actor` rebuilds the actor from that file, read with ``weights_only=True``. Such a file
is also a ``--base-policy`` of ``erpo train`` and a ``--policy`` of ``erpo eval``: the actor is
then tabulated.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from torchrl.data import Composite, OneHot

from erpo_torchrl.baselines.common import actor_table, make_actor_critic

__all__ = ["ACTOR_FORMAT", "CHECK_TOLERANCE", "LOGIT_FLOOR", "ExportCheckError", "check_export",
           "export_actor", "export_sb3", "is_actor_file", "load_actor", "table_logits"]

ACTOR_FORMAT = "erpo-torchrl-actor"
_VERSION = 1
#: the probability below which a table's entries are clamped before their log is taken
LOGIT_FLOOR = 1e-12
#: the largest difference of an exported probability from the table's that :func:`check_export`
#: lets pass
CHECK_TOLERANCE = 1e-6


class ExportCheckError(ValueError):
    """An exported policy that does not act as its table (:func:`check_export`)."""


def table_logits(table: torch.Tensor) -> torch.Tensor:
    """``[n_states, n_actions]`` float32 logits whose softmax is ``table`` (its rows
    normalised): ``log(max(p, 1e-12))``.

    Examples:
        >>> import torch
        >>> from erpo_torchrl.export import table_logits
        >>> table_logits(torch.tensor([[0.5, 0.5], [1.0, 0.0]])).softmax(-1)
        tensor([[5.0000e-01, 5.0000e-01],
                [1.0000e+00, 1.0000e-12]])
    """
    probs = _normalised(table)
    return probs.clamp_min(LOGIT_FLOOR).log().float()


def export_actor(table: torch.Tensor, path: str | Path, *, env_id: str) -> torch.nn.Module:
    """Writes ``table`` exactly as an actor file (see the module) for ``env_id`` to ``path``
    and returns the actor: one linear layer on the one-hot observation, whose logits are the
    table's log-probabilities.

    Examples:
        >>> import tempfile, torch
        >>> from erpo_torchrl.export import export_actor, load_actor
        >>> table = torch.zeros(100, 4); table[:, 1] = 1.0  # always down
        >>> path = tempfile.mkdtemp() + "/actor.pt"
        >>> actor = export_actor(table, path, env_id="erpo/FrozenLake-L1-v0")
        >>> from erpo_torchrl.modules import policy_table
        >>> bool(policy_table(load_actor(path), n_states=100, n_actions=4).argmax(-1).eq(1).all())
        True
    """
    n_states, n_actions = table.shape
    actor = _actor(n_states, n_actions, hidden=[])
    (linear,) = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        linear.weight.copy_(table_logits(table).T)  # column s: the logits of state s
        linear.bias.zero_()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"format": ACTOR_FORMAT, "version": _VERSION, "env": env_id, "n_states": n_states,
         "n_actions": n_actions, "hidden": [],
         "state_dict": {k: v.detach().clone() for k, v in actor.state_dict().items()}},
        path,
    )
    return actor


def export_sb3(table: torch.Tensor, path: str | Path, *, env_id: str, seed: int = 0):
    """Writes ``table`` exactly as a stable-baselines3 PPO model on ``env_id`` (a registered
    gymnasium id with ``Discrete`` spaces) to ``path``, a ``.zip`` that stable-baselines3's
    ``PPO.load`` reads, and that ``--base-policy`` and ``erpo eval`` read without pickle;
    returns the model.

    The policy is PPO's ``MlpPolicy`` with ``net_arch=[]``: stable-baselines3 feeds a
    ``Discrete`` observation to it one-hot, so its ``action_net`` is one linear layer on the
    one-hot state, set to the table's log-probabilities (bias 0). The value head keeps its
    initialisation (seeded with ``seed``): it is untrained.

    Raises:
        ValueError: an env whose spaces are not ``Discrete`` of the table's sizes, or a path
            that does not end in ``.zip`` (stable-baselines3 would add it), naming them.
    """
    import gymnasium as gym
    from stable_baselines3 import PPO

    if Path(path).suffix != ".zip":
        raise ValueError(f"a stable-baselines3 model file ends in .zip (stable-baselines3 adds "
                         f"it otherwise), got {str(path)!r}.")
    env = gym.make(env_id)
    try:
        spaces = (env.observation_space, env.action_space)
        if [type(s) for s in spaces] != [gym.spaces.Discrete] * 2 or (
                tuple(int(s.n) for s in spaces) != tuple(table.shape)):
            raise ValueError(f"{env_id} has spaces {spaces[0]} and {spaces[1]}; a table of shape "
                             f"{list(table.shape)} is exported on Discrete({table.shape[0]}) and "
                             f"Discrete({table.shape[1]}).")
        model = PPO("MlpPolicy", env, policy_kwargs={"net_arch": []}, seed=seed, device="cpu")
    finally:
        env.close()
    with torch.no_grad():
        model.policy.action_net.weight.copy_(table_logits(table).T)
        model.policy.action_net.bias.zero_()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return model


def check_export(table: torch.Tensor, exported: torch.Tensor, *,
                 tolerance: float = CHECK_TOLERANCE) -> dict:
    """Compares an exported policy's ``[n_states, n_actions]`` probabilities (as its file reads
    back) with ``table``'s (its rows normalised), state by state.

    Every probability must lie within ``tolerance`` of the table's, and the exported greedy
    action (the most probable) must be the table's greedy action (the lowest index on ties, as
    :func:`~erpo_torchrl.tabular.greedy_policy` takes it). Where the table's best actions tie
    to within ``tolerance`` (it has no one greedy action at that precision), any of the tied
    actions passes; such states are counted in ``greedy_ties``.

    Returns:
        ``{"states", "greedy_equal", "greedy_ties", "max_prob_error", "tolerance"}``.

    Raises:
        ExportCheckError: a state where either fails, named with both rows.

    Examples:
        >>> import torch
        >>> from erpo_torchrl.export import ExportCheckError, check_export
        >>> table = torch.tensor([[0.9, 0.1], [0.0, 1.0]])
        >>> check_export(table, table)["greedy_equal"]
        2
        >>> try:
        ...     check_export(table, table.flip(-1))
        ... except ExportCheckError as err:
        ...     first, second = str(err).split("; ")[:2]
        ...     print(first)
        ...     print(second)
        the exported policy does not act as its table at 2 of 2 states
        at state 0 the table's probabilities are [0.9, 0.1] (greedy action 0), the exported policy's [0.1, 0.9] (greedy action 1)
    """
    target = _normalised(table)
    got = exported.double()
    if tuple(got.shape) != tuple(target.shape):
        raise ExportCheckError(f"the exported policy has shape {list(got.shape)}, its table "
                               f"{list(target.shape)}.")
    errors = (got - target).abs().amax(-1)
    want, have = target.argmax(-1), got.argmax(-1)
    best = target.amax(-1)
    tied = (target >= (best - tolerance)[:, None]).sum(-1) > 1
    greedy_ok = (have == want) | (tied & (target.gather(-1, have[:, None])[:, 0]
                                          >= best - tolerance))
    bad = (~greedy_ok) | (errors > tolerance)
    if bad.any():
        s = int(bad.nonzero()[0, 0])
        row = [round(float(p), 6) for p in target[s]]
        out = [round(float(p), 6) for p in got[s]]
        raise ExportCheckError(
            f"the exported policy does not act as its table at {int(bad.sum())} of "
            f"{len(target)} states; at state {s} the table's probabilities are {row} (greedy "
            f"action {int(want[s])}), the exported policy's {out} (greedy action "
            f"{int(have[s])}); probabilities must match to {tolerance:g}.")
    return {"states": len(target), "greedy_equal": int((have == want).sum()),
            "greedy_ties": int(tied.sum()), "max_prob_error": float(errors.max()),
            "tolerance": tolerance}


def _normalised(table: torch.Tensor) -> torch.Tensor:
    """The table as a policy: float64, each row divided by its sum (as evaluation reads it)."""
    table = table.detach().double().cpu()
    return table / table.sum(-1, keepdim=True)


def written_atomically(path: str | Path, write, check):
    """Writes a file with ``write(tmp)`` to a temporary file beside ``path``, runs
    ``check(tmp)`` on it, and only then renames it to ``path``: a file that fails its check
    (``check`` raises) is removed, and ``path`` is left as it was. Returns what ``check``
    returns."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        result = check(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return result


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
