"""``tp-router``: a Zenoh router for runs whose processes sit on different hosts.

eclipse-zenoh's own router (a session in ``mode: "router"``), so no ``zenohd``
binary is needed. Every process of the run then connects to it in client mode
(``--mode client --connect tcp/ROUTER_HOST:7447``) or through a TLS config made
by ``tp-certs``; the router forwards between them and, with
``config/zenoh/router-tls.json5``, authenticates each one by its certificate and
enforces who may publish what (``docs/security.md``).

It listens on ``--listen`` (repeatable), else on the endpoints of its
``--zenoh-config`` file, else on ``[zenoh] endpoint`` of ``--config``
(``tcp/127.0.0.1:7447`` by default), and runs until SIGINT or SIGTERM (exit
status 0). A bad config or an endpoint in use prints one line and exits with
status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

import zenoh

from tp_common.cli import (
    EXIT_USAGE,
    StopFlag,
    add_endpoint_args,
    load_run_config,
    setup_logging,
)
from tp_common.config import ConfigError, ZenohConfig
from tp_common.session import ROUTER_ROLE, SessionError, endpoints_for, open_session

PROG = "tp-router"


def serve(zcfg: ZenohConfig, stop: StopFlag) -> None:
    """Run a Zenoh router described by ``zcfg`` until ``stop`` is set.

    Raises
    ------
    SessionError
        The router could not start (bad config file, endpoint in use).
    """
    log = logging.getLogger(PROG)
    session = open_session(zcfg, ROUTER_ROLE)
    try:
        where = (
            ", ".join(endpoints_for(zcfg, ROUTER_ROLE).listen)
            if not zcfg.config_file or zcfg.listen
            else f"the endpoints of {zcfg.config_file}"
        )
        log.info("routing on %s (zid %s); Ctrl-C stops", where, session.info.zid())
        stop.wait()
        log.info("stopping on %s", stop.signal_name or "request")
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            # Zenoh gives up closing a link after its own timeout (e.g. a client
            # that vanished mid-handshake); the process ends either way.
            log.warning("closing the session: %s", exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``tp-router``."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="A Zenoh router (eclipse-zenoh's own) for a run across hosts.",
    )
    parser.add_argument(
        "--config", metavar="FILE", help="run configuration (TOML); its [zenoh] section is used"
    )
    add_endpoint_args(parser.add_argument_group("zenoh"))
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    # A router is always in router mode, and routes every namespace and robot.
    parser.set_defaults(mode="router", namespace=None, robot_id=None)
    args = parser.parse_args(argv)
    setup_logging(PROG, args.verbose)
    stop = StopFlag()
    stop.install()
    try:
        serve(load_run_config(args).zenoh, stop)
    except (ConfigError, SessionError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return 0


if __name__ == "__main__":
    sys.exit(main())
