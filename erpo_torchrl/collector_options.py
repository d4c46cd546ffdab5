"""The collector options of ``erpo train``: ``--collector``, ``--num-workers`` (``--workers``)
and ``--ray-address``, and the collector class each name stands for.

Building the parser imports neither torch nor TorchRL; :func:`collector_class` does.

Examples:
    >>> import argparse
    >>> from erpo_torchrl.collector_options import add_collector_options
    >>> parser = argparse.ArgumentParser()
    >>> add_collector_options(parser)
    >>> args = parser.parse_args(["--collector", "ray", "--workers", "2"])
    >>> args.collector, args.num_workers, args.ray_address
    ('ray', 2, None)
"""

from __future__ import annotations

import argparse

__all__ = ["COLLECTORS", "add_collector_options", "collector_class"]

COLLECTORS = ("tabular", "torchrl", "ray")


def add_collector_options(parser: argparse.ArgumentParser) -> None:
    """Adds ``--num-workers``/``--workers``, ``--collector`` and ``--ray-address``."""
    parser.add_argument("--num-workers", "--workers", type=int, default=1,
                        help="collector processes, or Ray workers with --collector ray "
                        "(default 1)")
    parser.add_argument(
        "--collector",
        choices=COLLECTORS,
        help="tabular: TorchRL's Collector with the steps of the tabular backend fused (the "
        "default); torchrl: TorchRL's Collector itself (the same batches); ray: TorchRL's "
        "RayCollector, --num-workers Ray workers with a batched env each (the ray extra: pip "
        "install \"erpo-torchrl[ray]\"; docs/distributed.md)",
    )
    parser.add_argument(
        "--ray-address", metavar="ADDR",
        help="with --collector ray: the Ray cluster to run the workers on (auto, or HOST:PORT of "
        "`ray start --head`); default: a local cluster started for the run and shut down after it",
    )


def collector_class(name: str | None) -> type | None:
    """The collector class of ``--collector NAME`` (``None``: the run's default).

    Raises:
        ValueError: an unknown name, listing the allowed ones.
    """
    if name is None:
        return None
    if name not in COLLECTORS:
        raise ValueError(f"collector must be one of {COLLECTORS}, got {name!r}.")
    if name == "ray":
        from torchrl.collectors.distributed import RayCollector

        return RayCollector
    if name == "torchrl":
        from torchrl.collectors import Collector

        return Collector
    from erpo_torchrl.collectors import TabularCollector

    return TabularCollector
