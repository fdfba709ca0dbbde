"""``tp-operator``: the operator station."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence

from tp_common.cli import StopFlag, run_main
from tp_common.config import ConfigError, RunConfig


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--viewer",
        default="none",
        metavar="none|spawn|web|URL",
        help="also stream the display live: spawn a rerun viewer, serve the web viewer "
        "(its address is printed), or connect to a viewer at a gRPC URL such as "
        "rerun+http://127.0.0.1:9876/proxy (default: the .rrd file only)",
    )
    parser.add_argument(
        "--ui",
        choices=("web", "none"),
        help="serve the browser console (its address is printed), or not; "
        'overrides [operator.ui] enabled (source = "web" needs it)',
    )


def with_ui(cfg: RunConfig, ui: str | None) -> RunConfig:
    """``cfg`` with the console turned on or off by ``--ui`` (``None``: as configured).

    Raises
    ------
    ConfigError
        When the console is turned off but the source is the console.
    """
    if ui is None:
        return cfg
    op = cfg.operator
    if ui == "none" and op.source == "web":
        raise ConfigError("operator.source", op.source, "drives from the console, which --ui none "
                          "turns off")  # fmt: skip
    ui_cfg = dataclasses.replace(op.ui, enabled=ui == "web")
    return dataclasses.replace(cfg, operator=dataclasses.replace(op, ui=ui_cfg))


def _work(cfg: RunConfig, args: argparse.Namespace, stop: StopFlag) -> int:
    from operator_site.node import run_operator  # rerun and filters load only when running

    return run_operator(with_ui(cfg, args.ui), stop, viewer=args.viewer)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-operator``."""
    return run_main("tp-operator", "Drive the robot through the delayed link.", _work, argv, _args)


if __name__ == "__main__":
    sys.exit(main())
