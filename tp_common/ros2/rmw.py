"""The rmw_zenoh wire, in one place: data keys, the attachment, liveliness tokens, QoS strings.

What a process must put on Zenoh to be a ROS 2 node to ``rmw_zenoh_cpp`` (Jazzy >= 0.2.4,
Kilted and Rolling >= 0.6.0), checked against its sources (``liveliness_utils.cpp``,
``attachment_helpers.cpp``, ``docs/design.md``) and pinned by ``tests/unit/test_ros2_rmw.py``
with the strings and bytes of issue 15. The messages themselves (CDR through ``rosbags``, type
names and RIHS01 hashes) are :mod:`tp_common.ros2.messages`.

Data key (one per topic and type; a subscriber declares the exact key, so a wrong type name or
hash means no data)::

    <domain_id>/<topic, no leading or trailing slash>/<pkg>::msg::dds_::<Type>_/<RIHS01_...>

Attachment, on every message (rmw_zenoh subscribers drop a sample without one): 33 bytes, little
endian, as zenoh-ext's serializer writes ``(int64, int64, [u8; 16])``: the publisher's sequence
number counting from 1, the source timestamp (ns since the epoch), the gid's length as LEB128
(``0x10``) and the 16-byte gid.

Liveliness tokens (the ROS graph: ``ros2 node list``, ``ros2 topic list``)::

    @ros2_lv/<dom>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<node>
    @ros2_lv/<dom>/<zid>/<nid>/<eid>/{MP|MS|SS|SC}/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/<qos>

with every ``/`` of the enclave, namespace, node and topic name turned into ``%`` and an empty
one written ``%``; ``zid`` the Zenoh session id as Zenoh prints it (lowercase hex).

Older robots (docs/ros2.md): Jazzy < 0.2.4 and Humble < 0.1.2 wrote a keyed attachment
(``"sequence_number"``, int64, ``"source_timestamp"``, int64, ``"source_gid"``, 16 bytes);
:func:`decode_attachment` reads both and :func:`encode_legacy_attachment` writes the old one.
Humble has no type hashes: its keys carry :data:`HUMBLE_TYPE_HASH` instead.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

#: Liveliness admin space of rmw_zenoh.
ADMIN_SPACE = "@ros2_lv"
#: Entity kinds in a token: node, message publisher and subscription, service server and client.
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
ENDPOINT_KINDS = (PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT)
#: What a ``/`` of a name becomes in a token, and what an empty name is written as.
SLASH_REPLACEMENT = "%"
#: The hash field of a Humble robot's keys (Humble has no REP 2011 type hashes).
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
#: Bytes in a gid (``RMW_GID_STORAGE_SIZE`` as rmw_zenoh sends it).
GID_BYTES = 16
#: Bytes of the attachment rmw_zenoh (Jazzy >= 0.2.4) writes.
ATTACHMENT_BYTES = 33

_RIHS01 = re.compile(r"RIHS01_[0-9a-f]{64}")
_ATTACHMENT = struct.Struct(f"<qqB{GID_BYTES}s")
_INT64 = struct.Struct("<q")


class AttachmentError(ValueError):
    """Bytes that are no rmw_zenoh attachment; ``str()`` says why in a few words."""


# ---------------------------------------------------------------------------------------------
# names and data keys


def fully_qualified(namespace: str, name: str) -> str:
    """A ROS name under ``namespace``: ``("", "cmd_vel")`` -> ``/cmd_vel``,
    ``("robot1", "/cmd_vel")`` -> ``/robot1/cmd_vel``. A name is relative to the namespace
    whether or not it starts with ``/`` (the robot's topics always live under its namespace).

    Raises
    ------
    ValueError
        On an empty name, an empty segment (``a//b``) or a character ROS 2 names cannot hold.
    """
    parts = name.strip("/").split("/")
    if any(not _NAME_SEGMENT.fullmatch(p) for p in parts):
        raise ValueError(f"not a ROS 2 name: {name!r}")
    return check_namespace(namespace) + "/" + "/".join(parts)


#: A segment of a ROS 2 name: letters, digits and underscores, not starting with a digit.
_NAME_SEGMENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def check_namespace(namespace: str) -> str:
    """``namespace`` as a ROS 2 node namespace (``""`` or ``/robot1``, ``robot1`` -> ``/robot1``).

    Raises
    ------
    ValueError
        With a short reason, if a segment is no valid ROS 2 name.
    """
    parts = [p for p in namespace.strip("/").split("/")]
    if parts == [""]:
        return ""
    if any(not _NAME_SEGMENT.fullmatch(p) for p in parts):
        raise ValueError(f"not a ROS 2 namespace: {namespace!r}")
    return "/" + "/".join(parts)


def check_type_hash(type_hash: str) -> str:
    """``type_hash`` if it is ``RIHS01_`` and 64 lowercase hex digits, or Humble's placeholder."""
    if type_hash != HUMBLE_TYPE_HASH and not _RIHS01.fullmatch(type_hash):
        raise ValueError(f"not a RIHS01 type hash: {type_hash!r}")
    return type_hash


def data_key(domain_id: int, topic: str, dds_type: str, type_hash: str) -> str:
    """The Zenoh key a ROS 2 topic's messages travel on.

    Parameters
    ----------
    domain_id : the ROS domain (``ROS_DOMAIN_ID``), >= 0.
    topic : the fully qualified topic name (``/cmd_vel``, ``/robot1/cmd_vel``).
    dds_type : the type's DDS name (``geometry_msgs::msg::dds_::Twist_``).
    type_hash : ``RIHS01_<64 hex>`` (or :data:`HUMBLE_TYPE_HASH`).

    rmw_zenoh strips one leading and one trailing slash and keeps the inner ones, so a namespace
    adds key segments (``0/robot1/cmd_vel/...``).
    """
    if domain_id < 0:
        raise ValueError(f"domain id must be >= 0, not {domain_id}")
    name = topic[1:] if topic.startswith("/") else topic
    name = name[:-1] if name.endswith("/") else name
    return f"{domain_id}/{name}/{dds_type}/{check_type_hash(type_hash)}"


# ---------------------------------------------------------------------------------------------
# the attachment


@dataclass(frozen=True, slots=True)
class Attachment:
    """What rmw_zenoh attaches to every message.

    Attributes
    ----------
    seq : the publisher's sequence number, 1 for its first message.
    source_timestamp_ns : when the message was published (ns since the Unix epoch).
    gid : the publisher's 16-byte global id.
    """

    seq: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(a: Attachment) -> bytes:
    """The 33 bytes of ``a``: int64 seq, int64 stamp (LE), ``0x10``, the gid."""
    if len(a.gid) != GID_BYTES:
        raise ValueError(f"a gid has {GID_BYTES} bytes, not {len(a.gid)}")
    return _ATTACHMENT.pack(a.seq, a.source_timestamp_ns, GID_BYTES, a.gid)


def encode_legacy_attachment(a: Attachment) -> bytes:
    """``a`` in the keyed format of Jazzy < 0.2.4 and Humble < 0.1.2: each key a LEB128-length
    prefixed string, the integers int64 LE, the gid length-prefixed."""
    if len(a.gid) != GID_BYTES:
        raise ValueError(f"a gid has {GID_BYTES} bytes, not {len(a.gid)}")
    return b"".join(
        (
            _leb_str(b"sequence_number"),
            _INT64.pack(a.seq),
            _leb_str(b"source_timestamp"),
            _INT64.pack(a.source_timestamp_ns),
            _leb_str(b"source_gid"),
            bytes((GID_BYTES,)),
            a.gid,
        )
    )


def _leb_str(s: bytes) -> bytes:
    # Keys are short (< 128 bytes): their LEB128 length is one byte.
    return bytes((len(s),)) + s


_LEGACY = encode_legacy_attachment(Attachment(0, 0, bytes(GID_BYTES)))


def decode_attachment(data: bytes) -> Attachment:
    """The attachment in ``data``, of the current format or the legacy keyed one.

    Raises
    ------
    AttachmentError
        If ``data`` is neither (wrong length, a gid length other than 16, unknown keys).
    """
    if len(data) == ATTACHMENT_BYTES:
        seq, stamp, gid_len, gid = _ATTACHMENT.unpack(data)
        if gid_len != GID_BYTES:
            raise AttachmentError(f"gid length byte {gid_len:#04x}, not 0x10")
        return Attachment(seq, stamp, gid)
    if len(data) == len(_LEGACY):
        return _decode_legacy(data)
    raise AttachmentError(f"{len(data)} bytes, not {ATTACHMENT_BYTES}")


def _decode_legacy(data: bytes) -> Attachment:
    fields: list[bytes] = []
    pos = 0
    for key in (b"sequence_number", b"source_timestamp", b"source_gid"):
        head = _leb_str(key)
        if data[pos : pos + len(head)] != head:
            raise AttachmentError(f"no {key.decode()} where the legacy format has it")
        pos += len(head)
        if key == b"source_gid":
            if data[pos] != GID_BYTES:
                raise AttachmentError(f"gid length byte {data[pos]:#04x}, not 0x10")
            fields.append(data[pos + 1 : pos + 1 + GID_BYTES])
        else:
            fields.append(data[pos : pos + 8])
            pos += 8
    return Attachment(_INT64.unpack(fields[0])[0], _INT64.unpack(fields[1])[0], fields[2])


def gid_for(token_key: str) -> bytes:
    """A publisher's 16-byte gid, derived from its liveliness token so that it is unique in the
    graph and stable for the endpoint's life. (rmw_zenoh derives its own from the endpoint in
    its own way; receivers treat the gid as opaque, so how it is made does not matter.)"""
    return hashlib.sha256(token_key.encode()).digest()[:GID_BYTES]


# ---------------------------------------------------------------------------------------------
# QoS and liveliness tokens

#: ``rmw_qos_*_policy_e`` values (rmw/types.h).
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC, MANUAL_BY_TOPIC = 1, 3
#: ``RMW_DURATION_INFINITE`` as (s, ns).
INFINITE = (9223372036, 854775807)


@dataclass(frozen=True)
class Qos:
    """A ROS 2 QoS profile, as rmw_zenoh encodes it in an endpoint's token.

    Every field defaults to rmw_zenoh's own default profile (``qos.cpp``: reliable, volatile,
    keep last, depth 42, infinite deadline, lifespan and lease, automatic liveliness), and a
    field equal to its default is written empty. Durations are (s, ns).
    """

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = INFINITE
    lifespan: tuple[int, int] = INFINITE
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] = INFINITE


#: ``rclcpp::QoS(10)`` / ``rclpy``'s depth 10: what most ROS 2 nodes declare.
DEFAULT_QOS = Qos(depth=10)
#: ``rclcpp::SensorDataQoS()``: best effort, depth 5 (cameras, scans).
SENSOR_QOS = Qos(reliability=BEST_EFFORT, depth=5)


def qos_string(q: Qos) -> str:
    """``REL:DUR:HIST,DEPTH:DL_S,DL_NS:LS_S,LS_NS:LIV,LEASE_S,LEASE_NS``, defaults empty.

    Depth 10 and the rest default: ``::,10:,:,:,,``.
    """
    d = Qos()

    def f(value: int, default: int) -> str:
        return "" if value == default else str(value)

    return ":".join(
        (
            f(q.reliability, d.reliability),
            f(q.durability, d.durability),
            f"{f(q.history, d.history)},{f(q.depth, d.depth)}",
            f"{f(q.deadline[0], d.deadline[0])},{f(q.deadline[1], d.deadline[1])}",
            f"{f(q.lifespan[0], d.lifespan[0])},{f(q.lifespan[1], d.lifespan[1])}",
            f"{f(q.liveliness, d.liveliness)},{f(q.lease[0], d.lease[0])},"
            f"{f(q.lease[1], d.lease[1])}",
        )
    )


def mangle(name: str) -> str:
    """A name as a token holds it: every ``/`` becomes ``%``; empty (or ``/``) is ``%``."""
    if name in ("", "/"):
        return SLASH_REPLACEMENT
    return name.replace("/", SLASH_REPLACEMENT)


@dataclass(frozen=True)
class NodeInfo:
    """A ROS 2 node as the graph knows it.

    Attributes
    ----------
    domain_id : the ROS domain.
    zid : its Zenoh session's id, as ``str(session.info.zid())`` prints it (lowercase hex).
    node_id : the node's entity id in its session (decimal counter).
    name : the node's name (``tp_remote``).
    namespace : ``""`` or ``/robot1``.
    enclave : the security enclave, ``""`` when none.
    """

    domain_id: int
    zid: str
    node_id: int
    name: str
    namespace: str = ""
    enclave: str = ""

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (
            f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
            f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}"
        )

    def node_token(self) -> str:
        """``@ros2_lv/<dom>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<node>``."""
        return self._prefix(self.node_id, NODE)

    def endpoint_token(
        self, entity_id: int, kind: str, topic: str, dds_type: str, type_hash: str, qos: Qos
    ) -> str:
        """The token of one of its endpoints: the node's, then ``<topic>/<type>/<hash>/<qos>``.

        ``topic`` is fully qualified (``/cmd_vel``); ``kind`` one of :data:`ENDPOINT_KINDS`.
        """
        if kind not in ENDPOINT_KINDS:
            raise ValueError(f"endpoint kind {kind!r}, not one of {ENDPOINT_KINDS}")
        return (
            f"{self._prefix(entity_id, kind)}/{mangle(topic)}/{dds_type}/"
            f"{check_type_hash(type_hash)}/{qos_string(qos)}"
        )


__all__ = [
    "ADMIN_SPACE",
    "ATTACHMENT_BYTES",
    "DEFAULT_QOS",
    "GID_BYTES",
    "HUMBLE_TYPE_HASH",
    "SENSOR_QOS",
    "Attachment",
    "AttachmentError",
    "NodeInfo",
    "Qos",
    "check_namespace",
    "check_type_hash",
    "data_key",
    "decode_attachment",
    "encode_attachment",
    "encode_legacy_attachment",
    "fully_qualified",
    "gid_for",
    "mangle",
    "qos_string",
]
