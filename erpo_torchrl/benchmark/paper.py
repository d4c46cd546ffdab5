"""The paper's Table 1: timesteps till convergence and seconds elapsed of ERPO and seven deep
baselines on levels 1-3 of five families, as the paper prints them, to stand beside ours.

Each entry is the printed text: a number (timesteps already multiplied by the table's scale,
``1e5`` or ``1e4``), ``"DNC"`` (did not converge), ``">x"`` (not converged after ``x``), or
``"-"`` (no time given); ``None`` where the paper's cell is empty.
"""

from __future__ import annotations

__all__ = ["PAPER_ALGOS", "PAPER_TABLE", "paper_cell"]

PAPER_ALGOS = ("erpo", "ppo", "dqn", "a2c", "ppo-b", "dqn-b", "a2c-b", "ppo-dr")

# family: (scale of its timesteps, {level: (timesteps row, seconds row)}) in PAPER_ALGOS order
_ROWS = {
    "WallsLava": (1e5, {
        1: ("1 60 DNC 50 DNC DNC DNC DNC", "50 2000 - 1500 - - - -"),
        2: ("1 50 50 8 DNC 50 DNC DNC", "50 1500 1000 1000 - 1000 - -"),
        3: ("2 50 50 10 DNC DNC DNC DNC", "70 1500 1000 2000 - - - -"),
    }),
    "CliffWalking": (1e5, {
        1: ("1.8 DNC _ DNC DNC >100 >1.8 DNC", "12 - >1000 - - >1000 35 -"),
        2: ("1.5 DNC >100 >100 >100 >100 >1.8 DNC", "20 - >1000 >1000 >1000 >1000 35 -"),
        3: ("1.5 >100 >100 >100 >100 >100 >2 DNC", "20 - >1000 >1000 >1000 >1000 35 -"),
    }),
    "Taxi": (1e5, {
        1: ("1 >100 >500 >500 3 >100 >100 9", "25 >1500 >2000 >2000 1250 >2000 250 1500"),
        2: ("1.8 >100 >500 >500 6 >100 >100 9", "45 >1500 >2000 - 1250 >2000 250 1500"),
        3: ("2 >100 >500 DNC 6 >500 >100 9", "50 >1500 >2000 - 1250 >2000 250 1500"),
    }),
    "DistributionShift": (1e4, {
        1: ("2 >500 >500 40 DNC >500 4 DNC", "25 >1500 >1500 300 - 1500 35 -"),
        2: ("2 20 >500 80 DNC >500 7 DNC", "20 >1500 >1500 300 - >1500 35 -"),
        3: ("2 >500 >500 40 DNC >500 100 DNC", "10 >1500 >1500 300 - >1500 600 -"),
    }),
    "FrozenLake": (1e4, {
        1: ("8 25 50 50 15 >50 >50 DNC", "5 300 500 300 150 600 150 -"),
        2: ("25 25 >100 >100 20 >100 90 DNC", "15 2000 800 800 1500 1500 200 -"),
        3: ("20 DNC >100 >100 30 >100 80 DNC", "15 - 1000 >2000 500 >2000 300 -"),
    }),
}


def _scaled(text: str, scale: float) -> str | None:
    if text == "_":
        return None
    if text in ("DNC", "-"):
        return text
    prefix = ">" if text.startswith(">") else ""
    value = float(text.lstrip(">")) * scale
    return f"{prefix}{value:,.0f}"


PAPER_TABLE: dict[str, dict[int, dict[str, tuple[str | None, str | None]]]] = {
    family: {
        level: {
            algo: (_scaled(steps, scale), _scaled(secs, 1.0))
            for algo, steps, secs in zip(PAPER_ALGOS, row[0].split(), row[1].split())
        }
        for level, row in levels.items()
    }
    for family, (scale, levels) in _ROWS.items()
}


def paper_cell(family: str, level: int, algo: str) -> tuple[str | None, str | None]:
    """The paper's (timesteps, seconds) of ``algo`` on ``family`` level ``level``, as printed
    (``(None, None)`` where the paper has no such row).

    Examples:
        >>> from erpo_torchrl.benchmark.paper import paper_cell
        >>> paper_cell("FrozenLake", 1, "erpo"), paper_cell("Taxi", 1, "ppo")
        (('80,000', '5'), ('>10,000,000', '>1,500'))
    """
    return PAPER_TABLE.get(family, {}).get(level, {}).get(algo, (None, None))
