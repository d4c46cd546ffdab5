"""Writes the code that the option schema implies into the source, between marker lines.

    python scripts/write_option_code.py          # rewrite the blocks after changing options.py
    python scripts/write_option_code.py --check  # exit 1 if a block is out of date (a test runs this)

The schema is :class:`erpo_torchrl.options.ERPOConfig`. From it come, written out so that a reader,
an editor and a static checker see every option where it is used:

- ``LossOptions`` in ``erpo_torchrl/options.py``: the frozen options of ``ERPOLoss``;
- ``ERPOLoss.__init__``'s keyword arguments and their docstring in
  ``erpo_torchrl/objectives/erpo.py``;
- the fields of the Hydra nodes ``ERPOLossConfig`` and ``_TrainerOptions`` in
  ``erpo_torchrl/hydra_configs/erpo.py``;
- the fields of the baselines' trainer configs (``PPOBaselineConfig``, ...) in
  ``erpo_torchrl/hydra_configs/baselines.py``, from their hyperparameter files
  (``erpo_torchrl/baselines/hparams/<algo>.yaml``).

Each code block sits between ``# <generated NAME>`` and ``# </generated NAME>``, the docstring's
between the hand-written ``gamma`` and ``Examples:``; nothing else in the files is touched.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import re
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from erpo_torchrl.options import options  # noqa: E402  (the schema of this tree)


def _literal(value) -> str:
    """``value`` as the source writes it (double quotes, digits grouped)."""
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10_000:
        return f"{value:_}"
    return repr(value)


def _loss_fields() -> str:
    return "".join(f"    {o.name}: {o.type.__name__} = {_literal(o.default)}\n"
                   for o in options("loss"))


def _loss_keywords() -> str:
    return "".join(f"        {o.name}: {o.type.__name__} = {_literal(o.default)},\n"
                   for o in options("loss"))


def _loss_docs() -> str:
    lines = []
    for o in options("loss"):
        text = f"{o.name} ({o.type.__name__}): {o.help}; {o.allowed()}. Default: {o.default!r}."
        lines += textwrap.wrap(text, 92, initial_indent=" " * 8, subsequent_indent=" " * 12)
    return "\n".join(lines) + "\n"


def _node_fields(node: str) -> str:
    return "".join(f"    {o.name}: Optional[{o.type.__name__}] = None\n"
                   for o in options() if o.node == node)


def _hyperparameter_fields(algo: str) -> str:
    """The fields of a baseline's Hydra trainer config: its file's hyperparameters, less those
    every baseline config has and those that are not the trainer's, typed as the defaults."""
    from erpo_torchrl.baselines.hparams import hparam_file
    from erpo_torchrl.hydra_configs.baselines import _NOT_TRAINER_FIELDS, BaselineTrainerConfig

    shared = {f.name for f in dataclasses.fields(BaselineTrainerConfig)}
    lines = []
    for name, value in hparam_file(algo)["defaults"].items():
        if name in shared or name in _NOT_TRAINER_FIELDS:
            continue
        kind = f"list[{type(value[0]).__name__}]" if isinstance(value, list) and value else (
            type(value).__name__)
        lines.append(f"    {name}: Optional[{kind}] = None\n")
    return "".join(lines)


def _marked(name: str) -> tuple[str, str]:
    """The regular expressions of the marker lines of the code block ``name``."""
    return (rf"^[ \t]*# <generated {re.escape(name)}>\n", rf"^[ \t]*# </generated {re.escape(name)}>\n")


# file, what is written, and the regular expressions of the lines it sits between; the keyword
# docs sit in a docstring, between the last hand-written keyword and the examples
BLOCKS = [
    ("erpo_torchrl/options.py", _loss_fields, _marked("LossOptions fields")),
    ("erpo_torchrl/objectives/erpo.py", _loss_keywords, _marked("ERPOLoss keywords")),
    ("erpo_torchrl/objectives/erpo.py", _loss_docs,
     (r"^ +a run passes its environment's\. Default: 0\.99\.\n", r"^\n^    Examples:\n")),
    ("erpo_torchrl/hydra_configs/erpo.py", lambda: _node_fields("loss"),
     _marked("loss node fields")),
    ("erpo_torchrl/hydra_configs/erpo.py", lambda: _node_fields("trainer"),
     _marked("trainer node fields")),
] + [
    ("erpo_torchrl/hydra_configs/baselines.py", functools.partial(_hyperparameter_fields, algo),
     _marked(f"{algo} hyperparameter fields"))
    for algo in ("ppo", "a2c", "dqn")
]


def rewritten(text: str, body: str, start: str, end: str) -> str:
    """``text`` with what lies between the lines matching ``start`` and ``end`` replaced by
    ``body``."""
    pattern = re.compile(f"({start})(.*?)({end})", re.S | re.M)
    if len(pattern.findall(text)) != 1:
        raise SystemExit(f"expected one block between {start!r} and {end!r}")
    return pattern.sub(lambda m: m.group(1) + body + m.group(3), text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if stale")
    args = parser.parse_args()
    stale = []
    for path in sorted({path for path, _, _ in BLOCKS}):
        file = ROOT / path
        old = file.read_text()
        new = old
        for block_path, body, (start, end) in BLOCKS:
            if block_path == path:
                new = rewritten(new, body(), start, end)
        if new != old:
            stale.append(path)
            if not args.check:
                file.write_text(new)
    verb = "out of date" if args.check else "rewritten"
    for path in stale:
        print(f"{path}: {verb}")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
