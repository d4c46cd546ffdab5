"""What several test modules share: builders of small collector-like batches, checks of envs,
and a bound on a block that may hang."""

import faulthandler
from contextlib import contextmanager

import torch
from tensordict import TensorDict


def batch(states, actions, rewards, dones, traj_ids=None, truncated=None):
    """A flat batch of steps in the layout of a TorchRL collector (categorical encodings)."""
    n = len(states)
    done = torch.tensor(dones, dtype=torch.bool).unsqueeze(-1)
    trunc = (
        torch.zeros_like(done) if truncated is None
        else torch.tensor(truncated, dtype=torch.bool).unsqueeze(-1)
    )
    td = TensorDict(
        {
            "observation": torch.tensor(states),
            "action": torch.tensor(actions),
            "next": {
                "reward": torch.tensor(rewards, dtype=torch.float32).unsqueeze(-1),
                "done": done,
                "terminated": done & ~trunc,
                "truncated": trunc,
            },
        },
        [n],
    )
    if traj_ids is not None:
        td["collector", "traj_ids"] = torch.tensor(traj_ids)
    return td


def assert_model_matches_env(env_id):
    """Steps the real env of a deterministic level from every state with every action (its
    ``unwrapped.s`` set) and checks the tabular model: same next state, reward and end flag."""
    import gymnasium as gym

    from erpo_torchrl.envs import tabular_model

    model = tabular_model(env_id)
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    for s in range(model.n_states):
        for a in range(model.n_actions):
            env.s = s
            s_next, reward, terminated, truncated, _ = env.step(a)
            assert model.transitions[s, a, s_next] == 1.0
            assert model.rewards[s, a, s_next] == reward
            assert bool(model.terminated[s, a, s_next]) == terminated
            assert not truncated


def write_layout(tmp_path, text):
    """A layout file ``layout.txt`` holding ``text``, under ``tmp_path``."""
    path = tmp_path / "layout.txt"
    path.write_text(text)
    return path


def step_every_pair(env, states, *, put):
    """``(next_state, reward, terminated)`` of every ``(s, a)`` for ``s`` in ``states``,
    stepping the real env after ``put(env, s)`` has put it in ``s`` (the cap must not end it)."""
    env.reset(seed=0)
    out = {}
    for s in states:
        for a in range(env.action_space.n):
            put(env, s)
            s_next, reward, terminated, truncated, _ = env.step(a)
            assert not truncated
            out[s, a] = (s_next, reward, terminated)
    return out


def assert_gymnasium_check_env_passes(env, **kwargs):
    """gymnasium's ``check_env`` on ``env`` with nothing to report: it raises on an error of the
    API and only warns (``WARN: ...``) on the rest (an observation outside its space, a reward
    that is not a number, ...), so a pass is no exception and no warning."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **kwargs)
    assert [str(w.message) for w in caught] == []


def assert_torchrl_check_env_specs_passes(env, steps=3, **kwargs):
    """TorchRL's ``check_env_specs`` on ``env`` (it raises where a rollout's keys, shapes or dtypes
    differ from the specs), then what it claims checked here too: a random rollout of ``steps``
    steps has the env's batch size, and every step's observations, reward and done flags lie in
    their specs."""
    from torchrl.envs.utils import check_env_specs

    check_env_specs(env, **kwargs)
    rollout = env.rollout(steps, break_when_any_done=False)
    assert rollout.batch_size == (*env.batch_size, steps)
    for t in range(steps):
        step = rollout[(slice(None),) * len(env.batch_size) + (t,)]["next"]
        for spec in (env.full_observation_spec, env.full_reward_spec, env.full_done_spec):
            assert spec.is_in(step.select(*spec.keys(True, True))), (t, step)


@contextmanager
def bounded(seconds):
    """Ends the test process with every thread's traceback if the block hangs."""
    faulthandler.dump_traceback_later(seconds, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
