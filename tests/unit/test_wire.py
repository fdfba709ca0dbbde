"""The wire contract v1: round trips, and every malformed payload refused with a reason."""

from __future__ import annotations

import logging
import math

import msgpack
import pytest

from tp_common.wire import (
    BadMessages,
    CmdVel,
    Pose,
    WireError,
    decode_cmd_vel,
    decode_pose,
    encode_cmd_vel,
    encode_pose,
)


def test_pose_round_trip() -> None:
    p = Pose(7, 123, 42, 1.5, -2.0, 0.3, 5, tuple(float(i) for i in range(9)))
    assert decode_pose(encode_pose(p)) == p
    m = msgpack.unpackb(encode_pose(p))
    assert m["ver"] == 1 and m["cmd_seq"] == 5 and len(m["cov"]) == 9


def test_cmd_round_trip_and_minimal_foreign_client() -> None:
    c = CmdVel(3, 99, 0.25, -0.1, "op-1")
    assert decode_cmd_vel(encode_cmd_vel(c)) == c
    # A client written from docs/protocol.md alone: plain msgpack, no sender.
    raw = msgpack.packb({"ver": 1, "seq": 0, "stamp_ns": 1, "linear": 0.1, "angular": 0})
    assert decode_cmd_vel(raw) == CmdVel(0, 1, 0.1, 0.0, "")


def _cmd(**over: object) -> bytes:
    m: dict[str, object] = {"ver": 1, "seq": 1, "stamp_ns": 1, "linear": 0.1, "angular": 0.0}
    m.update(over)
    return msgpack.packb({k: v for k, v in m.items() if v is not ...})


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1garbage", "not msgpack"),
        (msgpack.packb([1, 2, 3]), "not a map"),
        (_cmd(ver=2), "other ver"),
        (_cmd(ver=...), "no ver"),
        (_cmd(linear=math.nan), "non-finite linear"),
        (_cmd(angular=math.inf), "non-finite angular"),
        (_cmd(linear="fast"), "bad linear"),
        (_cmd(linear=...), "bad linear"),
        (_cmd(seq=-1), "negative header"),
        (_cmd(seq=1.5), "bad seq"),
        (_cmd(linear=True), "bad linear"),
        (_cmd()[:-3], "not msgpack"),
        (b"\x00" * (2 << 20), "too large"),
    ],
)
def test_malformed_commands_are_refused(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as info:
        decode_cmd_vel(payload)
    assert info.value.reason == reason


def test_malformed_poses_are_refused() -> None:
    good = msgpack.unpackb(encode_pose(Pose(1, 1, 1, 0.0, 0.0, 0.0)))
    for key, value in [("x", math.nan), ("step", None), ("cov", [1.0] * 8), ("cov", ["a"] * 9),
                       ("cmd_seq", 1.0), ("yaw", -math.inf)]:  # fmt: skip
        bad = dict(good, **{key: value})
        with pytest.raises(WireError):
            decode_pose(msgpack.packb(bad))


def test_bad_messages_are_counted_and_warnings_rate_limited(
    caplog: pytest.LogCaptureFixture,
) -> None:
    bad = BadMessages(logging.getLogger("t"), interval_s=60.0)
    with caplog.at_level(logging.WARNING):
        for _ in range(1000):
            bad.drop("cmd_vel", "not msgpack")
    assert bad.total == 1000
    assert bad.summary() == {"cmd_vel: not msgpack": 1000}
    assert len(caplog.records) == 1
