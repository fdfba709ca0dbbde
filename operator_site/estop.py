"""The operator's e-stop messages, and ``tp-estop``: engage or clear a robot's
emergency stop from a shell.

``tp-estop engage`` and ``tp-estop clear`` send the message the browser
console's buttons send, on the operator's key (so through the channel, as every
operator message goes), and wait until the robot's own statistics say it is
latched or released. A message the link loses is sent again, fresh, every
:data:`RESEND_S`; ``--wait`` bounds the whole. The exit status says whether the
robot confirmed: 0 it did, 1 it did not in time, 2 bad arguments or config.

A robot that starts latched (its last run was latched, or did not end cleanly:
``remote_site/state.py``) waits for exactly this: a CLEAR sent after its start.
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import sys
import threading
import time
from collections.abc import Sequence

import zenoh

from tp_common.cli import StopFlag, run_main
from tp_common.config import RunConfig
from tp_common.ratelimit import LogThrottle
from tp_common.session import open_session
from tp_common.wire import (
    OPERATOR,
    EStop,
    Keys,
    WireError,
    decode_remote_stats,
    encode_estop,
)

log = logging.getLogger("tp-estop")

#: A message not yet confirmed by the robot's stats is sent again this often (s);
#: the robot's stats come once a second.
RESEND_S = 1.5


def declare_estop_publisher(session: zenoh.Session, keys: Keys) -> zenoh.Publisher:
    """The operator's e-stop publisher: never dropped under congestion, first in
    every queue."""
    return session.declare_publisher(
        keys.out(OPERATOR, "estop"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


class EStopSender:
    """One process's e-stop messages: its sender id, ``seq`` counting up from 0
    in the order they are sent (the robot orders them by it)."""

    def __init__(self, pub: zenoh.Publisher, sender: str) -> None:
        self._pub = pub
        self.sender = sender
        self._seq = 0
        self._lock = threading.Lock()
        self._log = LogThrottle(log)

    def send(self, engage: bool) -> None:
        """Publish an ENGAGE (``True``) or a CLEAR, stamped now."""
        with self._lock:
            msg = EStop(self._seq, time.time_ns(), engage, self.sender)
            self._seq += 1
            self._pub.put(encode_estop(msg))
        # Throttled: a page that floods the console's e-stop must not flood the log.
        kind = "ENGAGE" if engage else "CLEAR"
        self._log.log(
            logging.INFO, kind, time.monotonic(), "e-stop %s sent (seq %d)", kind, msg.seq
        )


class _Latched:
    """The newest ``estop_latched`` the robot's stats reported, and its stamp."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.stamp_ns = -1
        self.latched: bool | None = None

    def on_stats(self, sample: zenoh.Sample) -> None:
        try:
            stats = decode_remote_stats(sample.payload.to_bytes())
        except WireError:
            return
        with self.cond:
            if stats.stamp_ns > self.stamp_ns:
                self.stamp_ns, self.latched = stats.stamp_ns, stats.estop_latched
                self.cond.notify_all()


def send_until_confirmed(cfg: RunConfig, engage: bool, wait_s: float, stop: StopFlag) -> bool:
    """Send an ENGAGE or a CLEAR until the robot's stats, stamped after a message
    was sent, report the latch so; whether they did within ``wait_s`` (s)."""
    keys = Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id)
    session = open_session(cfg.zenoh, "operator")
    try:
        seen = _Latched()
        sub = session.declare_subscriber(keys.inp(OPERATOR, "stats"), seen.on_stats)
        sender = EStopSender(
            declare_estop_publisher(session, keys), f"tp-estop-{os.getpid()}-{secrets.token_hex(4)}"
        )
        deadline = time.monotonic() + wait_s
        first_ns = time.time_ns()  # the first message's stamp is no earlier
        sender.send(engage)
        next_send = time.monotonic() + RESEND_S
        while not stop.is_set():
            now = time.monotonic()
            if now >= deadline:
                return False
            if now >= next_send:
                sender.send(engage)
                next_send = now + RESEND_S
            with seen.cond:
                if seen.stamp_ns > first_ns and seen.latched is engage:
                    sub.undeclare()
                    return True
                seen.cond.wait(min(0.1, max(0.0, deadline - now)))
        return False
    finally:
        session.close()


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("engage", "clear"), help="latch or release the stop")
    parser.add_argument(
        "--wait",
        type=float,
        default=10.0,
        metavar="S",
        help="give up if the robot has not confirmed within S seconds (default 10)",
    )


def _work(cfg: RunConfig, args: argparse.Namespace, stop: StopFlag) -> int:
    engage = args.action == "engage"
    if not args.wait > 0:
        print(f"tp-estop: --wait {args.wait}: must be positive", file=sys.stderr)
        return 2
    keys = Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id)
    if send_until_confirmed(cfg, engage, args.wait, stop):
        print(f"robot {keys.root}: e-stop {'LATCHED' if engage else 'released'}", flush=True)
        return 0
    print(
        f"tp-estop: robot {keys.root} did not confirm the {args.action} within {args.wait:g} s "
        f"(are the robot and the channel running at {cfg.zenoh.endpoint}?)",
        file=sys.stderr,
    )
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-estop``."""
    about = "Engage or clear a robot's emergency stop and wait for it to confirm."
    return run_main("tp-estop", about, _work, argv, _args)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["RESEND_S", "EStopSender", "declare_estop_publisher", "main", "send_until_confirmed"]
