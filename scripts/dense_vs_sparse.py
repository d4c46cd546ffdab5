"""Value iteration and exact evaluation of the uniform policy on a few shipped levels, through the
dense [S, A, S] backups and through the successor lists, side by side in one process: where the
dense backups are the faster ones (models of at most DENSE_BACKUP_MAX_STATES states use them).

    OMP_NUM_THREADS=1 python scripts/dense_vs_sparse.py
"""

import time

import torch

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.envs import tabular_model
from erpo_torchrl.tabular import evaluate_policy, value_iteration
from erpo_torchrl.tabular import model as model_module

LEVELS = ("erpo/CliffWalking-L1-v0", "erpo/FrozenLake-L1-v0", "erpo/FrozenLakeSlippery-L1-v0",
          "erpo/WallsLava-L1-v0", "erpo/Taxi-L1-v0")


def _best_ms(function, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def main() -> None:
    torch.set_num_threads(1)
    print("level | states | VI dense / sparse ms | uniform evaluation dense / sparse ms")
    for env_id in LEVELS:
        cells = []
        for limit in (10**9, 0):  # every model dense, then none
            model_module.DENSE_BACKUP_MAX_STATES = limit
            model = tabular_model(env_id)
            model.__dict__.pop("_derived_cache", None)  # the other path's cached backups
            uniform = torch.full((model.n_states, model.n_actions), 1.0 / model.n_actions,
                                 dtype=torch.float64)
            value_iteration(model)  # builds the cached tensors
            cells.append((_best_ms(lambda: value_iteration(model)),
                          _best_ms(lambda: evaluate_policy(model, uniform))))
        (vi_d, ev_d), (vi_s, ev_s) = cells
        print(f"{env_id} | {model.n_states} | {vi_d:.2f} / {vi_s:.2f} | {ev_d:.2f} / {ev_s:.2f}")


if __name__ == "__main__":
    main()
