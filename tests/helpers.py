"""Builders of small collector-like batches for the tests."""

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
