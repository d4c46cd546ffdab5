"""The learning curve of a run: the exact returns of its policies against the frames, and their
gap to ``V*`` in percent of ``|V*|``.

The frame axis is ``symlog`` with its linear part up to the first positive evaluation frame: an
evaluation at frame 0 sits at the left edge, every later one on a log scale (the part that
matters, the first few percent of the budget, is not squeezed to the left). The gap axis is
``symlog`` too, linear below :data:`GAP_LINTHRESH` percent: a gap of exactly 0 (converged) is
drawn at 0, and 0.1 %, 1 % and 3 % are a decade or more apart. The 1 % line is the
convergence threshold (a policy within 1 % of ``V*``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

__all__ = ["CONVERGED_GAP_PERCENT", "GAP_LINTHRESH", "draw_learning_curve", "gap_percent",
           "gap_scale", "learning_curve_data", "plot_learning_curve", "set_frame_axis",
           "set_gap_axis"]

#: The convergence line of the gap panels: within 1 % of ``|V*|``.
CONVERGED_GAP_PERCENT = 1.0
#: Where the gap axis turns from linear (around 0) to log, in percent.
GAP_LINTHRESH = 0.01


def gap_scale(optimal_return: float, base_return: float | None = None) -> float:
    """What a gap is a percentage of: ``|V*|``; where ``V* == 0``, ``|V* - base|`` (else 1)."""
    if optimal_return != 0:
        return abs(optimal_return)
    if base_return is not None and base_return != optimal_return:
        return abs(optimal_return - base_return)
    return 1.0


def gap_percent(values, optimal_return: float, base_return: float | None = None) -> list[float]:
    """``100 * (V* - value) / |V*|`` for each value (see :func:`gap_scale` for ``V* == 0``).

    Examples:
        >>> from erpo_torchrl.trainers.curves import gap_percent
        >>> [round(g, 6) for g in gap_percent([-14.41, -13.99], -13.99)]
        [3.002144, 0.0]
    """
    scale = gap_scale(optimal_return, base_return)
    return [100.0 * (optimal_return - float(v)) / scale for v in values]


def learning_curve_data(history: Sequence[dict], *, optimal_return: float,
                        base_return: float | None = None) -> dict:
    """What :func:`draw_learning_curve` plots: ``frames`` (as evaluated, 0 included), the exact
    ``return`` (training policy) and ``greedy_return``, their gaps ``gap_return`` and
    ``gap_greedy`` (percent of ``|V*|``), ``optimal_return`` and ``base_return``."""
    returns = [float(r["return"]) for r in history]
    greedy = [float(r["greedy_return"]) for r in history]
    return {
        "frames": [int(r["frames"]) for r in history],
        "return": returns,
        "greedy_return": greedy,
        "gap_return": gap_percent(returns, optimal_return, base_return),
        "gap_greedy": gap_percent(greedy, optimal_return, base_return),
        "optimal_return": float(optimal_return),
        "base_return": None if base_return is None else float(base_return),
    }


def set_frame_axis(ax, frames: Sequence[int]) -> None:
    """A ``symlog`` frame axis, linear up to the first positive frame (0 at the left edge)."""
    positive = [f for f in frames if f > 0]
    ax.set_xscale("symlog", linthresh=min(positive) if positive else 1.0, linscale=0.3)
    ax.set_xlim(left=0 if any(f <= 0 for f in frames) else min(positive, default=1))
    ax.set_xlabel("frames (log; linear below the first evaluation)")


def set_gap_axis(ax, gaps: Sequence[float]) -> None:
    """A ``symlog`` gap axis (percent of ``|V*|``) with the 1 % convergence line."""
    ax.set_yscale("symlog", linthresh=GAP_LINTHRESH, linscale=0.5)
    ax.axhline(CONVERGED_GAP_PERCENT, color="red", ls="--", lw=0.8, label="1 % (converged)")
    top = max([g for g in gaps if g == g] + [10.0 * CONVERGED_GAP_PERCENT])
    ax.set_ylim(-GAP_LINTHRESH / 2, top * 2)
    ax.set_ylabel("gap to V* (% of |V*|)", fontsize=8)


def plot_learning_curve(history: Sequence[dict], *, optimal_return: float,
                        base_return: float | None = None, title: str = ""):
    """The figure of :func:`draw_learning_curve` and its :func:`learning_curve_data`, not saved
    (the caller closes it): the returns on top, the gaps to ``V*`` below."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    data = learning_curve_data(history, optimal_return=optimal_return, base_return=base_return)
    frames = data["frames"]
    fig, (ax, gap_ax) = plt.subplots(2, 1, figsize=(6.4, 5.6), dpi=120, sharex=True,
                                     gridspec_kw={"height_ratios": [3, 2]})
    ax.plot(frames, data["return"], label="training policy", lw=1.2, color="C0")
    ax.plot(frames, data["greedy_return"], label="greedy policy", lw=1.2, color="C1")
    ax.axhline(optimal_return, color="black", ls="--", lw=1, label="V* (exact optimum)")
    if base_return is not None:
        ax.axhline(base_return, color="grey", ls=":", lw=1, label="base policy")
    ax.set_ylabel("exact return")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    gap_ax.plot(frames, data["gap_return"], label="training policy", lw=1.2, color="C0")
    gap_ax.plot(frames, data["gap_greedy"], label="greedy policy", lw=1.2, color="C1")
    set_gap_axis(gap_ax, data["gap_return"] + data["gap_greedy"])
    gap_ax.legend(fontsize=7, loc="best")
    set_frame_axis(gap_ax, frames)  # shared with the top panel
    ax.set_xlabel("")
    fig.tight_layout()
    return fig, data


def draw_learning_curve(
    history: Sequence[dict],
    path: str | Path,
    *,
    optimal_return: float,
    base_return: float | None = None,
    title: str = "",
) -> Path:
    """Draws the exact returns of an :class:`~erpo_torchrl.trainers.ExactEvaluation` history
    (``return``: the training policy, ``greedy_return``: its greedy policy) against the frames,
    with ``V*`` and the base policy's return as lines, and below them both policies' gap to
    ``V*`` in percent of ``|V*|`` with the 1 % convergence line, to the PNG file ``path``.

    Both axes are ``symlog`` (see the module's docstring): the frames, linear up to the first
    positive evaluation frame, so that an evaluation at frame 0 is kept at the left edge; the
    gaps, linear below 0.01 %. The plotted data is :func:`learning_curve_data`'s; the figure
    itself is :func:`plot_learning_curve`'s.

    Examples:
        >>> import tempfile
        >>> from erpo_torchrl.trainers.curves import draw_learning_curve
        >>> history = [{"frames": 300, "return": 0.1, "greedy_return": 0.0},
        ...            {"frames": 600, "return": 0.5, "greedy_return": 0.8}]
        >>> draw_learning_curve(history, tempfile.mkdtemp() + "/curve.png",
        ...                     optimal_return=0.8, base_return=0.0).suffix
        '.png'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, _ = plot_learning_curve(history, optimal_return=optimal_return,
                                 base_return=base_return, title=title)
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path
