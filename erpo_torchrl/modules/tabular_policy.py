"""A tabular policy for TorchRL: action probabilities per discrete state, kept in a TensorDict."""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, OneHot
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["Encoding", "TabularPolicy", "discrete_encoding"]

Encoding = Literal["one_hot", "categorical"]
_ENCODINGS = ("one_hot", "categorical")


def discrete_encoding(spec, what: str) -> tuple[int, Encoding]:
    """Size and encoding of a discrete TorchRL spec (``OneHot`` or ``Categorical``).

    Raises:
        TypeError: when the spec is not a discrete one-dimensional space, naming it.
    """
    if isinstance(spec, OneHot):
        return spec.space.n, "one_hot"
    if isinstance(spec, Categorical) and spec.shape.numel() == 1:
        return spec.space.n, "categorical"
    raise TypeError(
        f"the {what} space must be discrete (a OneHot or a scalar Categorical spec); "
        f"got {type(spec).__name__} with shape {tuple(spec.shape)}. "
        "ERPO keeps one row of action probabilities per state, so it needs finitely many states "
        "and actions."
    )


class TabularPolicy(TensorDictModuleBase):
    """The training policy of ERPO over a finite state and action space.

    The module holds three buffers: ``pi_star`` (the base policy, optimal before the change),
    ``pi_new`` (the policy being adapted) and the mixing weight ``w``. It acts with the training
    policy of Algorithm 1, ``pi_train = w * pi_star + (1 - w) * pi_new``. All three are buffers, so
    ``TensorDict.from_module(policy)`` carries them, TorchRL's weight sync ships them to collector
    workers, and ``state_dict`` checkpoints them.

    Under ``ExplorationType.RANDOM`` (TorchRL's default) the action is sampled from ``pi_train``;
    under ``DETERMINISTIC`` or ``MODE`` the most probable action is taken (lowest index on ties).

    Args:
        n_states (int): number of states.
        n_actions (int): number of actions.

    Keyword Args:
        pi_star (Tensor, optional): ``[n_states, n_actions]`` base policy. Defaults to uniform.
        pi_new (Tensor, optional): initial adapted policy. Defaults to uniform (Algorithm 1).
        w (float): weight of ``pi_star`` in the training policy, in ``[0, 1]``. Default: 0.
        observation_encoding ("one_hot" or "categorical"): how the observation encodes the state.
            ``GymEnv`` gives one-hot for a ``Discrete`` space, or a categorical index when built
            with ``categorical_action_encoding=True``. Default: ``"one_hot"``.
        action_encoding ("one_hot" or "categorical"): how the action is written. Default ``"one_hot"``.
        observation_key (NestedKey): Default ``"observation"``.
        action_key (NestedKey): Default ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from erpo_torchrl.modules import TabularPolicy
        >>> policy = TabularPolicy(3, 2, pi_star=torch.tensor([[1., 0.], [0., 1.], [1., 0.]]), w=1.0,
        ...                        observation_encoding="categorical", action_encoding="categorical")
        >>> policy(TensorDict({"observation": torch.tensor([0, 1, 2])}, [3]))["action"]
        tensor([0, 1, 0])
    """

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        *,
        pi_star: torch.Tensor | None = None,
        pi_new: torch.Tensor | None = None,
        w: float = 0.0,
        observation_encoding: Encoding = "one_hot",
        action_encoding: Encoding = "one_hot",
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        for name, value in (("n_states", n_states), ("n_actions", n_actions)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        for name, value in (
            ("observation_encoding", observation_encoding),
            ("action_encoding", action_encoding),
        ):
            if value not in _ENCODINGS:
                raise ValueError(f"{name} must be one of {_ENCODINGS}, got {value!r}.")
        self.n_states, self.n_actions = n_states, n_actions
        self.observation_encoding = observation_encoding
        self.action_encoding = action_encoding
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key]
        uniform = torch.full((n_states, n_actions), 1.0 / n_actions)
        self.register_buffer("pi_star", self._checked_table("pi_star", pi_star, uniform))
        self.register_buffer("pi_new", self._checked_table("pi_new", pi_new, uniform))
        self.register_buffer("w", torch.tensor(self._checked_weight(w)))
        # the table of the first `explorers` copies of a batch (set_explorers): not saved, the
        # loss that sets it rebuilds it at its next update
        self.explorers = 0
        self.register_buffer("pi_explore", None, persistent=False)

    @classmethod
    def from_env(cls, env, **kwargs) -> TabularPolicy:
        """Builds a policy whose encodings match a TorchRL env's observation and action specs.

        Raises:
            TypeError: if the observation or the action space is not discrete.

        Examples:
            >>> from torchrl.envs import GymEnv
            >>> from erpo_torchrl.modules import TabularPolicy
            >>> policy = TabularPolicy.from_env(GymEnv("FrozenLake-v1"))
            >>> policy.n_states, policy.n_actions, policy.observation_encoding
            (16, 4, 'one_hot')
        """
        obs_key = kwargs.get("observation_key", "observation")
        # unbatched specs: a batched env of N copies has specs of shape [N, ...]
        obs_spec = env.observation_spec_unbatched[obs_key]
        n_states, obs_enc = discrete_encoding(obs_spec, "observation")
        n_actions, act_enc = discrete_encoding(env.action_spec_unbatched, "action")
        kwargs.setdefault("action_key", env.action_key)
        return cls(
            n_states,
            n_actions,
            observation_encoding=obs_enc,
            action_encoding=act_enc,
            **kwargs,
        )

    def _checked_table(self, name: str, table, default: torch.Tensor) -> torch.Tensor:
        if table is None:
            return default
        table = torch.as_tensor(table)
        if table.is_complex() or table.dtype == torch.bool:  # a cast would drop or invent
            raise ValueError(f"{name} must hold real probabilities, got dtype {table.dtype}.")
        table = table.to(torch.float32).clone()
        if table.shape != default.shape:
            raise ValueError(
                f"{name} must have shape [{self.n_states}, {self.n_actions}], got {tuple(table.shape)}."
            )
        if not torch.isfinite(table).all() or (table < 0).any():
            raise ValueError(f"{name} must hold finite non-negative probabilities.")
        sums = table.sum(-1)
        if not torch.allclose(sums, torch.ones_like(sums), atol=1e-4):
            bad = int((sums - 1).abs().argmax())
            raise ValueError(f"every row of {name} must sum to 1; row {bad} sums to {sums[bad]:.6f}.")
        return table / sums.unsqueeze(-1)

    @staticmethod
    def _checked_weight(w) -> float:
        if isinstance(w, bool) or (isinstance(w, torch.Tensor) and (w.numel() != 1 or not
                                                                   w.is_floating_point())):
            raise ValueError(f"w must be a number in [0, 1], got {w!r}.")
        w = float(w)
        if not 0.0 <= w <= 1.0:
            raise ValueError(f"w must be in [0, 1], got {w}.")
        return w

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # a state dict is checked as the constructor checks its arguments: no NaN row, no
        # w outside [0, 1] enters the policy
        for name in ("pi_star", "pi_new"):
            if prefix + name in state_dict:
                self._checked_table(name, state_dict[prefix + name], self._buffers[name])
        if prefix + "w" in state_dict:
            self._checked_weight(state_dict[prefix + "w"])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_weight(self, w: float) -> None:
        """Sets the weight of ``pi_star`` in the training policy, in place."""
        self.w.fill_(self._checked_weight(w))

    def training_policy(self) -> torch.Tensor:
        """``[S, A]`` probabilities ``w * pi_star + (1 - w) * pi_new`` that the policy acts with."""
        return self.w * self.pi_star + (1 - self.w) * self.pi_new

    def set_explorers(self, explorers: int, table: torch.Tensor,
                      rows: torch.Tensor | None = None) -> None:
        """Has the first ``explorers`` copies of every batch of copies (the last dim of the
        states acted on, when it holds more) sample ``table`` (``[S, A]``) instead of the
        training policy; ``rows``: only those states' rows of ``table`` changed since the last
        call (``None``: any)."""
        if isinstance(explorers, bool) or not isinstance(explorers, int) or explorers < 0:
            raise ValueError(f"explorers must be an integer >= 0, got {explorers!r}.")
        if tuple(table.shape) != (self.n_states, self.n_actions):
            raise ValueError(f"the explorers' table must have shape [{self.n_states}, "
                             f"{self.n_actions}], got {list(table.shape)}.")
        self.explorers = explorers
        if self.pi_explore is None or rows is None:
            self.pi_explore = table.detach().to(self.pi_new).clone()
        else:
            self.pi_explore[rows] = table[rows].to(self.pi_new)

    def _training_rows(self, states: torch.Tensor) -> torch.Tensor:
        """The rows of :meth:`training_policy` of a batch of state indices (``[..., A]``), the
        same numbers at a cost in proportion to the batch: sampling reads the tables as they are
        now, also in a collector's worker process, where they change in shared memory."""
        buffers = self._buffers  # read directly: nn.Module's attribute lookup costs more here
        w = buffers["w"]
        return w * buffers["pi_star"][states] + (1 - w) * buffers["pi_new"][states]

    def state_index(self, observation: torch.Tensor) -> torch.Tensor:
        """State indices of a batch of observations in this policy's observation encoding."""
        if self.observation_encoding == "one_hot":
            return observation.argmax(-1)
        return observation.long()

    def action_index(self, action: torch.Tensor) -> torch.Tensor:
        """Action indices of a batch of actions in this policy's action encoding."""
        if self.action_encoding == "one_hot":
            return action.argmax(-1)
        return action.long()

    def act(self, states: torch.Tensor) -> torch.Tensor:
        """Action indices for a batch of state indices: drawn from the training policy, or its
        most probable action under ``ExplorationType.DETERMINISTIC`` or ``MODE``."""
        if exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE):
            return self._training_rows(states).argmax(-1)
        # Inverse-CDF sampling: one uniform draw per state, cheaper than multinomial here.
        # The first entry of the row's cdf >= u is the number of entries below u.
        rows = self._training_rows(states)
        k, explore = self.explorers, self.pi_explore
        if k and explore is not None and states.ndim >= 1 and states.shape[-1] > k:
            rows[..., :k, :] = explore[states[..., :k]]
        cdf = rows.cumsum(-1)
        # sizes unpacked: torch's factories parse a torch.Size slower than plain ints
        u = torch.rand(*states.shape, 1, device=cdf.device) * cdf[..., -1:]
        return torch.searchsorted(cdf, u).squeeze(-1).clamp_max(self.n_actions - 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = self.act(self.state_index(tensordict.get(self.observation_key)))
        if self.action_encoding == "one_hot":
            actions = torch.nn.functional.one_hot(actions, self.n_actions)
        tensordict.set(self.action_key, actions)
        return tensordict
