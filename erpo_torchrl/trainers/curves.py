"""The learning curve of a run: the exact returns of its policies against the frames."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

__all__ = ["draw_learning_curve"]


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
    with ``V*`` and the base policy's return as lines, to the PNG file ``path``.

    Examples:
        >>> import tempfile
        >>> from erpo_torchrl.trainers.curves import draw_learning_curve
        >>> history = [{"frames": 300, "return": 0.1, "greedy_return": 0.0},
        ...            {"frames": 600, "return": 0.5, "greedy_return": 0.8}]
        >>> draw_learning_curve(history, tempfile.mkdtemp() + "/curve.png",
        ...                     optimal_return=0.8, base_return=0.0).suffix
        '.png'
    """
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [r["frames"] for r in history]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    try:
        ax.plot(frames, [r["return"] for r in history], label="training policy", lw=1.2)
        ax.plot(frames, [r["greedy_return"] for r in history], label="greedy policy", lw=1.2)
        ax.axhline(optimal_return, color="black", ls="--", lw=1, label="V* (exact optimum)")
        if base_return is not None:
            ax.axhline(base_return, color="grey", ls=":", lw=1, label="base policy")
        ax.set_xlabel("frames")
        ax.set_ylabel("exact return")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8, loc="lower right")
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path
