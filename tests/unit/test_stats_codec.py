"""The statistics messages of the robot (``remote/out/stats``) and of the channel
(``channel/stats``): round trips with the v1 header, every documented field, unknown
fields tolerated, malformed payloads refused with a reason."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import pytest

from channel.node import LinkStats
from tp_common.wire import (
    ChannelStats,
    ConfigCounters,
    LinkCounters,
    RemoteStats,
    WireError,
    decode_channel_stats,
    decode_remote_stats,
    encode_channel_stats,
    encode_remote_stats,
)

pytestmark = pytest.mark.unit

REMOTE = RemoteStats(
    seq=4,
    stamp_ns=1_800_000_000_000_000_000,
    step=2500,
    period_p50_ms=0.012,
    period_p99_ms=0.31,
    deadline_misses=2,
    cpu_share=0.42,
    section_us={
        "physics": 41.5,
        "pose": 6.0,
        "odom": 3.25,
        "world": 1.0,
        "camera": 0.5,
        "stats": 0.1,
    },
    odom_sent=2500,
    camera_frames=49,
    camera_skipped=1,
    collisions=3,
    watchdog_trips=1,
    estop_latched=True,
    bad_messages=7,
)
#: The fields docs/protocol.md names for the robot's statistics, header included.
REMOTE_FIELDS = {
    "ver", "seq", "stamp_ns", "step", "period_p50_ms", "period_p99_ms", "deadline_misses",
    "cpu_share", "section_us", "odom_sent", "camera_frames", "camera_skipped", "collisions",
    "watchdog_trips", "estop_latched", "bad_messages",
}  # fmt: skip

DOWN = LinkCounters(500, 498, 2, 1, 0, 12.5, 80.5, 950.0)
UP = LinkCounters(1200, 1200, 0, 0, 3, 9.5, 1010.5, 4200.0)
CHANNEL = ChannelStats(9, 1_800_000_000_000_000_000, DOWN, UP, ConfigCounters(2, 1, 5, 0))
#: The fields docs/protocol.md names for each direction and for ``config``.
LINK_FIELDS = {
    "received", "forwarded", "lost", "duplicated", "late", "release_error_p50_us",
    "release_error_p99_us", "release_error_max_us",
}  # fmt: skip
CONFIG_FIELDS = {"updates", "refused", "unchanged", "limited"}


def _raw(encoded: bytes) -> dict[str, Any]:
    m = msgpack.unpackb(encoded)
    assert isinstance(m, dict)
    return m


def _remote(**over: object) -> bytes:
    """The robot's stats as a foreign program would pack them; ``...`` leaves a field out."""
    m = _raw(encode_remote_stats(REMOTE))
    m.update(over)
    return msgpack.packb({k: v for k, v in m.items() if v is not ...})


def _channel(**over: object) -> bytes:
    """The channel's stats, with ``over`` merged in (``a__b`` names ``b`` under ``a``)."""
    m = _raw(encode_channel_stats(CHANNEL))
    for key, value in over.items():
        top, _, sub = key.partition("__")
        target = m[top] if sub else m
        name = sub or top
        if value is ...:
            del target[name]
        else:
            target[name] = value
    return msgpack.packb(m)


def test_remote_stats_round_trip_with_the_header_and_every_documented_field() -> None:
    assert decode_remote_stats(encode_remote_stats(REMOTE)) == REMOTE
    m = _raw(encode_remote_stats(REMOTE))
    assert set(m) == REMOTE_FIELDS
    assert (m["ver"], m["seq"], m["stamp_ns"]) == (1, REMOTE.seq, REMOTE.stamp_ns)
    assert m["estop_latched"] is True and m["bad_messages"] == 7
    assert m["section_us"]["physics"] == 41.5


def test_remote_stats_tolerate_fields_they_do_not_know() -> None:
    payload = _remote(battery_v=24.1, section_us={"physics": 40, "lidar": 3.0})
    s = decode_remote_stats(payload)
    assert s.section_us == {"physics": 40.0, "lidar": 3.0}
    assert s.bad_messages == REMOTE.bad_messages


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1garbage", "not msgpack"),
        (msgpack.packb([1, 2]), "not a map"),
        (_remote(ver=...), "no ver"),
        (_remote(ver=2), "other ver"),
        (_remote(seq=-1), "negative header"),
        (_remote(stamp_ns=...), "bad stamp_ns"),
        (_remote(step=...), "bad step"),
        (_remote(bad_messages=...), "bad bad_messages"),
        (_remote(watchdog_trips=True), "bad watchdog_trips"),
        (_remote(collisions=-1), "negative collisions"),
        (_remote(odom_sent=1.5), "bad odom_sent"),
        (_remote(cpu_share=math.nan), "non-finite cpu_share"),
        (_remote(period_p99_ms="slow"), "bad period_p99_ms"),
        (_remote(estop_latched=1), "bad estop_latched"),
        (_remote(estop_latched=...), "bad estop_latched"),
        (_remote(section_us=[1.0]), "bad section_us"),
        (_remote(section_us={"physics": math.inf}), "non-finite physics"),
        (_remote(section_us={"physics": "fast"}), "bad physics"),
        (_remote(section_us={f"s{i}": 1.0 for i in range(65)}), "bad section_us"),
        (_remote(section_us={"x" * 65: 1.0}), "bad section_us"),
    ],
)
def test_malformed_remote_stats_are_refused(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as exc:
        decode_remote_stats(payload)
    assert exc.value.reason == reason


def test_channel_stats_round_trip_with_the_header_and_every_documented_field() -> None:
    assert decode_channel_stats(encode_channel_stats(CHANNEL)) == CHANNEL
    m = _raw(encode_channel_stats(CHANNEL))
    assert set(m) == {"ver", "seq", "stamp_ns", "downlink", "uplink", "config"}
    assert (m["ver"], m["seq"], m["stamp_ns"]) == (1, CHANNEL.seq, CHANNEL.stamp_ns)
    assert set(m["downlink"]) == set(m["uplink"]) == LINK_FIELDS
    assert m["config"] == {"updates": 2, "refused": 1, "unchanged": 5, "limited": 0}
    assert m["uplink"]["late"] == 3 and m["downlink"]["lost"] == 2


def test_channel_stats_tolerate_fields_they_do_not_know() -> None:
    payload = _channel(robots=3, downlink__reordered=4, config__cached=1)
    assert decode_channel_stats(payload) == CHANNEL


def test_the_channel_s_counters_fit_the_codec_and_its_console_report() -> None:
    link = LinkStats(received=10, lost=1, duplicated=2)
    for error_s in (20e-6, 40e-6, 2e-3):
        link.release.record(error_s)
    counters = link.counters()
    assert (counters.forwarded, counters.late) == (3, 1)
    assert counters.release_error_max_us == pytest.approx(2000.0)
    msg = ChannelStats(0, 1, counters, LinkStats().counters(), ConfigCounters(0, 0, 0, 0))
    assert decode_channel_stats(encode_channel_stats(msg)) == msg
    assert set(link.summary()) == LINK_FIELDS
    assert link.summary()["received"] == 10


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (_channel(ver=...), "no ver"),
        (_channel(ver=0), "other ver"),
        (_channel(seq=...), "bad seq"),
        (_channel(stamp_ns=-5), "negative header"),
        (_channel(downlink=...), "bad downlink"),
        (_channel(uplink=[1, 2]), "bad uplink"),
        (_channel(config=...), "bad config"),
        (_channel(downlink__received=...), "downlink: bad received"),
        (_channel(uplink__lost=-1), "uplink: negative lost"),
        (_channel(uplink__late=False), "uplink: bad late"),
        (
            _channel(downlink__release_error_p99_us=math.nan),
            "downlink: non-finite release_error_p99_us",
        ),
        (_channel(config__limited=...), "config: bad limited"),
        (_channel(config__updates=1.0), "config: bad updates"),
    ],
)
def test_malformed_channel_stats_are_refused(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as exc:
        decode_channel_stats(payload)
    assert exc.value.reason == reason
