"""``tp-operator``: the operator station."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from tp_common.cli import StopFlag, run_main
from tp_common.config import RunConfig


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--viewer",
        default="none",
        metavar="none|spawn|web|URL",
        help="also stream the display live: spawn a rerun viewer, serve the web viewer "
        "(its address is printed), or connect to a viewer at a gRPC URL such as "
        "rerun+http://127.0.0.1:9876/proxy (default: the .rrd file only)",
    )


def _work(cfg: RunConfig, args: argparse.Namespace, stop: StopFlag) -> int:
    from operator_site.node import run_operator  # rerun and filters load only when running

    return run_operator(cfg, stop, viewer=args.viewer)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-operator``."""
    return run_main("tp-operator", "Drive the robot through the delayed link.", _work, argv, _args)


if __name__ == "__main__":
    sys.exit(main())
