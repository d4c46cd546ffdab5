"""The benchmark's pipeline on the quick profile: results.jsonl, resuming, failed cells, the
report and its figures (nothing about timing)."""

import dataclasses
import json

import pytest

from erpo_torchrl.benchmark import cells as cells_module
from erpo_torchrl.benchmark.cells import make_cells, read_results, run_cells
from erpo_torchrl.benchmark.paper import paper_cell
from erpo_torchrl.benchmark.report import summary_lines, write_report
from erpo_torchrl.cli import main as erpo_main


def test_cells_resume_record_failures_and_make_the_report(tmp_path, monkeypatch, capsys):
    cells = make_cells("quick", families=["FrozenLake"], levels=[1],
                       algos=["erpo", "qlearning-b", "ppo"], seeds=[0])
    assert [c.key for c in cells] == ["quick/FrozenLake/L1/erpo/seed0",
                                      "quick/FrozenLake/L1/qlearning-b/seed0",
                                      "quick/FrozenLake/L1/ppo/seed0"]
    # a crashed cell is recorded with its error, the others run
    train = cells_module._train

    def crash_ppo(cell):
        if cell.algo == "ppo":
            raise RuntimeError("a planted failure")
        return train(cell)

    monkeypatch.setattr(cells_module, "_train", crash_ppo)
    assert run_cells(cells, tmp_path, progress=False) == {"run": 3, "skipped": 0, "ok": 2,
                                                          "errors": 1}
    records = read_results(tmp_path / "results.jsonl")
    failed = [r for r in records if r["status"] == "error"]
    assert [r["key"] for r in failed] == ["quick/FrozenLake/L1/ppo/seed0"]
    assert failed[0]["error"] == "RuntimeError: a planted failure"
    assert "a planted failure" in (tmp_path / "logs" / "quick_FrozenLake_L1_ppo_seed0.log"
                                   ).read_text()
    ok = {r["algo"]: r for r in records if r["status"] == "ok"}
    for record in ok.values():  # erpo train --json's fields, the cell's, and the curve
        assert {"env", "frames", "frames_to_converge", "greedy_return", "optimal_return",
                "converged", "table_sha256", "wall_s", "family", "level", "profile", "budget",
                "version", "commit", "curve"} <= record.keys()
        curve = record["curve"]
        assert len(curve["frames"]) == len(curve["return"]) == len(curve["greedy_return"]) > 1
        assert curve["frames"] == sorted(curve["frames"]) and curve["frames"][-1] <= \
            record["frames"]
    assert ok["erpo"]["converged"] and ok["erpo"]["budget"] == 15_000
    # a converged cell stops once its greedy policy has stayed optimal for a quarter budget
    for algo in ("erpo", "qlearning-b"):
        record = ok[algo]
        assert record["stopped_by"] == "stable at the optimum", algo
        assert record["stable_frames"] == 3_750 and record["frames"] < record["budget"]
        assert record["frames"] - record["frames_to_converge"] >= 3_750
    # resuming: done cells are skipped, the failed one runs again
    monkeypatch.setattr(cells_module, "_train", train)
    assert run_cells(cells, tmp_path, progress=False) == {"run": 1, "skipped": 2, "ok": 1,
                                                          "errors": 0}
    assert run_cells(cells, tmp_path, progress=False)["run"] == 0
    # a line cut short by a crash is skipped, and the next record starts on its own line
    with (tmp_path / "results.jsonl").open("a") as f:
        f.write('{"key": "cut sh')
    assert len(read_results(tmp_path / "results.jsonl")) == 4
    # the report: a table per family with the paper's numbers beside, ratios, figures
    assert erpo_main(["bench", "report", str(tmp_path)]) == 0
    report = (tmp_path / "report" / "report.md").read_text()
    assert "### FrozenLake" in report and "V*: L1 0.8429" in report
    steps, secs = paper_cell("FrozenLake", 1, "ppo")
    assert f"{steps}, {secs}" in report  # the paper's PPO beside ours
    assert "### Each algorithm against ERPO, measured in the same run" in report
    assert (tmp_path / "report" / "FrozenLake.png").stat().st_size > 0
    assert (tmp_path / "report" / "summary.png").stat().st_size > 0
    assert "a planted failure" not in report  # the failed cell ran again and counts


def test_a_paper_cell_starts_and_resumes_with_a_tiny_budget(tmp_path, capsys):
    cell = make_cells("paper", families=["Taxi"], levels=[2], algos=["erpo"], seeds=[0])[0]
    assert cell.budget == 400_000
    tiny = dataclasses.replace(cell, budget=3_000)
    assert run_cells([tiny], tmp_path, progress="lines")["ok"] == 1
    # the progress a log file gets: a line per cell, no carriage returns
    assert capsys.readouterr().err == ("erpo bench run: 1/1 cells, paper/Taxi/L2/erpo/seed0 "
                                       "ok, about 0 min left\n")
    assert run_cells([tiny], tmp_path, progress=False)["skipped"] == 1
    (record,) = read_results(tmp_path / "results.jsonl")
    assert record["profile"] == "paper" and record["frames"] == 3_000


def test_bad_benchmark_arguments_are_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"unknown profile 'nope'; the profiles: \['paper', "
                                         r"'quick', 'standard'\]"):
        make_cells("nope")
    with pytest.raises(ValueError, match="unknown family 'Mars'"):
        make_cells("quick", families=["Mars"])
    with pytest.raises(ValueError, match="jobs must be a positive integer, got 0"):
        run_cells([], tmp_path, jobs=0)
    with pytest.raises(ValueError, match="progress must be True, False or 'lines', got 'bar'"):
        run_cells([], tmp_path, progress="bar")
    assert erpo_main(["bench", "report", str(tmp_path / "empty")]) == 2
    assert "holds no finished cell" in capsys.readouterr().err
    assert erpo_main(["bench", "run", "--families", "Taxi", "--levels", "1", "--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[0] == "quick/Taxi/L1/erpo/seed0  15000 frames" and len(listed) == 16


def test_the_baselines_speed_benchmark_times_both_implementations(capsys):
    assert erpo_main(["bench", "baselines", "--algos", "a2c", "--scale", "0.02", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["algo"] == "a2c" and row["frames"] == 655
    assert row["torchrl_fps"] > 0 and row["sb3_fps"] > 0
    assert row["ratio"] == pytest.approx(row["torchrl_fps"] / row["sb3_fps"])


def test_bench_baselines_times_torchrl_beside_sb3_with_the_same_frames(capsys):
    from erpo_torchrl.cli import main

    assert main(["bench", "baselines", "--algos", "a2c", "--scale", "0.07", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["algo"] == "a2c" and row["frames"] == int(32_768 * 0.07)
    assert row["torchrl_fps"] > 0 and row["sb3_fps"] > 0
    assert row["ratio"] == pytest.approx(row["torchrl_fps"] / row["sb3_fps"])


def _record(algo, seed, frames_to_converge, *, frames=20_000, wall_s=10.0, budget=20_000):
    converged = frames_to_converge is not None
    return {"key": f"standard/FrozenLake/L1/{algo}/seed{seed}", "family": "FrozenLake",
            "level": 1, "algo": algo, "seed": seed, "profile": "standard", "commit": "abc",
            "status": "ok", "converged": converged, "frames_to_converge": frames_to_converge,
            "frames": frames, "wall_s": wall_s, "budget": budget, "optimal_return": 0.8429,
            "base_return": 0.0, "greedy_return": 0.8429 if converged else 0.0,
            "curve": {"frames": [0, frames], "return": [0.0, 0.5],
                      "greedy_return": [0.0, 0.8429 if converged else 0.0]}}


def test_the_summary_table_sets_erpo_beside_the_best_of_each_kind_and_fills_the_readme(
        tmp_path, capsys):
    records = [_record("erpo", 0, 1_000), _record("erpo", 1, 3_000),
               _record("ppo", 0, 8_000), _record("dqn", 0, None), _record("a2c", 0, 4_000),
               _record("a2c", 1, None), _record("qlearning-b", 0, 500, wall_s=1.0)]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    readme = tmp_path / "README.md"
    readme.write_text("# Title\n\nbefore\n<!-- benchmark summary: start -->\nold table\n"
                      "<!-- benchmark summary: end -->\nafter\n")
    assert erpo_main(["bench", "report", str(tmp_path), "--readme", str(readme)]) == 0
    summary = (tmp_path / "report" / "summary.md").read_text()
    # ppo converged on every seed (a2c on half): the best deep baseline, 8,000 over ERPO's
    # median 2,000 frames; seconds pro rata: 8,000/20,000 x 10 s over ERPO's median 1 s
    assert ("| FrozenLake | L1 | 0.8429 | 2,000 [1,000-3,000] (2/2) | ppo | 8,000 (1/1) | "
            "4.0 (4.0) | qlearning-b | 500 (1/1) | 0.2 (0.0) |") in summary
    text = readme.read_text()
    assert "old table" not in text and summary.strip() in text
    assert text.startswith("# Title\n\nbefore\n") and text.endswith("end -->\nafter\n")
    assert summary.strip() in (tmp_path / "report" / "report.md").read_text()
    readme.write_text("no markers\n")
    assert erpo_main(["bench", "report", str(tmp_path), "--readme", str(readme)]) == 2
    assert "has no <!-- benchmark summary: start -->" in capsys.readouterr().err


def test_the_summary_names_no_best_where_no_run_of_a_kind_converged():
    groups = {("FrozenLake", 1, "erpo"): [_record("erpo", 0, 1_000)],
              ("FrozenLake", 1, "ppo"): [_record("ppo", 0, None)],
              ("FrozenLake", 1, "dqn"): [_record("dqn", 0, None), _record("dqn", 1, None)],
              ("FrozenLake", 1, "qlearning"): [_record("qlearning", 0, 4_000)]}
    (row,) = [line for line in summary_lines(groups, ["FrozenLake"], [1])
              if line.startswith("| FrozenLake")]
    # not the first name of the kind: every deep run counts, and none converged
    assert "| none converged | > 20,000 (0/3) | > 20.0 | qlearning | 4,000 (1/1) |" in row

def test_the_whole_report_goes_into_a_results_page_with_its_figures_linked_from_there(
        tmp_path, capsys):
    records = [_record("erpo", 0, 1_000), _record("ppo", 0, 8_000)]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    doc = tmp_path / "docs" / "results.md"
    doc.parent.mkdir()
    doc.write_text("# Results\n\n## The run\n<!-- benchmark report: start -->\nstale\n"
                   "<!-- benchmark report: end -->\n\n## Next\n")
    assert erpo_main(["bench", "report", str(tmp_path), "--doc", str(doc)]) == 0
    text = doc.read_text()
    report = (tmp_path / "report" / "report.md").read_text()
    assert "stale" not in text and text.startswith("# Results\n\n## The run\n")
    assert text.endswith("<!-- benchmark report: end -->\n\n## Next\n")
    # the report's title is dropped, its headings go one level down, its tables are verbatim
    assert "# Benchmark report" not in text and "#### FrozenLake" in text
    table = [line for line in report.splitlines() if line.startswith("| erpo |")]
    assert table and all(line in text for line in table)
    # docs/results.md links the figures written in report/, one folder up
    assert "![FrozenLake](../report/FrozenLake.png)" in text
    assert "![summary](../report/summary.png)" in text
    doc.write_text("no markers\n")
    assert erpo_main(["bench", "report", str(tmp_path), "--doc", str(doc)]) == 2
    assert "has no <!-- benchmark report: start -->" in capsys.readouterr().err
