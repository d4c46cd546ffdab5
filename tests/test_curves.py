"""The figures' data: ``curve.png`` (:func:`draw_learning_curve`) and the benchmark report's
family figures plot the greedy policy on a log frame axis with its gap to V* below."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from erpo_torchrl.benchmark.report import family_figure, write_report  # noqa: E402
from erpo_torchrl.trainers.curves import (  # noqa: E402
    draw_learning_curve,
    gap_percent,
    plot_learning_curve,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# CliffWalking-L1 in docs/benchmark/results.jsonl: a cost-based level
V_STAR, BASE = -13.994164535871148, -3366.890003703565


def _cost_history():
    greedy = [BASE, -500.0, V_STAR * 1.03, V_STAR * 1.001, V_STAR]
    training = [BASE, -900.0, -40.0, V_STAR * 1.03, V_STAR * 1.005]
    return [{"frames": f, "return": r, "greedy_return": g}
            for f, r, g in zip([0, 300, 3_000, 30_000, 300_000], training, greedy)]


def _line(ax, label):
    (line,) = [ln for ln in ax.get_lines() if ln.get_label() == label]
    return np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)


def test_gap_percent_is_of_abs_v_star_and_tells_3_from_0_1_percent():
    assert gap_percent([V_STAR * 1.03, V_STAR * 1.001, V_STAR], V_STAR) == pytest.approx(
        [3.0, 0.1, 0.0], abs=1e-9)
    assert gap_percent([0.4, 0.8], 0.8) == pytest.approx([50.0, 0.0])
    assert gap_percent([-1.0], 0.0, base_return=-2.0) == pytest.approx([50.0])  # V* = 0


def test_the_learning_curve_plots_both_policies_and_their_gap_on_log_axes(tmp_path):
    history = _cost_history()
    fig, data = plot_learning_curve(history, optimal_return=V_STAR, base_return=BASE,
                                    title="cost")
    try:
        top, gap_ax = fig.axes[:2]
        assert top.get_xscale() == "symlog" and gap_ax.get_xscale() == "symlog"
        assert gap_ax.get_yscale() == "symlog"
        frames = [r["frames"] for r in history]
        for label, key in [("greedy policy", "greedy_return"), ("training policy", "return")]:
            x, y = _line(top, label)
            assert list(x) == frames and list(y) == [r[key] for r in history]
            x, gap = _line(gap_ax, label)
            expected = [100 * (V_STAR - r[key]) / abs(V_STAR) for r in history]
            assert list(x) == frames and gap == pytest.approx(expected)
        assert data["gap_greedy"] == pytest.approx(
            [100 * (V_STAR - r["greedy_return"]) / abs(V_STAR) for r in history])
        # V*, the base and the 1 % line are drawn as horizontal lines
        assert _line(top, "V* (exact optimum)")[1][0] == V_STAR
        assert _line(top, "base policy")[1][0] == BASE
        assert _line(gap_ax, "1 % (converged)")[1][0] == 1.0
        # the frame-0 evaluation is kept, at the left edge of the linear part
        assert gap_ax.get_xlim()[0] == 0
        # 3 % and 0.1 % are more than a decade apart on the gap axis (display units)
        to_px = gap_ax.transData.transform
        y3, y01, y0 = (to_px([(1, v)])[0][1] for v in (3.0, 0.1, 0.0))
        assert y3 - y01 > 0.15 * gap_ax.bbox.height and y01 > y0
    finally:
        plt.close(fig)
    path = draw_learning_curve(history, tmp_path / "sub" / "curve.png", optimal_return=V_STAR,
                               base_return=BASE, title="cost")
    assert path.read_bytes()[:8] == PNG_SIGNATURE


def _record(algo, seed, greedy, training, *, frames=(300, 3_000, 30_000)):
    return {"key": f"standard/CliffWalking/L1/{algo}/seed{seed}", "family": "CliffWalking",
            "level": 1, "algo": algo, "seed": seed, "profile": "standard", "commit": "abc",
            "status": "ok", "converged": greedy[-1] == V_STAR, "frames": frames[-1],
            "frames_to_converge": frames[-1] if greedy[-1] == V_STAR else None,
            "wall_s": 1.0, "budget": 60_000, "optimal_return": V_STAR, "base_return": BASE,
            "greedy_return": greedy[-1], "final_return": training[-1],
            "curve": {"frames": list(frames), "return": list(training),
                      "greedy_return": list(greedy)}}


def test_the_benchmark_figure_plots_the_greedy_policy_and_its_gap_to_v_star(tmp_path):
    erpo = [_record("erpo", s, [BASE, V_STAR * 1.03, V_STAR], [BASE, -900.0, -20.0])
            for s in range(3)]
    erpo[1]["curve"]["greedy_return"] = [-500.0, V_STAR * 1.001, V_STAR]
    ppo = [_record("ppo", 0, [BASE, -100.0, V_STAR * 1.02], [BASE, -2000.0, -300.0])]
    groups = {("CliffWalking", 1, "erpo"): erpo, ("CliffWalking", 1, "ppo"): ppo}
    fig, data = family_figure("CliffWalking", groups, [1])
    try:
        top, gap_ax = fig.axes[:2]
        assert top.get_xscale() == "log" and gap_ax.get_xscale() == "log"
        assert gap_ax.get_yscale() == "symlog"
        grid = [300, 3_000, 30_000, 60_000]  # carried forward to the budget
        # ERPO: the median greedy return over its three seeds, not the training return
        median = list(np.median([[BASE, V_STAR * 1.03, V_STAR, V_STAR],
                                 [-500.0, V_STAR * 1.001, V_STAR, V_STAR],
                                 [BASE, V_STAR * 1.03, V_STAR, V_STAR]], 0))
        x, y = _line(top, "erpo")
        assert list(x) == grid and list(y) == pytest.approx(median)
        x, gap = _line(gap_ax, "erpo")
        assert list(x) == grid
        assert list(gap) == pytest.approx([100 * (V_STAR - v) / abs(V_STAR) for v in median])
        x, y = _line(top, "ppo")
        assert list(y) == [BASE, -100.0, V_STAR * 1.02, V_STAR * 1.02]
        assert _line(gap_ax, "ppo")[1][-1] == pytest.approx(2.0)
        assert data[1]["algos"]["erpo"]["greedy_return"] == pytest.approx(median)
        assert _line(gap_ax, "1 % (converged)")[1][0] == 1.0
    finally:
        plt.close(fig)
    records = erpo + ppo
    import json

    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    written = write_report(tmp_path / "results.jsonl", tmp_path / "report")
    assert (tmp_path / "report" / "CliffWalking.png").read_bytes()[:8] == PNG_SIGNATURE
    assert "greedy policy's exact return" in written["report"].read_text()
