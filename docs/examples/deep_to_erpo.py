"""Deep to tabular and back: PPO trained on the old env, adapted by ERPO to the changed one,
distilled into a deep actor again; every stage evaluated exactly against V*.

    python docs/examples/deep_to_erpo.py            # prints one JSON line per stage

1. ``ppo``: TorchRL's PPO trains an MLP actor on erpo/FrozenLake-L0-v0 (the old lake).
2. ``tabulate``: the actor's probabilities at every state are the base policy, evaluated on the
   changed lake erpo/FrozenLake-L2-v0, where it walks into the new holes.
3. ``erpo``: ERPO adapts that table to the changed lake.
4. ``distil``: a fresh MLP actor is fitted to the adapted table (behaviour cloning), and is a
   deep policy again, which TorchRL's PPO could go on training.
"""

from __future__ import annotations

import json
import os

import torch

from erpo_torchrl.baselines.common import actor_table, make_actor_critic
from erpo_torchrl.baselines.ppo import train_ppo
from erpo_torchrl.baselines.ppo_bc import behaviour_clone
from erpo_torchrl.builders import make_env_for
from erpo_torchrl.envs import tabular_model
from erpo_torchrl.modules import policy_table
from erpo_torchrl.run import adapt
from erpo_torchrl.tabular import evaluate_policy, greedy_policy, value_iteration
from erpo_torchrl.trainers import is_converged

OLD, NEW = "erpo/FrozenLake-L0-v0", "erpo/FrozenLake-L2-v0"
PPO_FRAMES = int(os.environ.get("PPO_FRAMES", 100_000))


def report(stage: str, env_id: str, table: torch.Tensor, **extra) -> dict:
    """One stage's exact returns on ``env_id``, as a JSON line."""
    model = tabular_model(env_id)
    optimal = value_iteration(model).optimal_return
    greedy = evaluate_policy(model, greedy_policy(table.double()))
    line = {"stage": stage, "env": env_id, "return": evaluate_policy(model, table),
            "greedy_return": greedy, "optimal_return": optimal,
            "converged": is_converged(greedy, optimal), **extra}
    print(json.dumps(line), flush=True)
    return line


def main() -> list[dict]:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    lines = []
    # 1. a deep policy trained on the old env
    _, actor, _ = train_ppo(OLD, seed=0, hparams={"total_frames": PPO_FRAMES})
    n_states, n_actions = tabular_model(OLD).n_states, tabular_model(OLD).n_actions
    pi_star = policy_table(actor, n_states=n_states, n_actions=n_actions)
    lines.append(report("ppo", OLD, pi_star))
    # 2. the same policy on the changed env
    lines.append(report("tabulate", NEW, pi_star))
    # 3. ERPO adapts the table
    result = adapt(NEW, pi_star=pi_star)
    adapted = result["policy"].training_policy().detach()
    lines.append(report("erpo", NEW, adapted, frames_to_converge=result["frames_to_converge"]))
    # 4. back to a deep actor: a fresh MLP fitted to the adapted table's greedy policy
    student, _ = make_actor_critic(make_env_for(NEW), hidden=[64, 64])
    target = greedy_policy(adapted.double()).float()
    loss = behaviour_clone(student, target, steps=2_000, learning_rate=1e-2)
    lines.append(report("distil", NEW, actor_table(student, n_states), cross_entropy=loss))
    return lines


if __name__ == "__main__":
    main()
