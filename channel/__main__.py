"""``tp-channel``: the network emulator between the sites."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from channel.node import ANY_ROBOT, MAX_ROBOTS, run_channel
from tp_common.cli import StopFlag, run_main
from tp_common.config import ConfigError, RunConfig

#: Characters a robot id cannot hold (it is one chunk of a key expression).
_NOT_IN_ID = "/*$?#"


def robot_ids(values: Sequence[str] | None) -> tuple[str, ...] | None:
    """The robots of ``--robots`` flags (each a comma-separated list): ``()`` for none
    given (the ``--robot-id`` robot alone), ``None`` for ``*`` (every robot).

    Raises
    ------
    ConfigError
        If an id is empty or holds one of ``/ * $ ? #``, ``*`` is mixed with ids,
        or there are more than :data:`~channel.node.MAX_ROBOTS`.
    """
    ids: list[str] = []
    for value in values or ():
        ids += [part.strip() for part in value.split(",")]
    if ANY_ROBOT in ids:
        if len(ids) > 1:
            raise ConfigError("--robots", ",".join(ids), "'*' serves every robot: give it alone")
        return None
    for robot_id in ids:
        if not robot_id or any(c in robot_id for c in _NOT_IN_ID):
            raise ConfigError("--robots", robot_id, "a robot id is a non-empty key chunk "
                              "without / * $ ? #")  # fmt: skip
    unique = tuple(dict.fromkeys(ids))
    if len(unique) > MAX_ROBOTS:
        raise ConfigError("--robots", f"{len(unique)} robots", f"at most {MAX_ROBOTS}")
    return unique


def _extra_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--robots",
        action="append",
        metavar="IDS",
        help="robots to serve, comma-separated or repeated (default: the --robot-id "
        "robot); '*' serves every robot of the namespace",
    )


def _work(cfg: RunConfig, args: argparse.Namespace, stop: StopFlag) -> int:
    return run_channel(cfg, stop, robot_ids(args.robots))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-channel``."""
    return run_main(
        "tp-channel", "Emulate the network between the sites.", _work, argv, _extra_args
    )


if __name__ == "__main__":
    sys.exit(main())
