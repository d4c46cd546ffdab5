"""ERPO with TorchRL's trainer configs (Hydra), in the style of TorchRL's sota trainers.

    python trainers/erpo/train.py env=erpo_frozenlake env.level=2 trainer.total_frames=200000
    python trainers/erpo/train.py --help

Builds the run exactly as ``erpo train`` does (one code path: ``erpo_torchrl.run.build_run``),
logs its result (the same fields as ``erpo train --json``) and writes it to ``result.json`` in
the run's directory. See docs/configs.md.
"""

import json
import logging
import time

import hydra
import torch

# registers ERPO's configs (trainer: erpo, loss: erpo, model: tabular_policy, env: erpo_*)
# beside TorchRL's (trainer: ppo, dqn, a2c, ...)
import erpo_torchrl.trainers.configs  # noqa: F401

log = logging.getLogger("erpo.train")


@hydra.main(config_path="config", config_name="config", version_base="1.3")
def main(cfg) -> None:
    # TorchRL logs every storage allocation at INFO; keep the log to the run's results
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    if cfg.get("num_threads") is not None:
        torch.set_num_threads(cfg.num_threads)
    trainer = hydra.utils.instantiate(cfg.trainer)
    run = trainer.erpo_run
    log.info("%s, seed %d, %s backend: %s", run.env_id, run.seed, run.backend, run.config)
    start = time.perf_counter()
    trainer.train()
    result = run.result(wall_s=time.perf_counter() - start)
    result.pop("policy")
    if result["optimal_return"] is not None:
        ftc = result["frames_to_converge"]
        log.info(
            "%s: greedy return %.4f, optimal V* %.4f, base policy %.4f, training policy %.4f; "
            "frames to converge %s",
            "converged" if result["converged"] else "NOT converged",
            result["greedy_return"],
            result["optimal_return"],
            result["base_return"],
            result["final_return"],
            ftc if ftc is not None else "never",
        )
    log.info(
        "frames %d, %d updates, stopped by the %s, %.1f s",
        result["frames"],
        result["updates"],
        result["stopped_by"],
        result["wall_s"],
    )
    log.info("result: %s", json.dumps(result))
    with open("result.json", "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
