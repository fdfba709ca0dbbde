"""Flags shared by every console script, and the way each one exits.

Every process takes ``--config FILE`` (merged over ``config/default.toml``) and
the Zenoh flags of Zenoh's own examples: ``--mode``, ``--connect``/``--listen``
(repeatable), ``--zenoh-config`` (json5), plus ``--namespace`` and ``--robot-id``.
Flags override the ``[zenoh]`` section.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

from threadpoolctl import threadpool_limits

from tp_common.children import end_after_parent
from tp_common.config import (
    ZENOH_MODES,
    ConfigError,
    RunConfig,
    load_config,
    with_zenoh_overrides,
)
from tp_common.cpu import CpuError, pin, short_slices
from tp_common.files import MAX_CONFIG_BYTES, FileError, read_bytes
from tp_common.session import SessionError, SessionStoppedError, SessionTimeoutError, stop_waiting
from tp_common.task import with_task_room

#: Exit status for bad configuration or arguments (as argparse uses).
EXIT_USAGE = 2
#: Exit status when the router or channel never answered (``[zenoh] connect_timeout_s``).
EXIT_UNREACHABLE = 1


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--config`` and the Zenoh flags to ``parser``."""
    parser.add_argument("--config", metavar="FILE", help="run configuration (TOML)")
    z = parser.add_argument_group("zenoh")
    z.add_argument("--mode", choices=ZENOH_MODES, help="Zenoh session mode")
    add_endpoint_args(z)
    z.add_argument("--namespace", help="key-expression namespace (default: tp)")
    z.add_argument("--robot-id", help="robot id in key expressions (default: robot1)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def add_endpoint_args(group: argparse._ActionsContainer) -> None:
    """Add ``--connect``, ``--listen`` (repeatable) and ``--zenoh-config`` to ``group``."""
    group.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to"
    )
    group.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on"
    )
    group.add_argument("--zenoh-config", metavar="FILE", help="Zenoh json5 configuration file")


def zenoh_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[zenoh]`` table the flags in ``args`` amount to."""
    over: dict[str, Any] = {}
    if args.mode is not None:
        over["mode"] = args.mode
    if args.connect:
        over["connect"] = list(args.connect)
    if args.listen:
        over["listen"] = list(args.listen)
    if args.zenoh_config is not None:
        over["config_file"] = args.zenoh_config
    if args.namespace is not None:
        over["namespace"] = args.namespace
    if args.robot_id is not None:
        over["robot_id"] = args.robot_id
    return over


def common_argv(args: argparse.Namespace) -> list[str]:
    """The common flags of ``args`` as an argv list (for starting child processes)."""
    argv: list[str] = []
    if args.config:
        argv += ["--config", args.config]
    if args.mode:
        argv += ["--mode", args.mode]
    for ep in args.connect or []:
        argv += ["--connect", ep]
    for ep in args.listen or []:
        argv += ["--listen", ep]
    for flag, value in (
        ("--zenoh-config", args.zenoh_config),
        ("--namespace", args.namespace),
        ("--robot-id", args.robot_id),
    ):
        if value is not None:
            argv += [flag, value]
    if args.verbose:
        argv.append("-v")
    return argv


def load_run_config(args: argparse.Namespace) -> RunConfig:
    """Load the run configuration named by ``args`` with the Zenoh flags applied.

    Raises
    ------
    ConfigError
        Naming the bad key (or flag) and its value.
    """
    cfg = with_zenoh_overrides(with_task_room(load_config(args.config)), zenoh_overrides(args))
    if cfg.zenoh.config_file:
        # Zenoh reads the file whole, unbounded, once the session opens: checked
        # here, so that a launcher refuses it before it starts anything.
        key = "--zenoh-config" if args.zenoh_config is not None else "zenoh.config_file"
        try:
            read_bytes(cfg.zenoh.config_file, MAX_CONFIG_BYTES)
        except FileError as exc:
            raise ConfigError(key, cfg.zenoh.config_file, exc.reason) from None
    return cfg


def setup_logging(name: str, verbose: bool) -> logging.Logger:
    """Console logging for a process; returns its logger."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(name)


class StopFlag:
    """Set by SIGINT or SIGTERM; long-running loops poll or wait on it."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal_name: str | None = None

    def install(self) -> None:
        """Handle SIGINT and SIGTERM by setting the flag (main thread only)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum: int, _frame: object) -> None:
        self.signal_name = signal.Signals(signum).name
        self._event.set()
        stop_waiting()  # a process still waiting for its router stops waiting

    def set(self) -> None:
        """Ask the loop to stop."""
        self._event.set()

    def is_set(self) -> bool:
        """Whether a stop was asked for."""
        return self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait up to ``timeout_s`` for a stop; return whether one was asked for."""
        return self._event.wait(timeout_s)


def run_main(
    prog: str,
    description: str,
    work: Callable[[RunConfig, argparse.Namespace, StopFlag], int],
    argv: Sequence[str] | None = None,
    extra_args: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """Parse the common flags, load the config and run ``work``; map errors to exits.

    A bad config or a Zenoh endpoint that cannot be used prints one line to
    stderr and returns :data:`EXIT_USAGE`; a router or channel that never
    answered, :data:`EXIT_UNREACHABLE`; a stop while waiting for it, 0.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_common_args(parser)
    parser.add_argument(
        "--cpu",
        type=int,
        metavar="N",
        help="keep this process's threads on CPU N (tp-launch does it; see tp_common/cpu.py)",
    )
    if extra_args is not None:
        extra_args(parser)
    args = parser.parse_args(argv)
    setup_logging(prog, args.verbose)
    # Started by tp-launch: not running on for long once it has gone.
    end_after_parent()
    # Every process of a run is a loop that must wake on time (tp_common/cpu.py).
    short_slices()
    if args.cpu is not None:
        try:
            pin(args.cpu)
        except CpuError as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    # The three processes share the host's cores; BLAS worker threads would spin
    # against them, and the estimator's rank-3 updates run faster on one thread.
    threadpool_limits(1)
    stop = StopFlag()
    stop.install()
    try:
        cfg = load_run_config(args)
        return work(cfg, args, stop)
    except SessionTimeoutError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except SessionStoppedError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 0
    except (ConfigError, SessionError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
