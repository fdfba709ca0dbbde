"""``tp-remote``: the simulated telepresence robot."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from tp_common.cli import StopFlag, run_main
from tp_common.config import RunConfig


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--sim-time", action="store_true", help="step as fast as possible, not in real time"
    )


def _work(cfg: RunConfig, args: argparse.Namespace, stop: StopFlag) -> int:
    from remote_site.state import LatchStore, state_dir

    # The latch is read before anything starts: a robot that cannot keep it does
    # not run (ConfigError: one line, exit status 2), and one that was latched,
    # or did not end cleanly, starts latched (remote_site/state.py).
    store = LatchStore(state_dir(cfg))
    boot = store.open()
    from remote_site.node import run_remote  # pybullet loads only when the robot runs

    return run_remote(cfg, stop, store, boot, sim_time=args.sim_time)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-remote``."""
    return run_main("tp-remote", "Simulate the remote telepresence robot.", _work, argv, _args)


if __name__ == "__main__":
    sys.exit(main())
