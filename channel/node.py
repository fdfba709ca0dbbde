"""The channel process: forwards both directions of one or many robots through their
impairments.

Downlink: ``<ns>/<robot>/remote/out/<topic>`` -> ``<ns>/<robot>/operator/in/<topic>``;
uplink: ``<ns>/<robot>/operator/out/<topic>`` -> ``<ns>/<robot>/remote/in/<topic>``.
Payloads are opaque bytes: the channel never parses them, and forwards what a
real network would, malformed messages included.

Decisions made here:

* Robots: one process serves the robot of ``[zenoh] robot_id`` (the default),
  a list of robots, or every robot of the namespace (``*``: each robot is
  served from its first message or configuration query on, up to
  :data:`MAX_ROBOTS`). Each robot keeps its own keys, links, models,
  counters, ``channel/config`` queryable and ``channel/stats`` topic;
  reconfiguring one robot's channel changes no other's.
* Randomness: each direction of each robot draws from its own generator,
  seeded from ``[channel] seed`` and the robot's id alone (:func:`link_rngs`),
  so a robot's loss, duplication and delay sequence for the same messages does
  not depend on which other robots share the process, or on when they appear.
* Each message is, in this order, lost or kept (loss model), duplicated or not,
  then given its delay.
* Ordering: with ``reorder = true`` each copy gets an independent delay and may
  overtake earlier ones (a multipath network); with ``reorder = false`` a
  message is never released before an earlier one on the same key (FIFO, as
  netem), so its delay can grow.
* Bandwidth: bulk topics (camera frames) are serialised through the direction's
  ``bandwidth_bytes_per_s`` before their delay; commands and poses are not held
  behind them (they model control traffic with its own reserved share).
* The per-message decisions above (:class:`~channel.link.Impairer`) and the
  release order (:class:`~channel.scheduler.ReleaseQueue`) are pure and take
  the time as an argument: the offline lab runs the same code in simulated
  time (:class:`~channel.link.SimulatedLink`).
* One release thread (:class:`~channel.scheduler.Scheduler`) serves every
  robot: delays are kept against one clock, and many robots cost batches, not
  threads.
* Live reconfiguration: the queryable ``<ns>/<robot>/channel/config`` returns the
  robot's current models (JSON); a query with a JSON payload such as
  ``{"downlink": {"delay": {"model": "constant", "mean_s": 0.2}}}`` replaces
  them. A bad request gets an error reply naming the problem and changes nothing.
* The control plane cannot starve the data plane (:class:`ControlPlane`):
  configuration queries are admitted in Zenoh's thread by a token bucket per
  requester and one for all (``[channel.control]``), and answered on a thread
  of their own, never on the forwarding or release path. A refused query gets
  an error reply at once (``rate limited``, or ``busy`` when the queue of
  admitted ones is full). Zenoh 1.x does not tell a queryable who asked: the
  requester is the session the query's ``source_info`` names, when the querier
  sets it, else one anonymous requester; the shared bucket bounds the total
  whoever asks. A request that changes nothing (the same bytes as one already
  found to change nothing) is answered from a cache without touching the
  links, whose FIFO and bandwidth state a real change resets.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
import zenoh

from channel.link import (
    DIRECTIONS,
    Impairer,
    LinkStats,
    link_rngs,
    priority_of,
)
from channel.scheduler import Scheduler
from tp_common.bounded import LruDict
from tp_common.cli import StopFlag
from tp_common.config import (
    ConfigError,
    ControlConfig,
    LinkConfig,
    RunConfig,
    as_table,
    with_channel_update,
)
from tp_common.ratelimit import KeyedBuckets, LogThrottle
from tp_common.session import open_session
from tp_common.wire import (
    ChannelStats,
    ConfigCounters,
    Keys,
    encode_channel_stats,
)

log = logging.getLogger("tp-channel")

#: ``robots`` value that serves every robot of the namespace.
ANY_ROBOT = "*"
#: Most robots served with ``*``: traffic of further robot ids is dropped and
#: counted, so that a flood of made-up ids cannot exhaust the process.
MAX_ROBOTS = 256
#: How often a thread waiting for the GIL asks for it (s); Python's default is 5 ms.
GIL_SWITCH_INTERVAL_S = 0.5e-3
#: Largest configuration request read (bytes); larger ones are refused unread.
MAX_REQUEST_BYTES = 64 * 1024
#: Admitted configuration queries waiting for the control thread; beyond, "busy".
CONTROL_QUEUE = 32
#: Requests remembered as changing nothing, per robot.
NOOP_CACHE = 64
#: The requester of a query that does not say who it is.
ANONYMOUS = "anonymous"


class Link:
    """One direction of one robot's emulated network: impair, release, publish.

    It does not subscribe by itself: :class:`Channel` hands it each message with
    :meth:`forward` (from a subscriber of this robot, or of every robot).
    """

    def __init__(
        self,
        name: str,
        session: zenoh.Session,
        scheduler: Scheduler,
        keys: Keys,
        dst_site: str,
        cfg: LinkConfig,
        rng: np.random.Generator,
    ) -> None:
        self.name = name
        self.impairer = Impairer(cfg, rng)
        self._session = session
        self._scheduler = scheduler
        self._dst_prefix = keys.in_prefix(dst_site)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._pub_lock = threading.Lock()

    @property
    def cfg(self) -> LinkConfig:
        """The direction's current configuration."""
        return self.impairer.cfg

    @property
    def stats(self) -> LinkStats:
        """The direction's counters."""
        return self.impairer.stats

    def reconfigure(self, cfg: LinkConfig) -> None:
        """Replace the direction's models."""
        self.impairer.reconfigure(cfg)

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            with self._pub_lock:  # two receiving threads may meet a new topic at once
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self._session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                    self._publishers[key] = pub
        return pub

    def forward(
        self,
        now_s: float,
        topic: str,
        payload: bytes,
        attachment: bytes | None = None,
        dst_key: str = "",
    ) -> None:
        """Impair one message received at monotonic ``now_s`` on ``<src>/out/<topic>``
        and publish its copies on ``<dst>/in/<topic>`` when they are due.

        ``dst_key`` publishes them on another key (a ROS 2 topic in the operator's domain,
        :mod:`channel.ros2`), ``attachment`` going with them unchanged.
        """
        priority = priority_of(topic)
        targets = self.impairer.admit(now_s, topic, len(payload), priority)
        if not targets:
            return
        pub = self._publisher(dst_key or self._dst_prefix + topic)
        release = self.stats.release
        for target in targets:
            if self._scheduler.due_now(target):
                # No delay left and nothing due before it: forward from this thread
                # (a hand-off to the release thread would add ~100 µs).
                pub.put(payload, attachment=attachment)
                release.record(time.monotonic() - target)
                continue
            self._scheduler.schedule(
                target,
                lambda: pub.put(payload, attachment=attachment),
                priority=priority,
                stats=release,
            )

    def close(self) -> None:
        """Stop publishing."""
        with self._pub_lock:
            for pub in self._publishers.values():
                pub.undeclare()
            self._publishers.clear()


def _names_trace_file(request: object) -> bool:
    """Whether a reconfiguration request names ``trace_file`` anywhere in it."""
    if isinstance(request, dict):
        return "trace_file" in request or any(_names_trace_file(v) for v in request.values())
    if isinstance(request, list):
        return any(_names_trace_file(v) for v in request)
    return False


class ConfigService:
    """One robot's ``channel/config`` requests: read or replace its links' models.

    Pure request handling (no Zenoh): :class:`Channel` answers queries with it.
    """

    def __init__(self, cfg: RunConfig, links: dict[str, Link]) -> None:
        self._cfg = cfg
        self._links = links
        self._lock = threading.Lock()
        self.updates = 0
        self.refused = 0
        #: Valid requests that changed nothing (answered from the cache or not).
        self.unchanged = 0
        #: Requests refused before they were read (rate limit, full queue).
        self.limited = 0
        self._current_json = json.dumps(self.current())
        # Request bytes known to change nothing in the current models; emptied
        # whenever the models change.
        self._noops: LruDict[bytes, bool] = LruDict(NOOP_CACHE)

    def current(self) -> dict[str, object]:
        """The links' configurations as JSON-able tables."""
        return {name: as_table(link.cfg) for name, link in self._links.items()}

    def handle(self, request_bytes: bytes) -> tuple[bool, str]:
        """Answer one request: ``(True, current models as JSON)`` for an empty one or a
        valid update (applied), ``(False, reason)`` for a bad one (nothing changed)."""
        with self._lock:
            if not request_bytes or self._noops.get(request_bytes):
                if request_bytes:
                    self.unchanged += 1
                return True, self._current_json
        try:
            if len(request_bytes) > MAX_REQUEST_BYTES:
                raise ValueError(f"the request is larger than {MAX_REQUEST_BYTES} bytes")
            request = json.loads(request_bytes)
            if not isinstance(request, dict) or not request:
                raise ValueError("the request must be a non-empty JSON object")
            unknown = set(request) - set(self._links)
            if unknown:
                raise ValueError(f"unknown direction(s): {', '.join(sorted(unknown))}")
            if _names_trace_file(request):
                # A request comes from the network; a file path in it would let
                # anyone who may query make the channel read any file on its host.
                raise ValueError("trace_file can be set only in the channel's own config file")
            with self._lock:
                new = with_channel_update(self._cfg, request)
                if new.channel == self._cfg.channel:
                    self.unchanged += 1
                    self._noops.put(request_bytes, True)
                    return True, self._current_json
                self._cfg = new
                for name, link in self._links.items():
                    link.reconfigure(getattr(new.channel, name))
                self.updates += 1
                self._noops.clear()
                self._current_json = json.dumps(self.current())
        except (ValueError, ConfigError, RecursionError, TypeError, ArithmeticError) as exc:
            # JSONDecodeError and UnicodeDecodeError are ValueErrors; a deeply
            # nested request exhausts the parser's recursion. The configuration
            # loader is meant to turn every bad value into a ConfigError, but a
            # request from the network must never escape as an exception
            # whatever it holds (a list as a model name raises TypeError there,
            # a huge mean_steps OverflowError): it is refused all the same.
            with self._lock:
                self.refused += 1
            if isinstance(exc, RecursionError):
                reason = "nested too deeply"
            elif isinstance(exc, ValueError | ConfigError):
                reason = str(exc)
            else:
                reason = f"bad value ({type(exc).__name__}: {exc})"
            log.debug("refused a reconfiguration: %s", reason)
            return False, reason
        log.info("reconfigured: %s", json.dumps(request))
        return True, self._current_json

    def summary(self) -> dict[str, int]:
        """Requests applied, refused as bad, that changed nothing, and refused unread."""
        with self._lock:
            return {
                "updates": self.updates,
                "refused": self.refused,
                "unchanged": self.unchanged,
                "limited": self.limited,
            }

    def count_limited(self) -> None:
        """Count one request refused unread (rate limit or full queue)."""
        with self._lock:
            self.limited += 1


def requester_of(query: zenoh.Query) -> str:
    """Who asked, as far as Zenoh says: the session named by the query's
    ``source_info`` (set by the querier, so self-declared), else :data:`ANONYMOUS`."""
    try:
        info = query.source_info
    except Exception:  # an unstable API: its absence must not refuse every query
        return ANONYMOUS
    return str(info.source_id.zid) if info is not None else ANONYMOUS


class ControlPlane:
    """Admits, queues and answers configuration queries away from the data path.

    ``submit`` runs in Zenoh's thread and costs microseconds: a token-bucket
    check, then either an error reply or a hand-off to the control thread, which
    reads, applies and answers the request.

    Parameters
    ----------
    cfg : the rate limits.
    """

    def __init__(self, cfg: ControlConfig) -> None:
        self._buckets = KeyedBuckets(cfg.requests_per_s, cfg.burst, cfg.total_requests_per_s)
        self._queue: queue.Queue[tuple[zenoh.Query, ConfigService, str] | None] = queue.Queue(
            CONTROL_QUEUE
        )
        self._warn = LogThrottle(log)
        self._thread = threading.Thread(target=self._serve, name="channel-control", daemon=True)
        self._thread.start()

    def submit(self, query: zenoh.Query, service: ConfigService, reply_key: str) -> None:
        """Admit one query for ``service`` (answered on ``reply_key``) or refuse it."""
        who = requester_of(query)
        now = time.monotonic()
        if not self._buckets.take(who, now):
            self._refuse(query, service, who, now, "rate limited: too many channel/config requests")
            return
        try:
            self._queue.put_nowait((query, service, reply_key))
        except queue.Full:
            self._refuse(query, service, who, now, "busy: too many channel/config requests queued")

    def _refuse(
        self, query: zenoh.Query, service: ConfigService, who: str, now: float, reason: str
    ) -> None:
        service.count_limited()
        query.reply_err(reason)
        self._warn.log(logging.WARNING, who, now, "refused a configuration query from %s: %s",
                       who, reason)  # fmt: skip

    def _serve(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            query, service, reply_key = item
            del item
            # Leaving the context finalises the query: the querier learns that no
            # more replies come (else it waits for its timeout).
            with query:
                try:
                    payload = query.payload
                    ok, text = service.handle(payload.to_bytes() if payload is not None else b"")
                    if ok:
                        query.reply(reply_key, text)
                    else:
                        query.reply_err(text)
                except zenoh.ZError as exc:  # the querier gave up (timeout) or left
                    log.debug("could not answer a configuration query: %s", exc)

    def close(self) -> None:
        """Stop the control thread once the queries already admitted are answered."""
        self._queue.put(None)
        self._thread.join(5.0)


class RobotChannel:
    """One robot's two directions, their configuration and their counters."""

    def __init__(
        self, session: zenoh.Session, scheduler: Scheduler, keys: Keys, cfg: RunConfig
    ) -> None:
        self.keys = keys
        rngs = link_rngs(cfg.channel.seed, keys.robot_id)
        self.links = {
            name: Link(name, session, scheduler, keys, dst, getattr(cfg.channel, name), rngs[name])
            for name, _, dst in DIRECTIONS
        }
        self.config = ConfigService(cfg, self.links)

    def stats_message(self, seq: int, stamp_ns: int) -> ChannelStats:
        """What ``channel/stats`` carries: each direction's counters and the
        configuration requests, under the header ``seq`` and ``stamp_ns``."""
        return ChannelStats(
            seq,
            stamp_ns,
            downlink=self.links["downlink"].stats.counters(),
            uplink=self.links["uplink"].stats.counters(),
            config=ConfigCounters(**self.config.summary()),
        )

    def close(self) -> None:
        """Stop publishing."""
        for link in self.links.values():
            link.close()


class Channel:
    """The network emulator of one process: the robots it serves and their links.

    Parameters
    ----------
    session : the process's Zenoh session.
    cfg : the run configuration; every robot starts with its ``[channel]`` section.
    robots : robot ids to serve, or ``None`` for every robot of the namespace.
    """

    def __init__(self, session: zenoh.Session, cfg: RunConfig, robots: Sequence[str] | None):
        self._session = session
        self._cfg = cfg
        self._ns = cfg.zenoh.namespace
        self._scheduler = Scheduler()
        self._control = ControlPlane(cfg.channel.control)
        self._lock = threading.Lock()
        self.robots: dict[str, RobotChannel] = {}
        #: Messages of robots beyond :data:`MAX_ROBOTS`, dropped.
        self.unserved = 0
        self._stats_pubs: dict[str, zenoh.Publisher] = {}
        #: The next ``seq`` of each robot's ``channel/stats``.
        self._stats_seq: dict[str, int] = {}
        self._decls: list[zenoh.Subscriber[None] | zenoh.Queryable[None]] = []
        if robots is None:
            every = Keys(self._ns, ANY_ROBOT)  # a wildcard: subscribers and queryables only
            for name, src, _ in DIRECTIONS:
                self._decls.append(
                    session.declare_subscriber(
                        every.out_prefix(src) + "**", self._any_robot_handler(name, src)
                    )
                )
            self._decls.append(session.declare_queryable(every.channel_config, self._on_query))
            return
        for robot_id in robots:
            rc = self._add(robot_id)
            assert rc is not None
            for name, src, _ in DIRECTIONS:
                prefix = rc.keys.out_prefix(src)
                self._decls.append(
                    session.declare_subscriber(
                        f"{prefix}**", self._one_robot_handler(rc.links[name], len(prefix))
                    )
                )
            self._decls.append(
                session.declare_queryable(rc.keys.channel_config, self._answerer(rc))
            )

    def _add(self, robot_id: str) -> RobotChannel | None:
        """The robot's channel, made on first use; ``None`` beyond :data:`MAX_ROBOTS`."""
        with self._lock:
            rc = self.robots.get(robot_id)
            if rc is None:
                if len(self.robots) >= MAX_ROBOTS:
                    self.unserved += 1
                    return None
                rc = RobotChannel(
                    self._session, self._scheduler, Keys(self._ns, robot_id), self._cfg
                )
                self.robots[robot_id] = rc
                log.info("serving robot %s", rc.keys.root)
            return rc

    def robot(self, robot_id: str) -> RobotChannel:
        """The channel of ``robot_id`` (made now if it is new)."""
        rc = self._add(robot_id)
        if rc is None:
            raise RuntimeError(f"cannot serve robot {robot_id}: {MAX_ROBOTS} served already")
        return rc

    @staticmethod
    def _one_robot_handler(link: Link, prefix_len: int) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            now = time.monotonic()
            link.forward(now, str(sample.key_expr)[prefix_len:], sample.payload.to_bytes())

        return on_sample

    def _any_robot_handler(self, direction: str, src_site: str) -> Callable[[zenoh.Sample], None]:
        ns_len = len(self._ns) + 1
        site_len = len(src_site) + len("/out/")

        def on_sample(sample: zenoh.Sample) -> None:
            now = time.monotonic()
            robot_id, _, rest = str(sample.key_expr)[ns_len:].partition("/")
            rc = self.robots.get(robot_id) or self._add(robot_id)
            if rc is None:
                return
            rc.links[direction].forward(now, rest[site_len:], sample.payload.to_bytes())

        return on_sample

    def _on_query(self, query: zenoh.Query) -> None:
        """A configuration query when every robot is served: the key names the robot."""
        robot_id = str(query.key_expr)[len(self._ns) + 1 :].partition("/")[0]
        rc = None if "*" in robot_id or "$" in robot_id else self._add(robot_id)
        if rc is None:
            query.reply_err("name one robot: <ns>/<robot>/channel/config")
            return
        self._answer(query, rc)

    def _answerer(self, rc: RobotChannel) -> Callable[[zenoh.Query], None]:
        return lambda query: self._answer(query, rc)

    def _answer(self, query: zenoh.Query, rc: RobotChannel) -> None:
        self._control.submit(query, rc.config, rc.keys.channel_config)

    def publish_stats(self) -> None:
        """Publish every robot's counters on ``<ns>/<robot>/channel/stats``."""
        with self._lock:
            robots = list(self.robots.values())
        for rc in robots:
            robot_id = rc.keys.robot_id
            pub = self._stats_pubs.get(robot_id)
            if pub is None:
                pub = self._session.declare_publisher(rc.keys.channel_stats)
                self._stats_pubs[robot_id] = pub
            seq = self._stats_seq.get(robot_id, 0)
            self._stats_seq[robot_id] = seq + 1
            pub.put(encode_channel_stats(rc.stats_message(seq, time.time_ns())))

    def close(self) -> None:
        """Stop receiving and answering; messages not yet due are discarded."""
        for decl in self._decls:
            decl.undeclare()
        self._control.close()
        self._scheduler.close()
        for rc in self.robots.values():
            rc.close()
        for pub in self._stats_pubs.values():
            pub.undeclare()

    def report(self, single: bool) -> list[str]:
        """One line per direction and robot (the robot named unless ``single``)."""
        lines = []
        for robot_id, rc in sorted(self.robots.items()):
            who = "" if single else f"{robot_id} "
            for link in rc.links.values():
                s = link.stats.summary()
                lines.append(
                    f"tp-channel: {who}{link.name}: received {s['received']}, forwarded "
                    f"{s['forwarded']}, lost {s['lost']}, duplicated {s['duplicated']}, "
                    f"late {s['late']}, release error p50 {s['release_error_p50_us']:.0f} µs "
                    f"p99 {s['release_error_p99_us']:.0f} µs"
                )
        if self.unserved:
            lines.append(f"tp-channel: {self.unserved} messages of robots beyond {MAX_ROBOTS}")
        return lines


def run_channel(cfg: RunConfig, stop: StopFlag, robots: Sequence[str] | None = ()) -> int:
    """Run the channel until ``stop`` is set; print the counters at exit.

    Parameters
    ----------
    robots : robot ids to serve; empty for ``[zenoh] robot_id`` alone, ``None``
        (or ``["*"]``) for every robot of the namespace.
    """
    if robots is not None and ANY_ROBOT in robots:
        robots = None
    elif robots is not None and not robots:
        robots = (cfg.zenoh.robot_id,)
    # The release thread shares the GIL with the receiving threads; by default a
    # thread waits up to 5 ms for it while another runs, which is what a message
    # would be late by. Asking for it back every 0.5 ms keeps releases on time
    # under load (the cost: more frequent switches, a few % of a core).
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    if cfg.channel.interface == "ros2" and cfg.ros2.domain_id == cfg.ros2.operator_domain_id:
        raise ConfigError(
            "ros2.operator_domain_id",
            cfg.ros2.operator_domain_id,
            "must differ from [ros2] domain_id for the channel to forward between them",
        )
    session = open_session(cfg.zenoh, "channel")
    channel = Channel(session, cfg, robots)
    bridge = None
    if cfg.channel.interface == "ros2":
        from channel.ros2 import RosBridge  # here: the native channel loads no ROS types

        robot = channel.robot(cfg.zenoh.robot_id)
        bridge = RosBridge(session, cfg, robot.links["downlink"], robot.links["uplink"])
    where = (
        f"{cfg.zenoh.namespace}/{ANY_ROBOT}"
        if robots is None
        else ", ".join(f"{cfg.zenoh.namespace}/{r}" for r in robots)
    )
    log.info("forwarding %s: %s", where, json.dumps(as_table(cfg.channel)))
    try:
        while not stop.wait(1.0):
            channel.publish_stats()
    finally:
        if bridge is not None:
            bridge.close()
        channel.close()
        single = robots is not None and len(robots) == 1
        for line in channel.report(single):
            print(line, flush=True)
        session.close()
    return 0
