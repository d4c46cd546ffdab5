"""The report of a benchmark run (``erpo bench report DIR``): per family, a table in the layout
of the paper's Table 1 with the paper's own numbers beside ours, the ratios of ERPO to each
baseline measured in the same run, one figure per family in the manner of Figures 2-6, and a
summary figure; all from ``DIR/results.jsonl``, nothing by hand.

Frames to converge are read from each cell's exact evaluations (see
:mod:`~erpo_torchrl.benchmark.cells`); a cell that never converged is "> budget". A cell's
seconds to converge are its wall seconds pro rata of its frames to converge over its frames
(stated in the report); the figures carry a cell stopped early to its budget at its last value.
"""

from __future__ import annotations

import os
import statistics
from collections import defaultdict
from pathlib import Path

from erpo_torchrl.benchmark.cells import ALGOS, FAMILIES, algo_kind, read_results
from erpo_torchrl.benchmark.paper import paper_cell

__all__ = ["cell_records", "summary_lines", "update_doc", "update_readme", "write_report"]


def cell_records(records: list[dict]) -> dict[str, dict]:
    """The record that counts for each cell: its last ``"ok"`` one, else its last error."""
    chosen: dict[str, dict] = {}
    for record in records:
        key = record["key"]
        if record.get("status") == "ok" or chosen.get(key, {}).get("status") != "ok":
            chosen[key] = record
    return chosen


def _groups(records: dict[str, dict]):
    """``{(family, level, algo): [ok records]}`` and the errors."""
    groups, errors = defaultdict(list), []
    for record in records.values():
        if record.get("status") == "ok":
            groups[record["family"], record["level"], record["algo"]].append(record)
        else:
            errors.append(record)
    return groups, errors


def _seconds_to_converge(record: dict) -> float:
    return record["wall_s"] * record["frames_to_converge"] / max(record["frames"], 1)


def _frames_text(runs: list[dict]) -> str:
    done = [r["frames_to_converge"] for r in runs if r["converged"]]
    if not done:
        return f"> {runs[0]['budget']:,} (0/{len(runs)})"
    median = statistics.median(done)
    spread = f" [{min(done):,}-{max(done):,}]" if min(done) != max(done) else ""
    return f"{median:,.0f}{spread} ({len(done)}/{len(runs)})"


def _seconds_text(runs: list[dict]) -> str:
    done = [_seconds_to_converge(r) for r in runs if r["converged"]]
    return f"{statistics.median(done):.3g}" if done else "-"


def _family_table(family: str, groups: dict, levels: list[int]) -> list[str]:
    algos = [a for a in ALGOS if any((family, level, a) in groups for level in levels)]
    if not algos:
        return []
    first = {level: next(r for (f, lv, _), rs in groups.items() if f == family and lv == level
                         for r in rs) for level in levels
             if any(f == family and lv == level for f, lv, _ in groups)}
    lines = [f"### {family}", ""]
    lines.append("V*: " + ", ".join(f"L{lv} {r['optimal_return']:.4f}" for lv, r in first.items())
                 + "; the base policy: " + ", ".join(f"L{lv} {r['base_return']:.4f}"
                                                     for lv, r in first.items()) + ".")
    lines.append("")
    header = ["algorithm"]
    for level in first:
        header += [f"L{level} frames to converge", f"L{level} s", f"L{level} greedy return",
                   f"L{level} paper (timesteps, s)"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for algo in algos:
        row = [algo]
        for level in first:
            runs = groups.get((family, level, algo), [])
            if not runs:
                row += ["", "", "", ""]
                continue
            steps, secs = paper_cell(family, level, "erpo" if algo == "erpo-paper" else algo)
            # "(empty)": a cell the paper's table leaves blank (its CliffWalking L1 DQN)
            paper = "" if steps is None and secs is None else \
                f"{steps or '(empty)'}, {secs or '(empty)'}"
            if algo == "erpo":
                paper = ""  # the paper's ERPO row stands beside its literal reading
            row += [_frames_text(runs), _seconds_text(runs),
                    f"{statistics.median(r['greedy_return'] for r in runs):.4f}", paper]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    return lines


def _ratio_lines(groups: dict, families: list[str], levels: list[int]) -> list[str]:
    """Each baseline's median frames and seconds to converge over ERPO's (default), per level,
    where ERPO converged (:func:`_over_erpo`)."""
    lines = ["### Each algorithm against ERPO, measured in the same run", "",
             "Median frames (and seconds) to converge over ERPO's; > 1 means ERPO was faster; "
             "> x where it never converged (x: its budget over ERPO's frames); k/n where only "
             "k of its n seeds converged (the median is theirs).",
             "", "| family | level | " + " | ".join(a for a in ALGOS if a != "erpo") + " |",
             "|---|---|" + "---|" * (len(ALGOS) - 1)]
    for family in families:
        for level in levels:
            erpo = groups.get((family, level, "erpo"), [])
            if not any(r["converged"] for r in erpo):
                continue
            row = [family, f"L{level}"]
            for algo in ALGOS[1:]:
                runs = groups.get((family, level, algo), [])
                row.append(_over_erpo(runs, erpo) if runs else "")
            lines.append("| " + " | ".join(row) + " |")
    return lines + [""]


_DEEP = [a for a in ALGOS if algo_kind(a) == "deep"]
_TABULAR = [a for a in ALGOS if algo_kind(a) == "tabular"]


def _best(groups: dict, family: str, level: int, algos: list[str]) -> str | None:
    """The algorithm of ``algos`` that converged on most seeds of the level, then in the fewest
    median frames (``None`` if none ran)."""
    ranked = []
    for algo in algos:
        runs = groups.get((family, level, algo), [])
        if runs:
            done = [r["frames_to_converge"] for r in runs if r["converged"]]
            share = len(done) / len(runs)
            ranked.append((-share, statistics.median(done) if done else float("inf"), algo))
    return min(ranked)[2] if ranked else None


def _over_erpo(runs: list[dict], erpo: list[dict]) -> str:
    """The median frames (and seconds) to converge of ``runs`` over ERPO's converged seeds;
    "> x" where none of ``runs`` converged (x: the budget over ERPO's frames), and "k/n" after
    the ratio where only k of the n runs did, whose median it is."""
    erpo_done = [r for r in erpo if r["converged"]]
    done = [r for r in runs if r["converged"]]
    if not erpo_done:
        return "ERPO did not converge"
    base_frames = statistics.median(r["frames_to_converge"] for r in erpo_done) or 1
    base_s = statistics.median(_seconds_to_converge(r) for r in erpo_done) or 1e-9
    if not done:
        return f"> {runs[0]['budget'] / base_frames:.1f}"
    frames = statistics.median(r["frames_to_converge"] for r in done)
    seconds = statistics.median(_seconds_to_converge(r) for r in done)
    share = f", {len(done)}/{len(runs)}" if len(done) < len(runs) else ""
    return f"{frames / base_frames:.1f} ({seconds / base_s:.1f}){share}"


def summary_lines(groups: dict, families: list[str], levels: list[int]) -> list[str]:
    """The summary table: per level, ERPO (default) against the best deep baseline and the best
    tabular reference of the same run (most seeds converged, then fewest frames)."""
    lines = ["| family | level | V* | ERPO: frames to converge | best deep baseline | its frames "
             "| over ERPO | best tabular reference | its frames | over ERPO |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for family in families:
        for level in levels:
            erpo = groups.get((family, level, "erpo"), [])
            if not erpo:
                continue
            row = [family, f"L{level}", f"{erpo[0]['optimal_return']:.4f}", _frames_text(erpo)]
            for algos in (_DEEP, _TABULAR):
                best = _best(groups, family, level, algos)
                if best is None:
                    row += ["", "", ""]
                    continue
                runs = groups[family, level, best]
                if not any(r["converged"] for r in runs):  # no best: all of the kind failed
                    runs = [r for a in algos for r in groups.get((family, level, a), [])]
                    best = "none converged"
                row += [best, _frames_text(runs), _over_erpo(runs, erpo)]
            lines.append("| " + " | ".join(row) + " |")
    return lines + [""]


def _step_curve(curve: dict, grid: list[int], key: str) -> list[float]:
    """``curve[key]`` at the frames of ``grid``, the last value carried forward."""
    values, j, last = [], 0, float("nan")
    frames = curve["frames"]
    for x in grid:
        while j < len(frames) and frames[j] <= x:
            last = curve[key][j]
            j += 1
        values.append(last)
    return values


def _style(algo: str) -> dict:
    """One look per algorithm across every figure: ERPO black, the paper's rule grey, the
    ten others a colour each (the default cycle alone repeats after ten, and has a grey)."""
    if algo == "erpo":
        return {"color": "black", "lw": 1.8}
    if algo == "erpo-paper":
        return {"color": "grey", "lw": 1.4, "ls": ":"}
    others = [a for a in ALGOS if algo_kind(a) != "erpo"]
    colours = ["C0", "C1", "C2", "C3", "C4", "C5", "C6", "C8", "C9", "navy"]
    return {"color": colours[others.index(algo)], "lw": 1.2}


def family_figure(family: str, groups: dict, levels: list[int]):
    """The figure of ``family`` (not saved; the caller closes it) and the data it plots, or
    ``None`` where no level of ``family`` has a run.

    One column per level; on top, the exact return of the greedy policy (``curve``'s
    ``greedy_return``: the policy every table counts), median over seeds with the seeds' range
    shaded, against the frames on a log axis (the positive evaluation frames, carried to the
    budget), with ``V*`` and the base policy's return as lines; below, the same medians' gap to
    ``V*`` in percent of ``|V*|`` on a ``symlog`` axis with the 1 % convergence line (see
    :mod:`erpo_torchrl.trainers.curves`). The data: ``{level: {"optimal_return": ...,
    "base_return": ..., "algos": {algo: {"frames": [...], "greedy_return": [median...],
    "gap": [100 * (V* - median) / |V*| ...]}}}}``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from erpo_torchrl.trainers.curves import gap_percent, set_gap_axis

    present = [lv for lv in levels if any(f == family and l_ == lv for f, l_, _ in groups)]
    if not present:
        return None
    fig, axes = plt.subplots(2, len(present), figsize=(5 * len(present), 6.4), dpi=110,
                             squeeze=False, sharex="col",
                             gridspec_kw={"height_ratios": [3, 2]})
    data: dict = {}
    for column, level in enumerate(present):
        ax, gap_ax = axes[0][column], axes[1][column]
        optimal = base = None
        algos: dict = {}
        gaps_drawn: list[float] = []
        for algo in ALGOS:
            runs = [r for r in groups.get((family, level, algo), []) if r["curve"]["frames"]]
            if not runs:
                continue
            optimal, base = runs[0]["optimal_return"], runs[0].get("base_return")
            # to the budget: a cell stopped early carries its last value forward
            grid = sorted({x for r in runs for x in r["curve"]["frames"] if x > 0}
                          | {runs[0]["budget"]})
            values = np.array([_step_curve(r["curve"], grid, "greedy_return") for r in runs])
            median = [float(v) for v in np.nanmedian(values, 0)]
            gap = gap_percent(median, optimal, base)
            algos[algo] = {"frames": grid, "greedy_return": median, "gap": gap}
            gaps_drawn += gap
            style = _style(algo)
            ax.plot(grid, median, label=algo, **style)
            gap_ax.plot(grid, gap, label=algo, **style)
            if len(runs) > 1:
                low, high = np.nanmin(values, 0), np.nanmax(values, 0)
                ax.fill_between(grid, low, high, color=style["color"], alpha=0.15, lw=0)
                gap_ax.fill_between(grid, gap_percent(high, optimal, base),
                                    gap_percent(low, optimal, base), color=style["color"],
                                    alpha=0.15, lw=0)
        if optimal is not None:
            ax.axhline(optimal, color="black", ls="--", lw=0.8, label="V*")
        if base is not None:
            ax.axhline(base, color="grey", ls=":", lw=0.8, label="base policy")
        data[level] = {"optimal_return": optimal, "base_return": base, "algos": algos}
        set_gap_axis(gap_ax, gaps_drawn)
        for a in (ax, gap_ax):
            a.set_xscale("log")
        ax.set_title(f"{family} L{level}")
        ax.set_ylabel("exact return of the greedy policy", fontsize=8)
        gap_ax.set_xlabel("frames")
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    return fig, data


def _figure(family: str, groups: dict, levels: list[int], path: Path) -> Path | None:
    import matplotlib.pyplot as plt

    drawn = family_figure(family, groups, levels)
    if drawn is None:
        return None
    fig, _ = drawn
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def _summary_figure(groups: dict, families: list[str], levels: list[int], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(families), figsize=(4 * len(families), 3.6), dpi=110,
                             squeeze=False)
    for ax, family in zip(axes[0], families):
        algos = [a for a in ALGOS if any((family, lv, a) in groups for lv in levels)]
        width = 0.8 / max(len(algos), 1)
        for i, algo in enumerate(algos):
            for j, level in enumerate(levels):
                runs = groups.get((family, level, algo), [])
                if not runs:
                    continue
                done = [r["frames_to_converge"] for r in runs if r["converged"]]
                height = statistics.median(done) if done else runs[0]["budget"]
                ax.bar(j + i * width, max(height, 1), width, color=_style(algo)["color"],
                       hatch=None if done else "//", alpha=1.0 if done else 0.4,
                       label=algo if j == 0 else None)
                if 0 < len(done) < len(runs):  # a bar of the seeds that converged only
                    ax.text(j + i * width, max(height, 1), f"{len(done)}/{len(runs)}",
                            fontsize=5, ha="center", va="bottom", rotation=90)
        ax.set_yscale("log")
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(levels))])
        ax.set_xticklabels([f"L{lv}" for lv in levels])
        ax.set_title(family)
        ax.set_ylabel("frames to converge (hatched: > budget)", fontsize=8)
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def write_report(results: str | Path, out: str | Path) -> dict:
    """Writes ``out/report.md``, its figures (``out/<family>.png``, ``out/summary.png``) and
    its summary table alone (``out/summary.md``, what :func:`update_readme` puts in a README)
    from the records of ``results`` (a ``results.jsonl``); returns the paths written.

    Raises:
        ValueError: a results file with no finished cell.
    """
    records = cell_records(read_results(results))
    groups, errors = _groups(records)
    if not groups:
        raise ValueError(f"{results} holds no finished cell.")
    out = Path(out)
    families = [f for f in FAMILIES if any(key[0] == f for key in groups)]
    levels = sorted({key[1] for key in groups})
    profiles = sorted({r["profile"] for rs in groups.values() for r in rs})
    commits = sorted({str(r.get("commit")) for rs in groups.values() for r in rs})
    lines = ["# Benchmark report", "",
             f"From `{results}`: {sum(map(len, groups.values()))} finished cells of the profile "
             f"{', '.join(profiles)} (commit {', '.join(commits)}), {len(errors)} failed. Frames "
             "to converge: the median over seeds [range] (converged/seeds); a cell stops once "
             "its greedy policy has stayed converged for its profile's share of the budget. "
             "Seconds: the wall seconds to converge pro rata of the run's frames, median over "
             "converged seeds; "
             "greedy return: the final greedy policy's exact return, median over seeds. The "
             "paper's column gives its Table 1 (timesteps, seconds) as printed; its ERPO row "
             "stands beside `erpo-paper`, the paper's rule read literally. Figures: the "
             "greedy policy's exact return (the one the tables count), median over seeds with "
             "their range shaded, against the frames (log axis); below it, its gap to V* in "
             "percent of |V*| (symlog axis), the 1 % convergence line dashed.", ""]
    summary = summary_lines(groups, families, levels)
    lines += ["### Summary: ERPO against the best baseline of each kind", "",
              "Over ERPO: the median frames (and seconds) to converge of the best over ERPO's; "
              "> x where it never converged (x: its budget over ERPO's frames); k/n where only "
              "k of its n seeds converged (the median is theirs).", "", *summary]
    written = {"report": out / "report.md", "summary": out / "summary.md", "figures": []}
    for family in families:
        lines += _family_table(family, groups, levels)
        figure = _figure(family, groups, levels, out / f"{family}.png")
        if figure is not None:
            written["figures"].append(figure)
            lines += [f"![{family}]({figure.name})", ""]
    lines += _ratio_lines(groups, families, levels)
    written["figures"].append(_summary_figure(groups, families, levels, out / "summary.png"))
    lines += ["![summary](summary.png)", ""]
    if errors:
        lines += ["### Cells that failed", ""] + [f"- `{r['key']}`: {r['error']}" for r in errors]
    out.mkdir(parents=True, exist_ok=True)
    written["report"].write_text("\n".join(lines) + "\n")
    written["summary"].write_text("\n".join(summary))
    return written


README_START, README_END = "<!-- benchmark summary: start -->", "<!-- benchmark summary: end -->"
DOC_START, DOC_END = "<!-- benchmark report: start -->", "<!-- benchmark report: end -->"


def _replace_between(path: Path, start_marker: str, end_marker: str, text: str) -> None:
    """Replaces what stands between ``path``'s two marker lines with ``text``.

    Raises:
        ValueError: the file lacks the markers, naming them.
    """
    old = path.read_text()
    start, end = old.find(start_marker), old.find(end_marker)
    if start < 0 or end < start:
        raise ValueError(f"{path} has no {start_marker} ... {end_marker} section to update.")
    path.write_text(old[:start + len(start_marker)] + "\n" + text.strip() + "\n" + old[end:])


def update_readme(readme: str | Path, summary: str | Path) -> None:
    """Replaces what stands between the README's two summary markers with ``summary`` (a
    report's ``summary.md``), so that the README's results table is the report's.

    Raises:
        ValueError: the README lacks the markers, naming them.
    """
    _replace_between(Path(readme), README_START, README_END, Path(summary).read_text())


def update_doc(doc: str | Path, report: str | Path) -> None:
    """Puts the whole of ``report`` (a ``report.md``: its tables and figures) between ``doc``'s
    two report markers, its headings one level down and its figures linked from ``doc``'s
    folder, so that a results page carries the tables themselves, not a hand-made copy.

    Raises:
        ValueError: ``doc`` lacks the markers, naming them.
    """
    doc, report = Path(doc), Path(report)
    # Figures are written beside report.md; the doc may live elsewhere.
    where = Path(os.path.relpath(report.parent.resolve(), doc.parent.resolve())).as_posix()
    lines = []
    for line in report.read_text().splitlines()[1:]:  # the report's own title is the doc's
        if line.startswith("#"):
            line = "#" + line
        elif line.startswith("![") and line.endswith(".png)") and where != ".":
            label, name = line[:-1].split("](", 1)
            line = f"{label}]({where}/{name})"
        lines.append(line)
    _replace_between(doc, DOC_START, DOC_END, "\n".join(lines))
