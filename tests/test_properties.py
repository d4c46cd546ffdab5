"""Property tests of the update and of the episode assembly, over thousands of random batches
(hypothesis): the invariants the docs state, for any input the functions accept."""

from collections import Counter

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from erpo_torchrl.objectives.episodes import EpisodeAssembler
from erpo_torchrl.objectives.replicator import replicator_update, replicator_update_reference

# fitness values the update must survive: zero, tiny, subnormal, huge
EXTREME = st.sampled_from([0.0, 1e-30, 5e-324, 1.0, 3.5, 1e308])
# the same without subnormals (in the drawn floats too): the fast path's float sums of those
# round their ratios away (a mean of 5e-324 over two episodes is 0), where the paper's reading
# takes exact means
NORMAL = st.sampled_from([0.0, 1e-30, 1e-300, 1.0, 3.5, 1e308])
MANY = settings(max_examples=1_500, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@st.composite
def batches(draw, extreme=EXTREME):
    """A table and a batch of steps of episodes, some unfinished (the no-episode index)."""
    n_states, n_actions = draw(st.integers(1, 7)), draw(st.integers(1, 5))
    n_episodes, n_steps = draw(st.integers(1, 6)), draw(st.integers(0, 40))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n_states, n_actions, generator=g, dtype=torch.float64) * 3
    pi = torch.softmax(logits, -1)
    if draw(st.booleans()):  # some entries exactly zero (rows keep a positive entry)
        zero = torch.rand(n_states, n_actions, generator=g) < 0.3
        zero[:, 0] = False
        pi = torch.where(zero, 0.0, pi)
        pi = pi / pi.sum(-1, keepdim=True)
    states = torch.randint(n_states, (n_steps,), generator=g)
    actions = torch.randint(n_actions, (n_steps,), generator=g)
    episodes = torch.randint(n_episodes + 1, (n_steps,), generator=g)  # n_episodes: unfinished
    plain = st.floats(0, 1e6, allow_subnormal=extreme is EXTREME)
    fitness = torch.tensor(draw(st.lists(st.one_of(extreme, plain), min_size=n_episodes,
                                         max_size=n_episodes)), dtype=torch.float64)
    options = {
        "alpha": draw(st.floats(0.05, 20)),
        "counting": draw(st.sampled_from(["unique", "occurrence"])),
        "alpha_scope": draw(st.sampled_from(["informative", "visited"])),
        "min_prob": draw(st.sampled_from([0.0, 1e-3, 0.9 / n_actions / 2])),
    }
    return pi, states, actions, episodes, fitness, options


@MANY
@given(batches())
def test_rows_stay_distributions_with_no_nan_and_the_floor_where_documented(batch):
    pi, states, actions, episodes, fitness, options = batch
    new, n_updated = replicator_update(pi, states, actions, episodes, fitness, **options)
    assert new.shape == pi.shape and new.dtype == pi.dtype
    assert torch.isfinite(new).all() and (new >= 0).all()
    torch.testing.assert_close(new.sum(-1), torch.ones(pi.shape[0], dtype=pi.dtype))
    changed = (new != pi).any(-1)
    assert 0 <= n_updated <= int(changed.numel() * pi.shape[1])
    # rows no finished episode visits are left exactly as they were
    visited = torch.zeros(pi.shape[0], dtype=torch.bool)
    visited[states[episodes < fitness.numel()]] = True
    assert torch.equal(new[~visited], pi[~visited])
    # min_prob: every entry of an updated row at least the floor, once renormalised
    min_prob = options["min_prob"]
    if min_prob > 0 and changed.any():
        floor = min_prob / (1 + pi.shape[1] * min_prob)
        assert (new[changed] >= floor * (1 - 1e-9)).all()


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(batches(extreme=NORMAL))
def test_the_fast_update_equals_the_paper_reading(batch):
    pi, states, actions, episodes, fitness, options = batch
    fast, n_fast = replicator_update(pi, states, actions, episodes, fitness, **options)
    ref, n_ref = replicator_update_reference(pi, states, actions, episodes, fitness, **options)
    torch.testing.assert_close(fast, ref, rtol=1e-9, atol=1e-12)
    assert n_fast == n_ref


def _episodes_of(result, table_shape) -> Counter:
    """The finished episodes of an assembly, each as (its multiset of (s, a), its return)."""
    if result is None:
        return Counter()
    n_states, n_actions = table_shape
    a_bits, s_bits = (n_actions - 1).bit_length(), (n_states - 1).bit_length()
    keys = result.keys.long()
    episode = keys >> (s_bits + a_bits)
    pairs = [[] for _ in range(result.n_episodes)]
    for e, k in zip(episode.tolist(), (keys & ((1 << (s_bits + a_bits)) - 1)).tolist()):
        if e < result.n_episodes:
            pairs[e].append(k)
    return Counter((tuple(sorted(p)), round(float(r), 9))
                   for p, r in zip(pairs, result.returns.tolist()))


@settings(max_examples=1_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.integers(1, 5), steps=st.integers(2, 30), cut=st.floats(0.05, 0.95),
       seed=st.integers(0, 2**31 - 1), p_done=st.floats(0.05, 0.6))
def test_a_batch_split_in_two_with_the_carry_over_equals_the_whole(rows, steps, cut, seed,
                                                                   p_done):
    """Every episode that ends in a batch ends in one of its two halves, with the same steps
    and return: the carry-over joins the halves (episodes_per_batch=1: nothing waits longer)."""
    g = torch.Generator().manual_seed(seed)
    table_shape = (6, 3)
    stream = TensorDict({
        "state": torch.randint(6, (rows, steps), generator=g),
        "action": torch.randint(3, (rows, steps), generator=g),
        "reward": torch.randint(0, 3, (rows, steps), generator=g).double(),
        "done": torch.rand(rows, steps, generator=g) < p_done,
    }, [rows, steps])
    make = lambda: EpisodeAssembler(table_shape=table_shape, gamma=0.9,  # noqa: E731
                                    episodes_per_batch=1, max_pending_steps=10_000)
    whole = _episodes_of(make().add_rows(stream.clone()), table_shape)
    split, at = make(), max(1, min(steps - 1, int(steps * cut)))
    halves = _episodes_of(split.add_rows(stream[:, :at].clone()), table_shape)
    halves += _episodes_of(split.add_rows(stream[:, at:].clone()), table_shape)
    assert halves == whole
    # what waits at the end: the steps after the last done of each row (all of a row with none)
    done = stream["done"]
    last_done = torch.where(done, torch.arange(steps), -1).max(1).values
    assert split.pending_steps == int((steps - 1 - last_done).sum())


@pytest.mark.parametrize(("bad", "message"), [
    ({"states": torch.tensor([0, 9])}, r"states must lie in \[0, 3\), got values in \[0, 9\]"),
    ({"actions": torch.tensor([-1, 0])}, r"actions must lie in \[0, 2\)"),
    ({"episodes": torch.tensor([0, 5])}, r"episodes must lie in \[0, 3\)"),
    ({"states": torch.tensor([0.0, 1.0])}, "states must be integer indices, got torch.float32"),
    ({"fitness": torch.tensor([1.0, -1.0])}, "fitness must be finite and non-negative"),
    ({"fitness": torch.tensor([1.0, float("nan")])}, "fitness must be finite and non-negative"),
    ({"states": torch.tensor([0])}, "states, actions and episodes must be .M. tensors of one"),
])
def test_bad_update_inputs_are_refused_naming_them(bad, message):
    args = {"pi": torch.full((3, 2), 0.5), "states": torch.tensor([0, 1]),
            "actions": torch.tensor([1, 0]), "episodes": torch.tensor([0, 1]),
            "fitness": torch.tensor([1.0, 2.0])}
    args.update(bad)
    with pytest.raises(ValueError, match=message):
        replicator_update(**args, alpha=2.0)
    # float32 fitness is accepted: read as float64
    new, _ = replicator_update(torch.full((3, 2), 0.5), torch.tensor([0, 1]),
                               torch.tensor([1, 0]), torch.tensor([0, 1]),
                               torch.tensor([1.0, 2.0], dtype=torch.float32), alpha=2.0)
    assert torch.isfinite(new).all()
