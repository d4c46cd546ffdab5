"""A batched TorchRL environment that simulates a finite MDP from its exact tabular model.

:class:`TabularEnv` runs ``num_envs`` independent copies of a
:class:`~erpo_torchrl.tabular.TabularModel` as one TorchRL env with ``batch_size=[num_envs]``.
Its specs are those that :class:`torchrl.envs.GymEnv` gives for the gymnasium toy-text env the
model was read from, so a policy written for one runs unchanged on the other, but a step costs a
few vectorised tensor operations for all copies together instead of one Python call per copy.
"""

from __future__ import annotations

import operator

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from erpo_torchrl import compat
from erpo_torchrl.envs.registry import tabular_model
from erpo_torchrl.tabular import TabularModel

__all__ = ["TabularEnv", "make_tabular_env"]


def _thresholds(top: torch.Tensor) -> torch.Tensor:
    """The draw thresholds ``[R, K - 1]`` of rows of outcome probabilities ``top`` ``[R, K]``,
    most probable first and padded with 0. Outcome ``k`` of a row is drawn for a uniform ``u``
    when exactly ``k`` thresholds are ``<= u``. The thresholds are the cumulative probabilities
    of the first ``K - 1`` outcomes; the last real outcome of a row takes whatever rounding
    leaves over, and the thresholds past it are ``inf`` so that padding is never drawn.
    """
    counts = (top > 0).sum(-1, keepdim=True)
    cumulative = top.cumsum(-1)[:, :-1]
    position = torch.arange(top.shape[-1] - 1).expand_as(cumulative)
    return torch.where(position < counts - 1, cumulative, torch.inf)


def _outcome_table(probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The nonzero outcomes of each row of ``probs`` [R, S], most probable first, padded to K:
    ``(index [R, K], thresholds [R, K - 1])`` (see :func:`_thresholds`)."""
    k = max(int((probs > 0).sum(-1).max()), 1)
    top, index = probs.topk(k, dim=-1, sorted=True)
    return index, _thresholds(top)


def _integer(value) -> int | None:
    """``value`` as an int if it is an integer (Python or NumPy, not a bool), else ``None``."""
    if isinstance(value, bool):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


class TabularEnv(EnvBase):
    """``num_envs`` independent copies of a finite MDP, stepped together.

    Each copy holds a state index and a step count. A step draws the next state of every copy at
    once: the outcomes of every ``(s, a)`` with nonzero probability are precomputed into a padded
    table of width ``K`` (the most next states any ``(s, a)`` can lead to), so a draw is one
    uniform per copy compared against ``K - 1`` cumulative probabilities, whatever the number of
    states. The reward and the terminated flag of the drawn ``(s, a, s')`` come from the same
    table. A copy that reaches ``model.max_steps`` steps without terminating is truncated. Each
    step writes fresh output tensors: TorchRL collectors keep references to the tensordicts of
    every step, so nothing handed out is ever written to again.

    Specs are those of :class:`torchrl.envs.GymEnv` for a gymnasium ``Discrete`` observation and
    action space, with a leading batch dimension ``num_envs``: ``"observation"`` is
    ``OneHot(n=S)`` (``int64``) and ``"action"`` ``OneHot(n=A)``, or both are scalar
    ``Categorical`` when ``categorical_encoding=True`` (``GymEnv(...,
    categorical_action_encoding=True)``); ``"reward"`` is ``float32`` of shape ``[1]``;
    ``"done"``, ``"terminated"`` and ``"truncated"`` are ``bool`` of shape ``[1]``.

    Resets honor TorchRL's partial ``"_reset"`` mask and draw start states from ``model.start``.
    ``step_and_maybe_reset``, which collectors call every step, restarts the done copies itself
    instead of going through :meth:`reset`: same data as EnvBase's generic path, at a fraction of
    its cost (wrappers such as ``TransformedEnv`` still take the generic path). :meth:`reset_to`
    puts the copies in chosen states; :attr:`states` and :attr:`step_counts` read them.

    All draws use a private :class:`torch.Generator` on the env's device, seeded by ``seed`` or
    :meth:`set_seed`: two envs with the same seed fed the same actions produce the same
    trajectories, and stepping never touches the global torch generator.

    .. note:: gymnasium's ``TimeLimit`` flags ``truncated`` on the last allowed step even when
        that step also terminates; here ``truncated`` is only set on copies that did not
        terminate, so ``terminated`` and ``truncated`` never hold together.

    Args:
        model (TabularModel): the MDP to simulate.

    Keyword Args:
        num_envs (int): number of independent copies (the batch size). Default: 1.
        device (torch.device or str): where the tables, the state and all outputs live.
            Default: ``"cpu"``.
        categorical_encoding (bool): encode observations and actions as scalar indices instead
            of one-hot vectors. Default: ``False``.
        seed (int, optional): seed of the env's generator. Default: ``None`` (a nondeterministic
            seed from the global torch generator).

    Examples:
        >>> import torch
        >>> import erpo_torchrl
        >>> from erpo_torchrl.envs.tabular_env import make_tabular_env
        >>> env = make_tabular_env("erpo/FrozenLake-L1-v0", num_envs=4, seed=0,
        ...                        categorical_encoding=True)
        >>> td = env.reset()
        >>> td["observation"]
        tensor([0, 0, 0, 0])
        >>> td["action"] = torch.tensor([1, 2, 1, 2])  # down, right
        >>> env.step(td)["next", "observation"]
        tensor([10,  1, 10,  1])
    """

    def __init__(
        self,
        model: TabularModel,
        *,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        categorical_encoding: bool = False,
        seed: int | None = None,
    ) -> None:
        if not isinstance(model, TabularModel):
            raise TypeError(f"model must be a TabularModel, got {type(model).__name__}.")
        count = _integer(num_envs)
        if count is None or count < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}.")
        num_envs = count
        if not isinstance(categorical_encoding, bool):
            raise ValueError(
                f"categorical_encoding must be True or False, got {categorical_encoding!r}."
            )
        if seed is not None and _integer(seed) is None:
            raise ValueError(f"seed must be an integer or None, got {seed!r}.")
        try:
            device = torch.device(device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(
                f"device must be a torch.device or a device string such as 'cpu' or 'cuda', "
                f"got {device!r}."
            ) from err
        try:
            # The env needs tensors and a generator there; ask for both now for a clear error.
            torch.empty(0, device=device)
            torch.Generator(device=device)
        except (RuntimeError, AssertionError) as err:
            reason = str(err).strip().split(". ")[0].rstrip(".") or type(err).__name__
            raise ValueError(f"device {str(device)!r} is not usable here: {reason}.") from err
        if device.type == "cpu":
            device = torch.device("cpu")  # "cpu:0" and "cpu" are the same memory
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        device = self.device
        self.model = model
        self.num_envs = num_envs
        self.categorical_encoding = categorical_encoding
        self.n_states, self.n_actions = model.n_states, model.n_actions
        self.max_steps = model.max_steps
        self._make_tables(model, device)
        self._make_specs()
        self._generator = torch.Generator(device=device)
        self._set_seed(seed)
        # Per-copy state, written in place (see _set_copies).
        self._state = torch.zeros(num_envs, dtype=torch.int64, device=device)
        self._steps = torch.zeros(num_envs, 1, dtype=torch.int64, device=device)

    def _make_tables(self, model: TabularModel, device: torch.device) -> None:
        S, A, K = model.n_states, model.n_actions, model.n_successors
        # the model's successors are the outcomes, most probable first
        index = model.next_states.detach().to("cpu").reshape(S * A, K)
        thresholds = _thresholds(model.next_probs.detach().to("cpu", torch.float64)
                                 .reshape(S * A, K))
        rewards = model.next_rewards.detach().to("cpu", torch.float64).reshape(S * A, K)
        terminated = model.next_terminated.detach().to("cpu").reshape(S * A, K)
        self.n_outcomes = index.shape[-1]
        # [S * A * K] tables: one gather at (s * A + a) * K + k reads an outcome (the reward
        # and the flag in the [N, 1] shape of their specs).
        self._next_state = index.reshape(-1)
        self._reward = rewards.reshape(-1, 1).to(torch.float32)
        self._terminated = terminated.reshape(-1, 1)
        # float32 thresholds against float32 uniforms bias a draw by at most ~1e-7.
        self._thresholds = thresholds.to(torch.float32)
        start_index, start_thresholds = _outcome_table(
            model.start.detach().to("cpu", torch.float64).unsqueeze(0)
        )
        self._start_state = start_index.reshape(-1)
        self._start_thresholds = start_thresholds.to(torch.float32)
        self._move_tensors(device)

    # Every tensor attribute of the env, moved together by to().
    _TENSORS = (
        "_next_state", "_reward", "_terminated", "_thresholds", "_start_state",
        "_start_thresholds", "_state", "_steps",
    )

    def _move_tensors(self, device: torch.device) -> None:
        for name in self._TENSORS:
            if name in self.__dict__:
                setattr(self, name, getattr(self, name).to(device))

    def _make_specs(self) -> None:
        N, S, A, device = self.num_envs, self.n_states, self.n_actions, self.device
        if self.categorical_encoding:
            observation = Categorical(S, shape=(N,), dtype=torch.int64, device=device)
            action = Categorical(A, shape=(N,), dtype=torch.int64, device=device)
        else:
            observation = OneHot(S, shape=(N, S), dtype=torch.int64, device=device)
            action = OneHot(A, shape=(N, A), dtype=torch.int64, device=device)
        self.observation_spec = Composite(observation=observation, shape=(N,), device=device)
        self.action_spec = action
        self.reward_spec = Unbounded(shape=(N, 1), dtype=torch.float32, device=device)
        flag = Categorical(2, shape=(N, 1), dtype=torch.bool, device=device)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(N,), device=device
        )

    def _set_copies(self, state: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """Stores the copies' new state and step count; returns their observation.

        In place: assigning an env attribute goes through ``nn.Module.__setattr__``, which
        costs more than the copy. ``state`` must be a fresh tensor, which the observation may
        then be: the internal state never aliases what is handed out.
        """
        self._store_copies(state, steps)
        return self._observation(state)

    def _store_copies(self, state: torch.Tensor, steps: torch.Tensor) -> None:
        self._state.copy_(state)
        self._steps.copy_(steps)

    def _observation(self, states: torch.Tensor) -> torch.Tensor:
        if self.categorical_encoding:
            return states
        # zeros + scatter_ beats indexing an identity and, unlike one_hot, never syncs on CUDA.
        out = torch.zeros(self.num_envs, self.n_states, dtype=torch.int64, device=states.device)
        return out.scatter_(1, states.unsqueeze(-1), 1)

    def _draw(self, thresholds: torch.Tensor) -> torch.Tensor:
        """Outcome ranks ``[N]`` for ``[N, K - 1]`` (or broadcastable) thresholds."""
        u = torch.rand(self.num_envs, 1, device=self.device, generator=self._generator)
        return (u >= thresholds).sum(-1)

    def _transition(self, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(state, steps, reward, terminated, truncated)`` after every copy takes ``action``
        ``[N]`` (indices); stores nothing."""
        # Every op here runs on all copies at once; at a few microseconds each, their number is
        # what a step costs, so the index arithmetic is fused where torch allows.
        row = torch.add(action, self._state, alpha=self.n_actions)
        if self.n_outcomes > 1:
            rank = self._draw(self._thresholds.index_select(0, row))
            cell = torch.add(rank, row, alpha=self.n_outcomes)
        else:
            cell = row
        state = self._next_state.index_select(0, cell)
        reward = self._reward.index_select(0, cell)
        terminated = self._terminated.index_select(0, cell)
        steps = self._steps + 1
        if self.max_steps is None:
            truncated = torch.zeros_like(terminated)
        else:
            # For bools, a > b is a & ~b: at the cap and not terminating.
            truncated = (steps >= self.max_steps) > terminated
        return state, steps, reward, terminated, truncated

    def _action_index(self, tensordict: TensorDictBase) -> torch.Tensor:
        action = tensordict.get(self.action_key)
        return action if self.categorical_encoding else action.argmax(-1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, steps, reward, terminated, truncated = self._transition(
            self._action_index(tensordict)
        )
        partial = tensordict.get("_step", None)
        if partial is not None:
            # TorchRL's partial steps: copies outside the mask stay where they are.
            partial = partial.reshape(self.num_envs, 1)
            state = torch.where(partial.squeeze(-1), state, self._state)
            steps = torch.where(partial, steps, self._steps)
            reward = reward * partial
            terminated = terminated & partial
            truncated = truncated & partial
        return self._step_output(
            self._set_copies(state, steps), reward, terminated, truncated
        )

    def _step_output(
        self, observation, reward, terminated, truncated, done=None
    ) -> TensorDictBase:
        # unchecked, as TorchRL's own GymLikeEnv._step builds its output: every tensor here is
        # built with the env's batch size and device
        return compat.unchecked_tensordict(
            {
                "observation": observation,
                "reward": reward,
                "done": terminated | truncated if done is None else done,
                "terminated": terminated,
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    @compat.overrides_step_proc_data
    def _step_proc_data(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # EnvBase reshapes the reward and fills missing done keys here; _step already returns
        # every done key and a reward of the spec's shape, so that pass would only cost time.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict)
        return next_tensordict

    def _start_states(self) -> torch.Tensor:
        """``[N]`` fresh start states, one draw per copy (a view when the start is fixed)."""
        start = self._start_state
        if start.numel() > 1:
            return start[self._draw(self._start_thresholds)]
        return start.expand(self.num_envs)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        start = self._start_states()
        if reset is None:
            state = start.clone()
            steps = torch.zeros_like(self._steps)
        else:
            reset = reset.reshape(self.num_envs, 1)
            state = torch.where(reset.squeeze(-1), start, self._state)
            steps = torch.where(reset, 0, self._steps)
        return self._reset_output(state, steps)

    # The carrier keys a TorchRL collector hands to step_and_maybe_reset when it tracks nothing
    # of its own: for exactly these, step_mdp's result is the next observation and done flags.
    _PLAIN_KEYS = frozenset({"observation", "action", "done", "terminated", "truncated"})

    @compat.overrides_step_and_maybe_reset
    def _step_and_maybe_reset(
        self, tensordict: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase]:
        # Same contract as EnvBase's version (step, step_mdp, then reset the done copies), with
        # the reset done here directly: EnvBase's partial reset goes through reset(),
        # _reset_proc_data and a masked TensorDict.where over every key, which costs more than
        # the whole step of all copies. Hooks and native auto-reset take the generic path.
        if compat.takes_generic_step(self):
            return super()._step_and_maybe_reset(tensordict)
        if tensordict.device != self.device:
            tensordict = tensordict.to(self.device)
        if self.run_type_checks or set(tensordict.keys()) != self._PLAIN_KEYS:
            # anything else in the tensordict (partial steps, a preset "next", trajectory ids,
            # policy outputs) goes through EnvBase.step and step_mdp, which know what to keep
            tensordict = self.step(tensordict)
            tensordict_ = self.step_mdp(tensordict)
        else:
            # EnvBase.step and step_mdp cost more than the step itself here; for the plain keys
            # their result is known: "next" set on the input, and a root of the next
            # observation and done flags
            if tensordict.batch_size != self.batch_size:  # as EnvBase.step checks
                raise RuntimeError(
                    "Expected a tensordict with shape==env.batch_size, "
                    f"got {tensordict.batch_size} and {self.batch_size}"
                )
            reached, reward, terminated, truncated, done, state = self._advance(
                self._action_index(tensordict)
            )
            observation = self._observation(reached)
            tensordict.set(
                "next", self._step_output(observation, reward, terminated, truncated, done)
            )
            if state is not reached:
                observation = self._observation(state)
            return tensordict, self._root(observation)
        done = tensordict_.get("done")
        if done.any():
            # set() replaces the entries: the tensors of the step just taken stay untouched.
            tensordict_.update(self._reset_done(done))
        return tensordict, tensordict_

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Steps every copy with ``action`` ``[N]`` (indices), then restarts the finished ones.

        Returns ``(reached, reward, terminated, truncated, done, state)``: the states the step
        reached, its reward and flags (``[N, 1]``), and the copies' states now (``reached``
        itself when no copy finished). Both state tensors are fresh: they may be handed out,
        and the stored state is a copy of ``state``, written once per step.
        """
        reached, steps, reward, terminated, truncated = self._transition(action)
        done = terminated | truncated
        state = reached
        if done.any():
            state, steps = self._restarted(done, reached, steps)
        self._store_copies(state, steps)
        return reached, reward, terminated, truncated, done, state

    def _restarted(self, done, state, steps) -> tuple[torch.Tensor, torch.Tensor]:
        """``state`` and ``steps`` with the copies flagged in ``done`` ``[N, 1]`` at a fresh
        start state and step 0 (new tensors)."""
        return (
            torch.where(done.squeeze(-1), self._start_states(), state),
            steps.masked_fill(done, 0),
        )

    def _reset_done(self, done: torch.Tensor) -> TensorDictBase:
        """Resets the copies flagged in ``done`` ``[N, 1]``; returns the root of the next step."""
        return self._reset_output(*self._restarted(done, self._state, self._steps))

    def _reset_output(self, state: torch.Tensor, steps: torch.Tensor) -> TensorDictBase:
        return self._root(self._set_copies(state, steps))

    def _root(self, observation: torch.Tensor) -> TensorDictBase:
        """The root of a step: the observation, and done flags cleared (finished copies have
        been restarted)."""
        flag = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        return compat.unchecked_tensordict(  # as in _step_output
            {
                "observation": observation,
                "done": flag,
                "terminated": flag.clone(),
                "truncated": flag.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def reset_to(self, states: torch.Tensor | int) -> TensorDictBase:
        """Puts every copy in a chosen state with a fresh step count, as a reset would.

        Useful to sample the transitions of given states: ``reset_to(s)``, then :meth:`step`
        with action ``a`` draws ``num_envs`` independent outcomes of ``(s, a)``.

        Args:
            states: a state index for all copies, or ``[num_envs]`` indices.

        Returns:
            the reset tensordict (observation and cleared done flags) of the new states.

        Raises:
            ValueError: if a state index is out of range or the shape is not ``[]`` or
                ``[num_envs]``.
        """
        states = torch.as_tensor(states, dtype=torch.int64, device=self.device)
        if states.shape not in ((), (self.num_envs,)):
            raise ValueError(
                f"states must be a scalar or have shape [{self.num_envs}], "
                f"got {tuple(states.shape)}."
            )
        if ((states < 0) | (states >= self.n_states)).any():
            raise ValueError(f"state indices must be in [0, {self.n_states}), got {states}.")
        states = states.expand(self.num_envs).clone()
        return self._reset_output(states, torch.zeros_like(self._steps))

    @property
    def states(self) -> torch.Tensor:
        """``[num_envs]`` current state index of every copy (a copy)."""
        return self._state.clone()

    @property
    def step_counts(self) -> torch.Tensor:
        """``[num_envs]`` steps taken by every copy since its last reset (a copy)."""
        return self._steps.reshape(self.num_envs).clone()

    def copies_state(self) -> dict[str, torch.Tensor]:
        """The copies' states, step counts and the env's generator state: with
        :meth:`load_copies_state`, what a checkpoint needs to continue the env exactly."""
        return {"state": self._state.clone(), "steps": self._steps.clone(),
                "generator": self._generator.get_state()}

    def load_copies_state(self, saved: dict[str, torch.Tensor]) -> None:
        """Restores :meth:`copies_state`.

        Raises:
            ValueError: tensors of other shapes than this env's, or states outside it.
        """
        state, steps = saved["state"], saved["steps"]
        if state.shape != self._state.shape or steps.shape != self._steps.shape:
            raise ValueError(f"saved env copies have shapes {list(state.shape)} and "
                             f"{list(steps.shape)}; this env has {self.num_envs} copies.")
        if ((state < 0) | (state >= self.n_states)).any() or (steps < 0).any():
            raise ValueError(f"saved env states must be in [0, {self.n_states}) with step "
                             "counts >= 0.")
        self._generator.set_state(saved["generator"])
        self._store_copies(state.to(self.device), steps.to(self.device))

    def to(self, device: torch.device | str) -> TabularEnv:
        super().to(device)
        if self._next_state.device != self.device:
            self._move_tensors(self.device)
            # A generator cannot move: the new one is seeded from the old stream, so a seeded
            # env stays reproducible across the move.
            seed = int(torch.randint(2**62, (), generator=self._generator,
                                     device=self._generator.device))
            self._generator = torch.Generator(device=self.device)
            self._generator.manual_seed(seed)
        return self

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._generator.manual_seed(operator.index(seed))


def make_tabular_env(
    env_id: str,
    *,
    num_envs: int = 1,
    device: torch.device | str = "cpu",
    categorical_encoding: bool = False,
    seed: int | None = None,
) -> TabularEnv:
    """A :class:`TabularEnv` of a registered level, built from its exact model.

    Raises:
        KeyError: if ``env_id`` is not a registered level, listing the known ids.

    Examples:
        >>> import erpo_torchrl
        >>> from erpo_torchrl.envs.tabular_env import make_tabular_env
        >>> env = make_tabular_env("erpo/FrozenLake-L1-v0", num_envs=8)
        >>> env.batch_size, env.observation_spec["observation"].shape
        (torch.Size([8]), torch.Size([8, 100]))
    """
    return TabularEnv(
        tabular_model(env_id),
        num_envs=num_envs,
        device=device,
        categorical_encoding=categorical_encoding,
        seed=seed,
    )
