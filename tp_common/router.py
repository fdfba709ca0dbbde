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

Audit log
---------
When the config enables ``access_control``, every request the router denies
(put, delete, query, reply, declare_subscriber, declare_queryable,
liveliness_token, ...) is logged at WARNING with the identity that made it, the
key expression and the action::

    denied put on tp/robot1/operator/out/cmd_vel by intruder (zid 3c46..., tls/127.0.0.1:49692)
    denied put on tp/robot1/operator/out/cmd_vel by intruder (...): 999 more within 1 s

at most one line per (zid, action, key) per second (:data:`AUDIT_WINDOW_S`)
with the count of the others, and at most :data:`AUDIT_LINES_PER_S` lines a
second in all (:class:`DenialAudit`). Zenoh reports its decisions only in its
own log, so the router reads that log back (:class:`AclAuditTap`, which says
how and why); the identity comes from Zenoh's link events, not from the log.

TLS front
---------
On its ``tls/`` endpoints the router does the TLS handshakes itself and hands
Zenoh only connections whose handshake completed
(:mod:`tp_common.tlsfront`, which says why): a client that stalls or fails
its handshake, with or without a certificate, then delays no one else.
``--direct-tls`` listens with Zenoh's own TLS listener instead (for
comparison; docs/security.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import json
import logging
import math
import os
import re
import resource
import select
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import zenoh

from tp_common.bounded import LruDict
from tp_common.cli import (
    EXIT_USAGE,
    StopFlag,
    add_endpoint_args,
    load_run_config,
    setup_logging,
)
from tp_common.config import ConfigError, ZenohConfig
from tp_common.ratelimit import TokenBucket
from tp_common.session import (
    ROUTER_ROLE,
    SessionError,
    build_zenoh_config,
    endpoints_for,
    free_port,
    open_session,
)
from tp_common.tlsfront import (
    INTERNAL_HOST,
    FrontError,
    FrontLimits,
    TlsFront,
    tls_listen_endpoints,
)

PROG = "tp-router"

#: How often the main thread looks at the stop flag (s).
STOP_POLL_S = 0.2
#: Descriptors a router needs besides its pending connections (sessions, files).
FD_RESERVE = 256
#: The ``tracing`` target of Zenoh's access-control interceptor.
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
_ACL_TARGET_BYTES = ACL_TARGET.encode()
#: Zenoh's log filter when ``RUST_LOG`` is unset: errors, and every ACL decision.
DEFAULT_ZENOH_LOG = "error"
#: At most one audit line per (zid, action, key) per this long (s); the rest are counted.
AUDIT_WINDOW_S = 1.0
#: Audit lines a second in all, and the burst allowed above that.
AUDIT_LINES_PER_S = 10.0
AUDIT_BURST = 20.0
#: Most (zid, action, key) windows and zids remembered (they come from the network).
AUDIT_MAX_KEYS = 1024
#: How long a denial waits for Zenoh's link event naming its zid (s).
AUDIT_HOLD_S = 1.0
#: Longest key expression quoted in an audit line (characters).
AUDIT_KEY_CHARS = 200
#: The audit's "action" for an identity no ACL subject matches.
UNMATCHED = "any request"
#: Ports tried for Zenoh's internal TLS listener (another process may take a free one first).
INTERNAL_PORT_TRIES = 5


def serve(
    zcfg: ZenohConfig,
    stop: StopFlag,
    *,
    direct_tls: bool = False,
    front_limits: FrontLimits | None = None,
) -> None:
    """Run a Zenoh router described by ``zcfg`` until ``stop`` is set.

    Its ``tls/`` endpoints are served by a :class:`~tp_common.tlsfront.TlsFront`
    (limited by ``front_limits``), or with ``direct_tls`` by Zenoh's own listener.

    Raises
    ------
    SessionError
        The router could not start (bad config file, endpoint in use).
    """
    log = logging.getLogger(PROG)
    conf = build_zenoh_config(zcfg, ROUTER_ROLE)
    acl = conf.get_json("access_control/enabled") == "true"
    tls_eps, other_eps = tls_listen_endpoints(_listen_endpoints(conf))
    front = None
    if tls_eps and not direct_tls:
        try:
            link_tls = json.loads(conf.get_json("transport/link/tls"))
            front = TlsFront(tls_eps, link_tls, front_limits or FrontLimits(), log)
        except FrontError as exc:
            raise SessionError(str(exc)) from None
    # Reading Zenoh's log starts before the router listens: a client may join,
    # and be denied, in its first millisecond.
    tap = AclAuditTap(log, front.client_of if front else None) if acl else None
    if tap is not None:
        tap.start()
    elif os.environ.get("RUST_LOG"):
        zenoh.try_init_log_from_env()
    try:
        session, internal_port = _open(zcfg, front, other_eps)
    except SessionError:
        if front is not None:
            front.stop()
        if tap is not None:
            tap.stop()
        raise
    try:
        # After the session opened: a router that cannot start says one line only.
        _check_fd_limit(log, int(conf.get_json("transport/unicast/accept_pending")))
        if tap is not None:
            tap.watch(session)
        if front is not None:
            try:
                front.start(internal_port)
            except FrontError as exc:
                raise SessionError(str(exc)) from None
            where = ", ".join([*front.bound, *other_eps])
            how = f" (TLS handshakes in tp-router, then Zenoh on {INTERNAL_HOST}:{internal_port})"
        else:
            where = (
                ", ".join(endpoints_for(zcfg, ROUTER_ROLE).listen)
                if not zcfg.config_file or zcfg.listen
                else f"the endpoints of {zcfg.config_file}"
            )
            how = ""
        audit = "; denied requests are logged" if acl else ""
        log.info("routing on %s%s (zid %s)%s; Ctrl-C stops", where, how, session.info.zid(), audit)
        # In slices: Python runs a signal's handler only in the main thread, and
        # only once it runs again; Zenoh's threads or the audit's may take the
        # signal from the kernel while this one sleeps (~1 in 20 runs did).
        while not stop.wait(STOP_POLL_S):
            pass
        log.info("stopping on %s", stop.signal_name or "request")
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            # Zenoh gives up closing a link after its own timeout (e.g. a client
            # that vanished mid-handshake); the process ends either way.
            log.warning("closing the session: %s", exc)
        if front is not None:
            front.stop()
            c = front.counts
            log.info(
                "TLS front: %d connections forwarded; handshakes %d failed, %d timed out, "
                "%d dropped as the oldest pending, %d refused over the rate; %.1f s of CPU",
                c.forwarded,
                c.failed,
                c.timed_out,
                c.dropped,
                c.limited,
                c.cpu_s,
            )
        if tap is not None:
            tap.stop()


def _listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a router of ``conf`` listens on (a per-mode map's router entry)."""
    eps = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(eps, dict):
        eps = eps.get("router", [])
    return [str(e) for e in eps]


def _open(
    zcfg: ZenohConfig, front: TlsFront | None, other_eps: list[str]
) -> tuple[zenoh.Session, int]:
    """The router's session, and the port of Zenoh's internal TLS listener (0: none).

    With a front, Zenoh listens on ``other_eps`` and on an internal TLS endpoint
    on a free loopback port, tried again on another if that one is taken meanwhile.
    """
    if front is None:
        return open_session(zcfg, ROUTER_ROLE), 0
    for attempt in range(INTERNAL_PORT_TRIES):
        port = free_port(INTERNAL_HOST)
        listen = (*other_eps, front.internal_endpoint(port))
        try:
            return open_session(dataclasses.replace(zcfg, listen=listen), ROUTER_ROLE), port
        except SessionError as exc:
            if "address already in use" not in str(exc) or attempt + 1 == INTERNAL_PORT_TRIES:
                raise
    raise AssertionError("unreachable")


def _check_fd_limit(log: logging.Logger, accept_pending: int) -> None:
    """Warn if the open-file limit (raised by ``open_session``) is below
    ``accept_pending`` plus :data:`FD_RESERVE`: idle sockets would then use up
    the descriptors before Zenoh's own cap (docs/deploy.md, "Transport limits")."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < accept_pending + FD_RESERVE:
        log.warning(
            "open-file limit %d is below accept_pending %d + %d: idle sockets can "
            "use up the descriptors and lock every session out (raise it: ulimit -Hn)",
            soft,
            accept_pending,
            FD_RESERVE,
        )


# --- Reading Zenoh's access-control decisions back from its log -------------

#: A line of Zenoh's ``tracing`` fmt output (``NO_COLOR``): time, level, thread
#: name (not always), thread id, target, message.
_LINE = re.compile(
    r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?:\S+\s+)?"
    r"ThreadId\((?P<thread>\d+)\)\s+(?P<target>[\w:]+): (?P<msg>.*)$"
)
#: One ACL subject's verdict on a request, evaluated afresh.
_VERDICT = re.compile(
    r"^(?P<zid>[0-9a-f]+) on (?P<subject>.*?) is (?P<un>un)?authorized to "
    r"(?P<action>.+?) \((?P<flow>ingress|egress)\) on (?P<key>.*)$"
)
#: The verdict on a request from the cache Zenoh keeps per declared key expression.
_CACHED = re.compile(
    r"^Using cached result: (?P<zid>[0-9a-f]+) is (?P<un>un)?authorized to "
    r"(?P<action>.+?) \((?P<flow>ingress|egress)\) on (?P<key>.*)$"
)
_ERROR = re.compile(
    r"^(?P<zid>[0-9a-f]+) on (?P<subject>.*?) has an authorization error to "
    r"(?P<action>.+?) \((?P<flow>ingress|egress)\) on (?P<key>.*?): .*$"
)
_CACHING = re.compile(r"^ACL \((?P<flow>ingress|egress)\): caching permissions for `(?P<key>.*)`")
_UNMATCHED = re.compile(r"^(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
#: Zenoh's names of the requests (after "Declare/Undeclare ", "Declare " or
#: "Undeclare "), as the ACL's ``messages`` spell them.
_ACTIONS = {
    "Put": "put",
    "Delete": "delete",
    "Query": "query",
    "Reply": "reply",
    "Subscriber": "declare_subscriber",
    "Queryable": "declare_queryable",
    "Liveliness Token": "liveliness_token",
    "Liveliness Query": "liveliness_query",
    "Liveliness Subscriber": "declare_liveliness_subscriber",
}
#: Lines a run of "unauthorized" may reach, for a zid whose number of matching
#: ACL subjects is not known yet, before it counts as denied (one per line).
#: An allowed request logs fewer "unauthorized" lines than it has subjects.
_UNKNOWN_SUBJECTS_RUN = 8
#: A run of "unauthorized" lines with no line after it for this long is complete (s).
_RUN_QUIET_S = 0.1
#: Longest line of Zenoh's log kept while its end is awaited (bytes).
_MAX_LINE_BYTES = 1 << 20


@dataclass(frozen=True)
class Denial:
    """A request Zenoh's access control refused.

    Attributes
    ----------
    zid : the Zenoh id of the session that made it (hex, as Zenoh prints it).
    action : the request, as the ACL's ``messages`` name it (``put``, ...), or
        :data:`UNMATCHED` for an identity that no subject matches.
    key : its key expression (as Zenoh logged it; may hold any character).
    """

    zid: str
    action: str
    key: str


def _action(zenoh_name: str) -> str:
    name = re.sub(r"^(Declare/Undeclare |Declare |Undeclare )", "", zenoh_name)
    return _ACTIONS.get(name, name.lower().replace(" ", "_"))


def _key(logged: str) -> str:
    # Undeclarations log an Option<KeyExpr>.
    m = re.fullmatch(r"Some\((.*)\)", logged)
    return m.group(1) if m else logged


@dataclass
class _Run:
    """Consecutive "unauthorized" lines of one request kind on one thread."""

    denial: Denial
    lines: int
    last_s: float


@dataclass
class _Block:
    """Zenoh computing the cached verdicts of one key expression on one thread."""

    key: str
    zid: str | None = None
    action: str | None = None
    lines: int = 0
    allowed: bool = False
    done: frozenset[str] = frozenset()


class AclLogParser:
    """Turns Zenoh's access-control ``tracing`` lines into denied requests.

    What Zenoh 1.10 logs (``access_control.rs``; every line at TRACE):

    * a request is judged by each ACL subject the session matches, in turn, one
      line each ("``ZID on SUBJECTS is unauthorized to Put (ingress) on KEY``")
      until one allows it ("``... is authorized to ...``"). So a request is
      denied when a run of "unauthorized" lines on a thread is not ended by an
      "authorized" line for the same request, and a denied request writes as
      many lines as the session matches subjects. A given (zid, action, key) is
      always allowed or always denied (the ACL is static), so an "authorized"
      line after such a run means the run was an allowed request's, never a
      denied one followed by an allowed one;
    * on a key expression a session declares, Zenoh first computes and caches
      the verdict of every action ("``ACL (ingress): caching permissions for
      `KEY` ...``" and one group of verdict lines per action). Those are not
      requests and are not reported, but a denied action's group shows how
      many subjects the session matches; later requests on that key are judged
      from the cache, one line each ("``Using cached result: ZID is
      unauthorized to ...``");
    * a session that matches no subject is denied everything without a line
      per request, only "``ZID did not match any configured ACL subject``"
      when it joins. ``router-tls.json5`` therefore has a subject that matches
      every identity (and allows nothing).

    Only ingress (requests of the session) is reported: egress verdicts are the
    router's own forwarding. Until a session's number of subjects is known (from
    its first declared key expression) each "unauthorized" line of it counts as
    one request: an identity the ACL names also matches the catch-all subject,
    so a put of it on a key it never declared counts twice until then. Not
    thread-safe: one reader feeds it.
    """

    def __init__(self) -> None:
        self._runs: dict[str, _Run] = {}
        self._blocks: dict[str, _Block] = {}
        # zid -> number of ACL subjects its session matches, when seen.
        self._subjects: LruDict[str, int] = LruDict(AUDIT_MAX_KEYS)

    def feed(self, line: str, now_s: float) -> list[tuple[Denial, int]] | None:
        """The denials (with how many requests each) that ``line`` completes.

        ``None`` if ``line`` is not a line of Zenoh's access control (the caller
        passes it on).
        """
        if (
            not self._runs
            and not self._blocks
            and " is authorized to " in line
            and line.find(ACL_TARGET, 0, 160) > 0
        ):
            return []  # an allowed request with nothing pending: the common case, made cheap
        m = _LINE.match(line)
        if m is None or m["target"] != ACL_TARGET:
            return None
        thread, msg = m["thread"], m["msg"]
        if (c := _CACHING.match(msg)) is not None:
            out = self._end(thread)
            if c["flow"] == "ingress":
                self._blocks[thread] = _Block(key=c["key"])
            return out
        if (v := _VERDICT.match(msg)) is not None:
            if v["flow"] == "egress":
                return []
            return self._verdict(thread, v, now_s)
        if (c := _CACHED.match(msg)) is not None:
            out = self._end(thread)
            if c["flow"] == "ingress" and c["un"]:
                out.append((Denial(c["zid"], _action(c["action"]), _key(c["key"])), 1))
            return out
        if (e := _ERROR.match(msg)) is not None:
            out = self._end(thread)
            if e["flow"] == "ingress":
                out.append((Denial(e["zid"], _action(e["action"]), _key(e["key"])), 1))
            return out
        if (u := _UNMATCHED.match(msg)) is not None:
            return [*self._end(thread), (Denial(u["zid"], UNMATCHED, "**"), 1)]
        return []

    def flush(self, now_s: float) -> list[tuple[Denial, int]]:
        """The denials of runs that no line has followed for a while."""
        out: list[tuple[Denial, int]] = []
        for thread, run in list(self._runs.items()):
            if now_s - run.last_s >= _RUN_QUIET_S:
                out += self._end_run(thread)
        return out

    def _verdict(self, thread: str, v: re.Match[str], now_s: float) -> list[tuple[Denial, int]]:
        action, key, zid = _action(v["action"]), _key(v["key"]), v["zid"]
        block = self._blocks.get(thread)
        if (
            block is not None
            and block.key == key
            and block.zid in (None, zid)
            and (action == block.action or action not in block.done)
        ):
            self._in_block(block, zid, action, allowed=not v["un"])
            return []
        out = self._end_block(thread)
        denial = Denial(zid, action, key)
        run = self._runs.get(thread)
        if not v["un"]:
            if run is not None and run.denial == denial:
                del self._runs[thread]  # other subjects' "no" to an allowed request
                return out
            return out + self._end_run(thread)
        if run is None or run.denial != denial:
            out += self._end_run(thread)
            run = self._runs[thread] = _Run(denial, 0, now_s)
        run.lines += 1
        run.last_s = now_s
        subjects = self._subjects.get(zid)
        if subjects is None and run.lines >= _UNKNOWN_SUBJECTS_RUN:
            out.append((denial, run.lines))
            run.lines = 0
        elif subjects is not None and run.lines >= subjects:
            # All the subjects said no: complete requests need no later line.
            out.append((denial, run.lines // subjects))
            run.lines %= subjects
        return out

    def _in_block(self, block: _Block, zid: str, action: str, allowed: bool) -> None:
        if action != block.action:
            self._close_group(block)
            block.zid, block.action, block.lines, block.allowed = zid, action, 0, False
            block.done = block.done | {action}
        block.lines += 1
        block.allowed |= allowed

    def _close_group(self, block: _Block) -> None:
        if block.zid is not None and block.lines and not block.allowed:
            known = self._subjects.get(block.zid) or 0
            self._subjects.put(block.zid, max(known, block.lines))

    def _end_block(self, thread: str) -> list[tuple[Denial, int]]:
        block = self._blocks.pop(thread, None)
        if block is not None:
            self._close_group(block)
        return []

    def _end_run(self, thread: str) -> list[tuple[Denial, int]]:
        run = self._runs.pop(thread, None)
        if run is None or run.lines == 0:
            return []
        subjects = self._subjects.get(run.denial.zid) or 1
        return [(run.denial, math.ceil(run.lines / subjects))]

    def _end(self, thread: str) -> list[tuple[Denial, int]]:
        return self._end_block(thread) + self._end_run(thread)


class LinkRegistry:
    """Who is behind a zid: Zenoh's link events, by zid (thread-safe).

    The identity is the link's authentication (the TLS certificate's common
    name) and its remote address, taken from Zenoh's connectivity API rather
    than from its log, which a key expression with a newline in it can forge.
    Closed links are remembered (up to :data:`AUDIT_MAX_KEYS` zids), since a
    denial may be read after its session left.
    """

    def __init__(self, client_of: Callable[[str], str | None] | None = None) -> None:
        self._lock = threading.Lock()
        # zid -> (common name or None, the link's remote end)
        self._links: LruDict[str, tuple[str | None, str]] = LruDict(AUDIT_MAX_KEYS)
        self._client_of = client_of

    def on_event(self, event: zenoh.LinkEvent) -> None:
        """Zenoh's callback for a link added or removed."""
        link = event.link
        with self._lock:
            self._links.put(str(link.zid), (link.auth_identifier, link.dst))

    def identity(self, zid: str) -> str | None:
        """``CN (zid ZID, ADDRESS)`` of ``zid``'s session, or None if no link had it."""
        with self._lock:
            found = self._links.get(zid)
        if found is None:
            return None
        who, dst = found
        # Behind the TLS front a link comes from the front: name the client's
        # address (asked now, not at the event: the front may tell it later).
        where = (self._client_of(dst) if self._client_of else None) or dst
        return f"{_printable(who)} (zid {zid}, {where})" if who else f"zid {zid} ({where})"


def _printable(text: str, limit: int = AUDIT_KEY_CHARS) -> str:
    """``text`` with control and non-ASCII characters escaped, cut to ``limit``."""
    out = text.encode("unicode_escape").decode("ascii")
    return out if len(out) <= limit else out[: limit - 3] + "..."


@dataclass
class _Window:
    """One (zid, action, key) being rate-limited."""

    start_s: float
    who: str
    more: int = 0


class DenialAudit:
    """Audit lines for denied requests, rate-limited.

    The first denial of a (zid, action, key) is a line at once; the others within
    ``window_s`` are counted and reported in one line when the window ends. All
    lines together spend a token bucket of ``lines_per_s`` (burst ``burst``);
    what it refuses is counted and reported at most once a second. A denial whose
    zid ``who`` does not know yet (its link event not seen yet) waits up to
    ``hold_s`` for it. Memory is bounded by ``max_keys``. Not thread-safe; the
    time comes from the caller (monotonic seconds).

    Parameters
    ----------
    who : the identity of a zid, or None if unknown.
    window_s : the rate-limit window per (zid, action, key) (s).
    lines_per_s, burst : the cap on all audit lines (lines/s, lines).
    max_keys : most windows and held denials kept.
    hold_s : longest wait for an unknown zid's identity (s).
    """

    def __init__(
        self,
        who: Callable[[str], str | None],
        *,
        window_s: float = AUDIT_WINDOW_S,
        lines_per_s: float = AUDIT_LINES_PER_S,
        burst: float = AUDIT_BURST,
        max_keys: int = AUDIT_MAX_KEYS,
        hold_s: float = AUDIT_HOLD_S,
    ) -> None:
        self._who = who
        self._window_s = window_s
        self._bucket = TokenBucket(lines_per_s, burst)
        self._lines_per_s = lines_per_s
        self._windows: LruDict[Denial, _Window] = LruDict(max_keys)
        self._held: deque[tuple[Denial, int, float]] = deque()
        self._max_held = max_keys
        self._hold_s = hold_s
        #: Denials counted but in no line because of the cap (reported once a second).
        self.unlogged = 0
        self._unlogged_report_s = -math.inf

    def denied(self, denial: Denial, count: int, now_s: float) -> list[str]:
        """Record ``count`` requests like ``denial``; the audit lines due now."""
        who = self._who(denial.zid)
        if who is None and len(self._held) < self._max_held:
            self._held.append((denial, count, now_s))
            return []
        return self._record(denial, who or self._unknown(denial.zid), count, now_s)

    def tick(self, now_s: float) -> list[str]:
        """The audit lines due at ``now_s``: held denials, ended windows, the cap's count."""
        out: list[str] = []
        for _ in range(len(self._held)):
            denial, count, since_s = self._held.popleft()
            who = self._who(denial.zid)
            if who is None and now_s - since_s < self._hold_s:
                self._held.append((denial, count, since_s))
                continue
            out += self._record(denial, who or self._unknown(denial.zid), count, now_s)
        for denial, w in self._windows.items():
            if now_s - w.start_s >= self._window_s:
                self._windows.pop(denial)
                out += self._summary(denial, w, now_s)
        if self.unlogged and now_s - self._unlogged_report_s >= 1.0:
            out.append(
                f"audit: {self.unlogged} denied requests not logged "
                f"(more than {self._lines_per_s:g} audit lines/s)"
            )
            self.unlogged = 0
            self._unlogged_report_s = now_s
        return out

    def _record(self, denial: Denial, who: str, count: int, now_s: float) -> list[str]:
        w = self._windows.get(denial)
        if w is not None and now_s - w.start_s < self._window_s:
            w.more += count
            return []
        out = self._summary(denial, w, now_s) if w is not None else []
        evicted = self._windows.put(denial, _Window(now_s, who, count - 1))
        if evicted is not None:
            self.unlogged += evicted[1].more
        return out + self._emit(_describe(denial, who), 1, now_s)

    def _unknown(self, zid: str) -> str:
        # No link ever had this zid: the line was forged (a key expression
        # with a newline in it) or its link event was lost.
        return f"zid {_printable(zid)} (no such link)"

    def _summary(self, denial: Denial, w: _Window, now_s: float) -> list[str]:
        if not w.more:
            return []
        text = f"{_describe(denial, w.who)}: {w.more} more within {self._window_s:g} s"
        return self._emit(text, w.more, now_s)

    def _emit(self, line: str, count: int, now_s: float) -> list[str]:
        if self._bucket.take(now_s):
            return [line]
        self.unlogged += count
        return []


def _describe(denial: Denial, who: str) -> str:
    if denial.action == UNMATCHED:
        return f"{who} matches no ACL subject: all it asks is denied, and not logged one by one"
    return f"denied {denial.action} on {_printable(denial.key)} by {who}"


class AclAuditTap:
    """Zenoh's access-control log, read back as :class:`DenialAudit` lines.

    Zenoh decides in Rust and reports its decisions only as ``tracing`` events
    (:class:`AclLogParser`). zenoh-python 1.10 offers no way to receive them in
    Python: its bridge to :mod:`logging` is not compiled in, and
    ``zenoh.try_init_log_from_env`` installs Zenoh's own formatter, which writes
    to file descriptor 1. So ``start`` points descriptor 1 at a pipe, enables
    Zenoh's log with ``RUST_LOG`` (or :data:`DEFAULT_ZENOH_LOG`) plus
    :data:`ACL_TARGET` at TRACE, and a thread reads the pipe: lines of the
    access control feed the audit; every other line (what ``RUST_LOG`` asked
    for, and anything else written to stdout) goes on to the real stdout.
    Identities come from Zenoh's link events (:class:`LinkRegistry`), and the
    addresses, behind the TLS front, from ``client_of`` (the front's
    :meth:`~tp_common.tlsfront.TlsFront.client_of`).

    Costs: Zenoh formats one line per routed message and the thread parses
    those of requests (egress lines are dropped unparsed): about 4 % of a core
    with the robot and the channel running through the router. The thread must
    keep up: if it stopped, Zenoh's writes, and so the router, would block. It
    survives bad lines, and gives descriptor 1 back if reading ever fails.
    """

    def __init__(
        self, log: logging.Logger, client_of: Callable[[str], str | None] | None = None
    ) -> None:
        self._log = log
        self._links = LinkRegistry(client_of)
        self._listener: zenoh.LinkEventsListener[None] | None = None
        self._parser = AclLogParser()
        self._audit = DenialAudit(self._links.identity)
        self._stdout = -1
        self._read = -1
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Capture descriptor 1, turn Zenoh's log on and start reading it."""
        self._stdout = os.dup(1)
        self._read, write = os.pipe()
        try:
            # Room for bursts while the reader is busy (Linux; best effort).
            fcntl.fcntl(write, fcntl.F_SETPIPE_SZ, 1 << 20)
        except (AttributeError, OSError):
            pass
        os.dup2(write, 1)
        os.close(write)
        # Zenoh reads its filter from the environment, once; its lines are parsed,
        # so no colour codes in them.
        saved = {k: os.environ.get(k) for k in ("RUST_LOG", "NO_COLOR")}
        os.environ["RUST_LOG"] = f"{saved['RUST_LOG'] or DEFAULT_ZENOH_LOG},{ACL_TARGET}=trace"
        os.environ["NO_COLOR"] = "1"
        zenoh.try_init_log_from_env()
        for k, v in saved.items():
            if v is None:
                del os.environ[k]
            else:
                os.environ[k] = v
        self._thread = threading.Thread(target=self._run, name="acl-audit", daemon=True)
        self._thread.start()

    def watch(self, session: zenoh.Session) -> None:
        """Name zids after the links of ``session`` (those already open included)."""
        self._listener = session.info.declare_link_events_listener(
            self._links.on_event, history=True
        )

    def stop(self) -> None:
        """Give descriptor 1 back, and report what the audit still holds."""
        if self._thread is None:
            return
        sys.stdout.flush()
        # The pipe's last writer goes: the reader drains it, then sees its end.
        os.dup2(self._stdout, 1)
        self._thread.join(timeout=5.0)
        os.close(self._stdout)
        if self._listener is not None:
            try:
                self._listener.undeclare()
            except zenoh.ZError:
                pass  # the session is closed already: so is its listener

    def _run(self) -> None:
        try:
            self._read_until_closed()
        except Exception:
            # Without a reader Zenoh's writes, and so the router, would block:
            # its log goes back to stdout and the audit stops, loudly.
            os.dup2(self._stdout, 1)
            self._log.exception(
                "audit: reading Zenoh's log failed; denied requests are no longer logged"
            )
        finally:
            os.close(self._read)

    def _read_until_closed(self) -> None:
        pending = b""
        while True:
            ready, _, _ = select.select([self._read], [], [], _RUN_QUIET_S)
            chunk = os.read(self._read, 1 << 16) if ready else b""
            now_s = time.monotonic()
            if ready and not chunk:
                break
            lines = (pending + chunk).split(b"\n")
            pending = lines.pop()
            if len(pending) > _MAX_LINE_BYTES:  # no line of Zenoh's is that long
                pending = b""
            self._handle(lines, now_s)
        # Everything still held is due: runs, windows, unknown zids.
        self._handle([pending] if pending else [], time.monotonic() + AUDIT_WINDOW_S + AUDIT_HOLD_S)

    def _handle(self, lines: list[bytes], now_s: float) -> None:
        out: list[str] = []
        passed: list[bytes] = []
        try:
            for raw in lines:
                if b"(egress) on " in raw and raw.find(_ACL_TARGET_BYTES, 0, 160) > 0:
                    continue  # the router's own forwarding, never a request
                found = self._parser.feed(raw.decode("utf-8", "replace"), now_s)
                if found is None:
                    passed.append(raw + b"\n")
                    continue
                for denial, count in found:
                    out += self._audit.denied(denial, count, now_s)
            for denial, count in self._parser.flush(now_s):
                out += self._audit.denied(denial, count, now_s)
            out += self._audit.tick(now_s)
        except Exception:  # the reader must outlive any line: Zenoh blocks without it
            self._log.exception("audit: a line of Zenoh's log could not be read")
        if passed:
            try:
                os.write(self._stdout, b"".join(passed))
            except OSError:
                pass  # stdout is gone: Zenoh's other lines have nowhere to go
        for line in out:
            self._log.warning("%s", line)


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
    parser.add_argument(
        "--direct-tls",
        action="store_true",
        help="serve tls/ endpoints with Zenoh's own TLS listener, not tp-router's TLS front "
        "(for comparison: each failed or timed-out handshake then stalls every new session "
        "for 100 ms, docs/security.md)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    # A router is always in router mode, and routes every namespace and robot.
    parser.set_defaults(mode="router", namespace=None, robot_id=None)
    args = parser.parse_args(argv)
    setup_logging(PROG, args.verbose)
    stop = StopFlag()
    stop.install()
    try:
        serve(load_run_config(args).zenoh, stop, direct_tls=args.direct_tls)
    except (ConfigError, SessionError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return 0


if __name__ == "__main__":
    sys.exit(main())
