"""RunResult: the one result of ERPO and of every baseline, read as the dict it stands for."""

import json

import pytest
import torch

from erpo_torchrl.run_result import RunResult

FIELDS = ("env", "algo", "seed", "frames", "frames_to_converge", "wall_s", "final_return",
          "greedy_return", "optimal_return", "base_return", "converged", "min_greedy_return",
          "table_sha256", "updates", "stopped_by", "gamma", "max_steps", "backend", "config")


def _result(**changes) -> RunResult:
    fields = dict(env="erpo/FrozenLake-L1-v0", algo="erpo", seed=0, frames=300,
                  frames_to_converge=None, wall_s=0.5, final_return=0.1, greedy_return=0.2,
                  optimal_return=0.8, base_return=0.0, converged=False, min_greedy_return=0.0,
                  table_sha256="0" * 64, updates=1, stopped_by="frame budget", gamma=0.99,
                  max_steps=200, backend="tabular", config={"w": 0.3},
                  policy=torch.zeros(2, 2))
    return RunResult(**{**fields, **changes})


def test_the_dict_has_the_fields_in_order_and_the_optional_keys_only_where_set():
    assert list(_result().to_dict()) == [*FIELDS, "policy"]
    full = _result(evaluation="monte-carlo", estimates={"final_return_stderr": 0.01},
                   curve={"frames": [0]}, initial_policy=torch.ones(2, 2), pretrain_frames=0,
                   extra={"acting_return": 0.5})
    assert list(full.to_dict()) == ["final_return_stderr", "evaluation", *FIELDS, "curve",
                                    "policy", "initial_policy", "pretrain_frames",
                                    "acting_return"]


def test_it_reads_as_its_dict():
    result = _result(curve={"frames": [0]})
    as_dict = result.to_dict()
    assert result["frames"] == 300 and result.get("curve") == {"frames": [0]}
    assert "curve" in result and "initial_policy" not in result
    assert result.get("initial_policy", "absent") == "absent"
    assert list(result.keys()) == list(as_dict) and len(result) == len(as_dict)
    assert {**result}.keys() == as_dict.keys()
    with pytest.raises(KeyError):
        result["pretrain_frames"]
    printed = {k: v for k, v in result.items() if k != "policy"}
    assert json.loads(json.dumps(printed))["env"] == "erpo/FrozenLake-L1-v0"


def test_adapt_and_a_baseline_give_the_same_fields():
    from erpo_torchrl.baselines import train_baseline
    from erpo_torchrl.options import ERPOConfig
    from erpo_torchrl.run import adapt

    erpo = adapt("erpo/FrozenLake-L1-v0", config=ERPOConfig(total_frames=600))
    baseline = train_baseline("erpo/FrozenLake-L1-v0", "qlearning",
                              hparams={"total_frames": 1024})
    assert list(erpo) == ["evaluation", *FIELDS, "curve", "policy"]
    assert list(baseline) == [*FIELDS, "curve", "policy", "initial_policy"]
    assert isinstance(erpo, dict) and isinstance(baseline, dict)  # json.dumps takes them
