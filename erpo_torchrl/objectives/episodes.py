"""Episode assembly for the paper's credit: whole episodes out of collector batches.

A collector cuts episodes at batch boundaries; the paper's update needs them whole.
:class:`EpisodeAssembler` keeps the steps of unfinished episodes in a TorchRL
:class:`~torchrl.data.ReplayBuffer` (tensor storage) and hands an episode over once it has ended:
none is dropped, none used half. Batches come in one of two layouts:

- rows of consecutive steps (a batched env's ``[num_envs, T]`` batch, no trajectory ids): a new
  episode starts after every done, and a row's unfinished episode goes on in the same row of the
  next batch (:meth:`EpisodeAssembler.add_rows`);
- steps keyed by the collector's trajectory ids (``("collector", "traj_ids")``, written by the
  multi-process collectors), in any order between batches (:meth:`EpisodeAssembler.add_steps`).

What comes out is what :func:`~erpo_torchrl.objectives.replicator.replicator_update_on_keys`
takes: the packed ``(episode, state, action)`` key of every step and the discounted return of
every finished episode.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer, TensorStorage

from erpo_torchrl import compat
from erpo_torchrl.objectives.replicator import (
    discounted_returns,
    episode_returns,
    key_dtype,
    ranks_in_episodes,
    step_keys,
)

__all__ = ["EpisodeAssembler", "Episodes"]

# the per-step view of a batch the assembler takes (a "traj" entry: the trajectory id, or the
# row of a carried-over step), also the carry-over layout
STEP_DTYPES = {
    "state": torch.long,
    "action": torch.long,
    "reward": torch.float64,
    "done": torch.bool,
    "traj": torch.long,
}


class Episodes(NamedTuple):
    """Finished episodes, as the replicator update takes them.

    Attributes:
        keys: the key of every step (:func:`~erpo_torchrl.objectives.replicator.step_keys`);
            steps of episodes not finished yet carry the no-episode index ``n_episodes``.
        returns: ``[n_episodes]`` discounted return of every finished episode.
        n_episodes: the number of finished episodes.
    """

    keys: torch.Tensor
    returns: torch.Tensor
    n_episodes: int


class EpisodeAssembler:
    """Whole episodes out of batches of steps, carrying unfinished ones over.

    Keyword Args:
        table_shape: ``(n_states, n_actions)`` of the table the keys index.
        gamma: discount of the returns.
        episodes_per_batch: episodes that must have ended before any is handed over; until
            then every step waits.
        max_pending_steps: most steps the carry-over buffer may hold (it grows up to this).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from erpo_torchrl.objectives.episodes import EpisodeAssembler
        >>> assembler = EpisodeAssembler(table_shape=(3, 2), gamma=1.0, episodes_per_batch=1,
        ...                              max_pending_steps=100)
        >>> rows = TensorDict({"state": torch.tensor([[0, 1, 2]]),
        ...                    "action": torch.tensor([[1, 0, 1]]),
        ...                    "reward": torch.tensor([[0.0, 1.0, 5.0]]),
        ...                    "done": torch.tensor([[False, True, False]])}, [1, 3])
        >>> episodes = assembler.add_rows(rows)  # the last step's episode goes on
        >>> episodes.n_episodes, episodes.returns.tolist(), assembler.pending_steps
        (1, [1.0], 1)
    """

    def __init__(
        self,
        *,
        table_shape: tuple[int, int],
        gamma: float,
        episodes_per_batch: int,
        max_pending_steps: int,
    ) -> None:
        self.table_shape = tuple(table_shape)
        self.gamma = float(gamma)
        self.episodes_per_batch = episodes_per_batch
        self.max_pending_steps = max_pending_steps
        # steps of episodes not finished yet, in time order per episode
        self.pending = self._pending_buffer(min(max_pending_steps, 1 << 16))
        # done steps among the carried-over ones (episodes that ended while an update waited)
        self._pending_ends = 0
        # for rows of steps, the number of rows the carried-over steps continue (their "traj"
        # is then their row); None when they are keyed by trajectory ids
        self._pending_rows: int | None = None
        # memory for the joined steps, kept from one batch to the next: fresh megabytes for
        # every batch cost more in page faults than the work done in them
        self._workspace: dict[str, TensorDict] = {}

    @property
    def pending_steps(self) -> int:
        """Number of steps carried over, waiting for their episode to end."""
        return len(self.pending)

    def state_dict(self) -> dict:
        """The carried-over steps (plain tensors) and what they continue: with
        :meth:`load_state_dict`, what a checkpoint needs."""
        n = len(self.pending)
        steps = self.pending.storage.get(slice(0, n)) if n else None
        return {"steps": {} if steps is None else {k: v.clone() for k, v in steps.items()},
                "rows": self._pending_rows}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: steps with other entries than the carry-over's.
        """
        steps = state["steps"]
        if steps and set(steps) != set(STEP_DTYPES):
            raise ValueError(f"carried-over steps must have the entries {sorted(STEP_DTYPES)}, "
                             f"got {sorted(steps)}.")
        n = len(next(iter(steps.values()))) if steps else 0
        waiting = TensorDict(
            {k: steps[k] if steps else torch.empty(0, dtype=d) for k, d in STEP_DTYPES.items()},
            [n],
        )
        self._carry_over(waiting, rows=state["rows"])

    @staticmethod
    def _pending_buffer(capacity: int, device: torch.device | str = "cpu") -> ReplayBuffer:
        """An empty carry-over buffer of ``capacity`` steps on ``device``, its tensor storage
        allocated here (a lazy storage allocates on its first write, and logs it)."""
        # ordinary tensors even when grown inside forward's inference mode: a user's own
        # writes to the buffer, outside that mode, must stay possible
        with torch.inference_mode(False):
            storage = TensorDict(
                {key: torch.empty(capacity, dtype=dtype, device=device)
                 for key, dtype in STEP_DTYPES.items()},
                [capacity],
                device=device,
            )
            buffer = ReplayBuffer(storage=TensorStorage(storage, device=device), batch_size=1)
        buffer.empty()  # a storage built on given tensors counts them as written
        return buffer

    def _scratch(self, name: str, n: int, dtypes: dict, device: torch.device) -> TensorDict:
        """``n`` steps of the entries ``dtypes`` in the workspace ``name`` (grown as needed)."""
        buffer = self._workspace.get(name)
        if (
            buffer is None
            or buffer.shape[0] < n
            or buffer.device != device
            or any(buffer.get(key).dtype != d for key, d in dtypes.items())
        ):
            size = 1 << max(n - 1, 0).bit_length()
            with torch.inference_mode(False):  # as the carry-over buffer (_pending_buffer)
                buffer = TensorDict(
                    {key: torch.empty(size, dtype=d, device=device) for key, d in dtypes.items()},
                    [size],
                    device=device,
                )
            self._workspace[name] = buffer
        return compat.unchecked_tensordict(  # buffer[:n], without TensorDict indexing's checks
            {key: value[:n] for key, value in buffer.items()},
            batch_size=torch.Size([n]),
            device=buffer.device,
        )


    def _check_layout(self, rows: int | None) -> None:
        """Refuses a batch of another layout than the one the carried-over steps continue:
        ``rows`` rows of consecutive steps, or (``None``) steps keyed by trajectory ids."""
        if not len(self.pending) or self._pending_rows == rows:
            return
        if self._pending_rows is None:
            theirs = "episodes keyed by trajectory ids"
        else:
            theirs = f"{self._pending_rows} rows"
            if rows is None:
                theirs += " of a batch without them"
        this = "trajectory ids" if rows is None else f"{rows} rows of steps"
        raise ValueError(
            f"this batch has {this}, but the {len(self.pending)} carried-over steps continue "
            f"{theirs}: keep the layout of the batches of a run the same."
        )

    def add_rows(self, streams: TensorDict) -> Episodes | None:
        """:meth:`add_steps` for rows of consecutive steps (no trajectory ids).

        The carried-over steps hold their row as ``"traj"``. The episodes are numbered row by
        row, then in time order: counts of done flags give every step its episode, so there is
        no id table, no sort of the batch and no join of the carried-over steps with it.
        """
        n_rows, n_time = streams.shape
        self._check_layout(n_rows)
        done = streams["done"]
        flat = flat_steps(streams)
        if self._pending_ends + int(done.sum()) < self.episodes_per_batch:
            # too few episodes end (each ends with one done step): the batch waits, appended
            rows = torch.arange(n_rows, device=done.device).repeat_interleave(n_time)
            self._carry_over(flat.set("traj", rows), append=True, rows=n_rows)
            return None
        pending = self.pending[:]
        if self._pending_ends:
            # batches appended while the update waited: their episodes are numbered from counts
            # of done flags along each row, so the rows' steps go in row-major time order
            pending = _take(pending, torch.sort(pending["traj"], stable=True).indices)
        episode, pending_episode, n_episodes, tails = _row_episodes(
            done, pending["traj"], pending["done"] if self._pending_ends else None
        )
        episode = episode.reshape(-1)
        # keys and returns first: the storage the pending view reads is rewritten below
        table_shape = self.table_shape
        n_pending = pending.shape[0]
        # the carried-over steps' keys, then the batch's, written in place into one buffer
        keys = self._scratch(
            "keys", n_pending + episode.numel(), {"key": key_dtype(table_shape, n_episodes)},
            done.device,
        )["key"]
        step_keys(pending["state"], pending["action"], pending_episode, table_shape,
                  n_episodes, out=keys[:n_pending])
        step_keys(flat["state"], flat["action"], episode, table_shape, n_episodes,
                  out=keys[n_pending:])
        returns = _row_returns(done, episode, flat["reward"], pending_episode, pending["reward"],
                               n_episodes, self.gamma)
        # what waits: the steps after the last done of their row (the batch's tail of the row,
        # and in a row with no done yet, its carried-over steps too)
        waiting = _take(flat, tails).set("traj", tails // n_time)
        row_rest = (pending_episode == n_episodes).nonzero().squeeze(1)
        if row_rest.numel():
            # in each row its carried-over steps first: the rows' steps stay in time order
            waiting = torch.cat([_take(pending, row_rest), waiting])
        self._carry_over(waiting, rows=n_rows)
        return Episodes(keys, returns, n_episodes)

    def add_steps(self, steps: TensorDict) -> Episodes | None:
        """Joins carried-over steps with new ones and stores the steps of unfinished episodes for
        later.

        Returns:
            The :class:`Episodes` finished: the key of every step and the return of every
            finished episode, the episodes numbered ``0, ..., n - 1`` in the
            order of their trajectory ids (steps of unfinished ones read ``n``: no episode), and
            the number ``n`` of finished episodes. ``None`` (everything waits) when fewer than
            ``episodes_per_batch`` episodes finished.
        """
        if self._pending_ends + int(steps["done"].sum()) < self.episodes_per_batch:
            # too few episodes end (each ends with one done step): everything waits, unjoined
            self._carry_over(steps, append=True)
            return None
        self._check_layout(None)
        if len(self.pending):
            n = len(self.pending) + steps.shape[0]
            joined = self._scratch("joined", n, STEP_DTYPES, steps["traj"].device)
            steps = torch.cat([self.pending[:], steps], out=joined)
        ended, slot = _trajectory_ends(steps)
        n_complete = int(ended.sum())
        if n_complete < self.episodes_per_batch:
            self._carry_over(steps)
            return None
        unfinished = ~ended.index_select(0, slot)
        self._carry_over(_take(steps, unfinished.nonzero().squeeze(1)))
        # the finished trajectories numbered 0, 1, ... in the order of their ids; the steps of
        # the others stay where they are, marked n_complete: no compaction of the finished ones
        episode = (torch.cumsum(ended, 0) - 1).index_select(0, slot)
        episode.masked_fill_(unfinished, n_complete)
        return self._keys_and_returns(steps, episode, n_complete)

    def _carry_over(
        self, waiting: TensorDict, *, append: bool = False, rows: int | None = None
    ) -> None:
        """Replaces the carried-over steps with ``waiting``, or appends ``waiting`` to them
        (left as they are on refusal); ``rows`` is the number of rows they continue, ``None``
        for steps keyed by trajectory ids."""
        kept = len(self.pending) if append else 0
        total = kept + waiting.shape[0]
        if total > self.max_pending_steps:
            raise RuntimeError(
                f"{total} steps of unfinished episodes exceed max_pending_steps="
                f"{self.max_pending_steps}: episodes this long need a step cap (TimeLimit) or a "
                "larger max_pending_steps."
            )
        device = waiting["state"].device
        if total > self.pending.storage.max_size or device != self.pending.storage.device:
            # a larger buffer, or one where the batches are (the steps join them there)
            grown = 1 << (max(total, self.pending.storage.max_size) - 1).bit_length()
            old = self.pending
            self.pending = self._pending_buffer(min(grown, self.max_pending_steps), device)
            if kept:
                self._store(old[:].to(device), 0)
        elif not append:
            self.pending.empty()
        if waiting.shape[0]:
            # written in the storage's dtypes (a float32 reward is kept as float64, exactly)
            self._store(waiting, kept)
        self._pending_ends = (self._pending_ends if append else 0) + int(waiting["done"].sum())
        self._pending_rows = rows

    def _store(self, steps: TensorDict, start: int) -> None:
        """Writes ``steps`` to the carry-over buffer after its first ``start`` steps, as its
        ``extend`` would (the buffer's length, then its writer's cursor, move past them) but as
        one slice of its tensor storage: ``extend`` writes through an index tensor, several
        times slower."""
        end = start + steps.shape[0]
        self.pending.storage.set(slice(start, end), steps)
        compat.set_writer_cursor(self.pending.writer, end % self.pending.storage.max_size)

    def whole_rows(self, streams: TensorDict) -> Episodes:
        """The episodes of rows of steps that all end in them (a logged dataset); nothing is
        carried over.

        Raises:
            ValueError: if some row's last steps have no done step after them.
        """
        done = streams["done"]
        no_rows = torch.zeros(0, dtype=torch.long, device=done.device)
        episode, _, n_episodes, tails = _row_episodes(done, no_rows, None)
        if tails.numel():
            raise ValueError(
                f"update_from_episodes needs complete episodes; the last {tails.numel()} "
                "steps of some rows have no done step after them."
            )
        return self._keys_and_returns(flat_steps(streams), episode.reshape(-1), n_episodes)

    def whole_steps(self, steps: TensorDict) -> Episodes:
        """:meth:`whole_rows` for steps keyed by trajectory ids, every trajectory ended."""
        ended, slot = _trajectory_ends(steps)
        unfinished = ~ended[slot]
        if unfinished.any():
            raise ValueError(
                f"update_from_episodes needs complete episodes; {int(unfinished.sum())} steps "
                f"belong to episodes with no done step (trajectory ids "
                f"{torch.unique(steps['traj'][unfinished])[:5].tolist()}...)."
            )
        # every trajectory ended: number them 0, 1, ... in the order of their ids
        episode = (torch.cumsum(ended, 0) - 1)[slot]
        return self._keys_and_returns(steps, episode, int(ended.sum()))

    def _keys_and_returns(
        self, steps: TensorDict, episode: torch.Tensor, n_episodes: int
    ) -> Episodes:
        """The episodes of steps in time order with their episode index."""
        keys = step_keys(steps["state"], steps["action"], episode, self.table_shape, n_episodes)
        returns = episode_returns(episode, steps["reward"], n_episodes, self.gamma)
        return Episodes(keys, returns, n_episodes)

def _trajectory_ends(steps: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """Which trajectories of ``steps`` end there, in a table in the order of their ids.

    The table has a slot per id from the lowest to the highest when the ids are that dense (the
    collector's trajectory ids count up: no sort needed), else one per distinct id (one sort).
    Slots of ids absent from ``steps`` read ``False``.

    Returns:
        ``ended`` (``[n_slots]``) and ``slot`` (``[M]``, each step's slot).
    """
    traj = steps["traj"]
    lowest, highest = (int(x) for x in torch.aminmax(traj)) if traj.numel() else (0, 0)
    if highest - lowest < 2 * traj.numel():
        slot, n_slots = traj - lowest, highest - lowest + 1
    else:
        ids, slot = torch.unique(traj, return_inverse=True)
        n_slots = ids.numel()
    ended = torch.zeros(n_slots, dtype=torch.bool, device=traj.device)
    return ended.index_fill_(0, slot[steps["done"]], True), slot


def _row_returns(
    done: torch.Tensor,
    episode: torch.Tensor,
    reward: torch.Tensor,
    pending_episode: torch.Tensor,
    pending_reward: torch.Tensor,
    n_episodes: int,
    gamma: float,
) -> torch.Tensor:
    """:func:`~erpo_torchrl.objectives.replicator.episode_returns` of rows of consecutive steps: the carried-over steps (in
    row-major time order) then the batch's ``[R, T]`` rows, which come after them in time.

    In the batch, a step's time index comes from the layout (steps since the last done before
    it in its row, plus the episode's carried-over steps), not from a sort of the episodes.
    """
    n_time = done.shape[1]
    episode, reward = episode.reshape(-1), reward.reshape(-1)
    rewarded = (reward != 0).nonzero().squeeze(1)
    ep = episode[rewarded]
    done_at = done.reshape(-1).nonzero().squeeze(1)
    # the last done before each rewarded step, if in the same row, ends the episode before it
    before = torch.searchsorted(done_at, rewarded) - 1
    last = torch.where(before >= 0, done_at[before.clamp_min(0)], -1) if done_at.numel() \
        else torch.full_like(rewarded, -1)
    row_start = rewarded - rewarded % n_time
    t = rewarded - torch.where(last >= row_start, last + 1, row_start)
    rewarded_reward = reward[rewarded]
    if pending_episode.numel():
        if rewarded.numel():
            carried = torch.bincount(pending_episode, minlength=n_episodes + 1)
            t = t + carried[ep]  # zero but for a row's first episode of the batch
        at = (pending_reward != 0).nonzero().squeeze(1)
        if at.numel():  # none where rewards come only with the end of an episode
            # the carried-over contributions first, as in time
            t = torch.cat([ranks_in_episodes(pending_episode, at, n_episodes), t])
            ep = torch.cat([pending_episode[at], ep])
            rewarded_reward = torch.cat([pending_reward[at], rewarded_reward.double()])
    return discounted_returns(ep, rewarded_reward, t, n_episodes, gamma)


def _row_episodes(
    done: torch.Tensor, pending_rows: torch.Tensor, pending_done: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, int, torch.Tensor]:
    """The episode of every step of rows of consecutive steps, numbered row by row in time order.

    Args:
        done: ``[R, T]`` done flags of the batch.
        pending_rows: ``[P]`` rows of the steps carried over from earlier batches, which come
            before the batch in their rows; in time order within each row (and in row-major
            order if some of their done flags are set).
        pending_done: ``[P]`` their done flags, or ``None`` when none is set.

    Returns:
        ``[R, T]`` and ``[P]`` episode indices, the number ``n`` of finished episodes (steps
        after the last done of their row read ``n``: no finished episode), and the flat indices
        (``r * T + t``, row-major) of the batch's steps after the last done of their row.
    """
    # int32 counts where they fit: half the memory traffic of int64
    small = done.numel() + pending_rows.numel() <= torch.iinfo(torch.int32).max
    # done flags before each step in its row: the row's episode the step belongs to
    before = torch.cumsum(done, -1, dtype=torch.int32 if small else torch.int64)
    n_batch = before[:, -1].clone()
    before.sub_(done.view(torch.uint8))  # a bool tensor takes no part in a subtraction
    if pending_done is None:
        n_pending = torch.zeros_like(n_batch)
        pending_before = torch.zeros_like(pending_rows)
    else:
        flags = pending_done.to(n_batch.dtype)
        n_pending = torch.zeros_like(n_batch).index_add_(0, pending_rows, flags)
        rows_before = torch.cumsum(n_pending, 0) - n_pending
        pending_before = torch.cumsum(flags, 0) - flags - rows_before[pending_rows]
    n_ends = n_pending + n_batch
    n = int(n_ends.sum())
    # number of each row's first episode (in the counts' dtype: a wider one would have every
    # step's count converted to it)
    first = torch.cumsum(n_ends, 0, dtype=n_ends.dtype) - n_ends
    # a row's count of earlier done flags reaches its total just after its last done: the rows'
    # unfinished tails, found by a search per row instead of a pass over every step
    tails = _row_suffixes(torch.searchsorted(before, n_batch.unsqueeze(-1)).squeeze(-1),
                          done.shape[1])
    episode = before.add_((first + n_pending).unsqueeze(-1))
    episode.view(-1).index_fill_(0, tails, n)
    pending_episode = pending_before + first[pending_rows]
    pending_episode.masked_fill_(pending_before >= n_ends[pending_rows], n)
    return episode, pending_episode, n, tails


def _row_suffixes(start: torch.Tensor, n_time: int) -> torch.Tensor:
    """The flat indices ``r * n_time + t`` of the steps ``t >= start[r]`` of every row,
    row-major."""
    lengths = n_time - start
    total = int(lengths.sum())
    # each suffix's first flat index less the suffixes before it, over its length, plus a count
    shift = torch.arange(start.numel(), device=start.device) * n_time + start
    shift -= torch.cumsum(lengths, 0) - lengths
    return torch.repeat_interleave(shift, lengths, output_size=total) + torch.arange(
        total, device=start.device
    )


def per_step(value: torch.Tensor, lead: torch.Size, reduce) -> torch.Tensor:
    """One value per step of a ``lead``-shaped batch from an entry of shape ``lead + (...)``: a
    view when the entry holds one value per step, else ``reduce`` over its trailing dims."""
    value = value.reshape(*lead, -1)
    return value[..., 0] if value.shape[-1] == 1 else reduce(value, -1)


def _take(steps: TensorDict, index: torch.Tensor) -> TensorDict:
    """The steps at ``index`` (an index select per entry: cheaper than indexing by a mask)."""
    return compat.unchecked_tensordict(
        {key: value.index_select(0, index) for key, value in steps.items()},
        batch_size=torch.Size([index.numel()]),
        device=steps.device,
    )


def flat_steps(steps: TensorDict) -> TensorDict:
    """``[R, T]`` steps as ``[R * T]``, row-major (views): TensorDict.reshape, without its
    checks of every entry."""
    return compat.unchecked_tensordict(
        {key: value.reshape(-1) for key, value in steps.items()},
        batch_size=torch.Size([steps.numel()]),
        device=steps.device,
    )
