"""erpo sweep: variants and presets, baselines beside ERPO, worker processes, the summaries."""

import json

import pytest

from erpo_torchrl.cli import main
from erpo_torchrl.options import PRESETS
from erpo_torchrl.run import adapt
from erpo_torchrl.sweep import label, parse_variant, summarise, sweep


def test_a_preset_expands_to_its_options():
    assert parse_variant("preset=paper,alpha=2") == {**PRESETS["paper"], "alpha": 2.0}
    assert parse_variant("preset=episode") == {"credit": "episode"}
    assert parse_variant("") == {}
    assert parse_variant("preset=large") == {"exploration_states": "visited",
                                             "planner_ties": "table", "eval_interval": 100}
    with pytest.raises(ValueError, match="preset must be one of model, episode, paper, planner, "
                       "large, detours, got 'x'"):
        parse_variant("preset=x")


def result(env, variant, *, converged, ftc, greedy, base, low, wall=1.0):
    return {"env": env, "variant": variant, "converged": converged, "frames_to_converge": ftc,
            "greedy_return": greedy, "optimal_return": 1.0, "base_return": base,
            "min_greedy_return": low, "wall_s": wall}


def test_summaries_by_variant_and_by_level():
    results = [
        result("a", {}, converged=True, ftc=100, greedy=1.0, base=0.5, low=0.5),
        result("a", {}, converged=False, ftc=None, greedy=0.985, base=0.5, low=0.4, wall=3.0),
        result("b", {}, converged=True, ftc=300, greedy=0.995, base=1.0, low=0.99),
        result("a", {"algo": "qlearning"}, converged=False, ftc=None, greedy=0.5, base=0.5,
               low=0.5),
    ]
    rows = summarise(results)
    assert [r["variant"] for r in rows] == ["defaults", "algo=qlearning"]
    assert rows[0] == {
        "variant": "defaults", "runs": 3, "converged": 2, "within_2pct": 3, "below_base": 2,
        "median_frames_to_converge": 200, "max_frames_to_converge": 300, "median_wall_s": 1.0,
    }
    levels = summarise(results, by_level=True)
    assert [(r["env"], r["variant"], r["runs"]) for r in levels] == [
        ("a", "defaults", 2), ("b", "defaults", 1), ("a", "algo=qlearning", 1)]
    assert levels[0]["below_base"] == 1 and levels[0]["median_wall_s"] == 2.0
    assert label({"credit": "episode", "alpha": 1.0}) == "alpha=1.0, credit=episode"


def test_sweep_runs_variants_and_baselines_in_worker_processes():
    common = dict(seeds=[0, 1], variants=[{}, {"credit": "episode"}], run=adapt,
                  base={"total_frames": 3_000}, algos=["qlearning-b"])
    parallel = sweep(["erpo/FrozenLake-L1-v0"], jobs=2, **common)
    assert [(r["variant"], r["seed"]) for r in parallel] == [
        ({}, 0), ({}, 1), ({"credit": "episode"}, 0), ({"credit": "episode"}, 1),
        ({"algo": "qlearning-b"}, 0), ({"algo": "qlearning-b"}, 1)]
    assert parallel[4]["algo"] == "qlearning-b" and parallel[4]["frames"] >= 3_000
    assert all("policy" not in r for r in parallel)
    # the same runs in this process give the same tables' results
    serial = sweep(["erpo/FrozenLake-L1-v0"], jobs=1, **common)
    for a, b in zip(parallel, serial):
        assert (a["frames_to_converge"], a["greedy_return"]) == (b["frames_to_converge"],
                                                                b["greedy_return"])
    with pytest.raises(ValueError, match="jobs must be a positive integer, got 0"):
        sweep(["erpo/FrozenLake-L1-v0"], jobs=0, **common)


def test_sweep_command_prints_the_per_level_table(capsys):
    code = main(["sweep", "erpo/FrozenLake-L1-v0", "--seeds", "0", "--set", "total_frames=3000",
                 "--variant", "", "--variant", "preset=episode", "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert [row["variant"] for row in out["levels"]] == ["defaults", "credit=episode"]
    assert out["levels"][0]["env"] == "erpo/FrozenLake-L1-v0" and out["levels"][0]["runs"] == 1


def test_sweep_of_baselines_alone_with_no_erpo(capsys):
    code = main(["sweep", "erpo/FrozenLake-L1-v0", "--seeds", "0", "--no-erpo", "--algo", "rmax",
                 "--set", "total_frames=2000", "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert [run["algo"] for run in out["runs"]] == ["rmax"]
    assert [row["variant"] for row in out["levels"]] == ["algo=rmax"]
    # nothing to run, or a variant that would not run
    assert main(["sweep", "erpo/FrozenLake-L1-v0", "--no-erpo"]) == 2
    assert main(["sweep", "erpo/FrozenLake-L1-v0", "--no-erpo", "--algo", "rmax",
                 "--variant", "preset=planner"]) == 2
    assert "--no-erpo runs only the --algo baselines" in capsys.readouterr().err
