"""A ROS 2 node on a Zenoh session, as rmw_zenoh sees one: tokens, keys, attachments.

:class:`RosNode` declares the node's liveliness token, and for each publisher and subscription
it makes, the endpoint's token and its data key (:mod:`tp_common.ros2.rmw`). Payloads are CDR
(:mod:`tp_common.ros2.messages`); this module never parses them. Decisions made here:

* Every message goes out with the attachment, its ``seq`` counting from 1 per publisher and its
  source timestamp the wall clock when it is sent, as rmw_zenoh's publishers do.
* A received sample without a valid attachment is dropped and counted (``no attachment``,
  ``bad attachment``), as rmw_zenoh's subscriptions drop it: a node of ours behaves as any
  ROS 2 node would. So is one longer than its subscription takes (1 MiB, as the native
  protocol's limit, unless the subscription says more), unread.
* The gid of a publisher is derived from its token (:func:`~tp_common.ros2.rmw.gid_for`):
  unique in the graph, and new when the process restarts (a new session id), so receivers
  that order by (gid, seq) see a restart as a new sender.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from tp_common.config import Ros2Config
from tp_common.ros2 import messages, rmw
from tp_common.wire import MAX_PAYLOAD_BYTES, BadMessages


@dataclass(frozen=True, slots=True)
class RosSample:
    """A received ROS 2 message: its key, CDR payload and attachment."""

    key: str
    payload: bytes
    attachment: rmw.Attachment


def type_hash(msgtype: str, cfg: Ros2Config) -> str:
    """The hash field of ``msgtype``'s keys: RIHS01, or Humble's placeholder."""
    return messages.type_hash(msgtype) if cfg.type_hashes else rmw.HUMBLE_TYPE_HASH


def data_key(domain_id: int, topic: str, msgtype: str, cfg: Ros2Config) -> str:
    """The data key of the fully qualified ``topic`` of ``msgtype`` in ``domain_id``."""
    return rmw.data_key(domain_id, topic, messages.dds_type_name(msgtype), type_hash(msgtype, cfg))


class RosPublisher:
    """Publishes CDR payloads on one data key with the attachment.

    Parameters
    ----------
    session : the Zenoh session.
    key : the data key (:func:`data_key`).
    gid : the publisher's 16-byte gid.
    legacy : write the keyed attachment of Jazzy < 0.2.4 instead.
    zenoh_options : passed to ``declare_publisher`` (priority, congestion control, express).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        gid: bytes,
        *,
        legacy: bool = False,
        **zenoh_options: Any,
    ) -> None:
        self.key = key
        self.gid = gid
        self._encode = rmw.encode_legacy_attachment if legacy else rmw.encode_attachment
        self._pub = session.declare_publisher(key, **zenoh_options)
        self._seq = 0
        self._lock = threading.Lock()

    @property
    def seq(self) -> int:
        """The ``seq`` of the last message sent (0 before the first)."""
        return self._seq

    def put(self, payload: bytes) -> None:
        """Send ``payload`` (CDR with its header) with the next attachment."""
        with self._lock:  # seq and the order on the wire agree when threads share one
            self._seq += 1
            att = self._encode(rmw.Attachment(self._seq, time.time_ns(), self.gid))
            self._pub.put(payload, attachment=att)

    def undeclare(self) -> None:
        """Stop publishing."""
        self._pub.undeclare()


class RosNode:
    """A ROS 2 node: its token while it lives, and its endpoints.

    Parameters
    ----------
    session : the Zenoh session (one node per session here, so its node id is 0).
    cfg : ``[ros2]``: hashes, attachment format, namespace.
    name : the node's name (``tp_remote``).
    domain_id : its ROS domain.
    """

    def __init__(self, session: zenoh.Session, cfg: Ros2Config, name: str, domain_id: int) -> None:
        self.cfg = cfg
        self._session = session
        self.info = rmw.NodeInfo(
            domain_id, str(session.info.zid()), 0, name, rmw.check_namespace(cfg.namespace)
        )
        self._next_id = 1
        self._tokens = [session.liveliness().declare_token(self.info.node_token())]
        self._endpoints: list[RosPublisher | zenoh.Subscriber[None]] = []
        #: The tokens declared, the node's first (for tests and logs).
        self.token_keys = [self.info.node_token()]

    def topic(self, name: str) -> str:
        """``name`` under the node's namespace, fully qualified."""
        return rmw.fully_qualified(self.cfg.namespace, name)

    def _declare(self, kind: str, topic: str, msgtype: str, qos: rmw.Qos) -> str:
        token = self.info.endpoint_token(
            self._next_id,
            kind,
            topic,
            messages.dds_type_name(msgtype),
            type_hash(msgtype, self.cfg),
            qos,
        )
        self._next_id += 1
        self._tokens.append(self._session.liveliness().declare_token(token))
        self.token_keys.append(token)
        return token

    def publisher(
        self, name: str, msgtype: str, qos: rmw.Qos = rmw.DEFAULT_QOS, **zenoh_options: Any
    ) -> RosPublisher:
        """A publisher of ``msgtype`` on topic ``name`` (relative to the namespace)."""
        topic = self.topic(name)
        token = self._declare(rmw.PUBLISHER, topic, msgtype, qos)
        pub = RosPublisher(
            self._session,
            data_key(self.info.domain_id, topic, msgtype, self.cfg),
            rmw.gid_for(token),
            legacy=self.cfg.legacy_attachment,
            **zenoh_options,
        )
        self._endpoints.append(pub)
        return pub

    def advertise(self, name: str, msgtype: str, qos: rmw.Qos = rmw.DEFAULT_QOS) -> str:
        """Declare the token of a publisher of the node that another process (with a session
        of its own) serves; the token's key."""
        return self._declare(rmw.PUBLISHER, self.topic(name), msgtype, qos)

    def subscription(
        self,
        name: str,
        msgtype: str,
        on_sample: Callable[[RosSample], None],
        bad: BadMessages,
        qos: rmw.Qos = rmw.DEFAULT_QOS,
        *,
        domain_id: int | None = None,
        max_bytes: int = MAX_PAYLOAD_BYTES,
    ) -> zenoh.Subscriber[None]:
        """Call ``on_sample`` for each message of ``msgtype`` on topic ``name`` that carries
        a valid attachment and is at most ``max_bytes`` long (others are dropped and counted
        under the topic's name, the longer ones unread).

        ``domain_id`` reads another domain than the node's (the operator's ground truth, which
        never passes through the channel); no token is declared for such a subscription,
        since the node is not in that domain's graph.
        """
        topic = self.topic(name)
        dom = self.info.domain_id if domain_id is None else domain_id
        if domain_id is None:
            self._declare(rmw.SUBSCRIPTION, topic, msgtype, qos)
        label = topic.lstrip("/")

        def callback(sample: zenoh.Sample) -> None:
            if len(sample.payload) > max_bytes:
                bad.drop(label, f"over {max_bytes} bytes")
                return
            raw = sample.attachment
            if raw is None:
                bad.drop(label, "no attachment")
                return
            try:
                att = rmw.decode_attachment(raw.to_bytes())
            except rmw.AttachmentError as exc:
                bad.drop(label, f"bad attachment: {exc}")
                return
            on_sample(RosSample(str(sample.key_expr), sample.payload.to_bytes(), att))

        sub = self._session.declare_subscriber(data_key(dom, topic, msgtype, self.cfg), callback)
        self._endpoints.append(sub)
        return sub

    def close(self) -> None:
        """Undeclare the endpoints and the tokens (the node leaves the graph)."""
        for e in self._endpoints:
            e.undeclare()
        for t in reversed(self._tokens):
            t.undeclare()
        self._endpoints.clear()
        self._tokens.clear()


__all__ = ["RosNode", "RosPublisher", "RosSample", "data_key", "type_hash"]
