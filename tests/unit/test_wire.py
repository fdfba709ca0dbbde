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
    decode_truth,
    encode_cmd_vel,
    encode_pose,
    encode_truth,
)


def test_pose_round_trip() -> None:
    p = Pose(7, 123, 42, 1.5, -2.0, 0.3, 5, tuple(float(i) for i in range(9)))
    assert decode_pose(encode_pose(p)) == p
    m = msgpack.unpackb(encode_pose(p))
    assert m["ver"] == 1 and m["cmd_seq"] == 5 and len(m["cov"]) == 9


def test_truth_batches_round_trip_and_read_as_their_newest_pose() -> None:
    """A truth message carries a batch of poses; a reader that knows only poses
    (``decode_pose``) reads its newest."""
    batch = [Pose(s, 1000 + s, s, 0.1 * s, -0.2 * s, 0.01 * s, s // 3, sender="remote-1")
             for s in range(1, 11)]  # fmt: skip
    payload = encode_truth(batch)
    assert decode_truth(payload) == batch
    assert decode_pose(payload) == batch[-1]
    assert decode_truth(encode_pose(batch[0])) == [batch[0]]  # one pose, as before
    with pytest.raises(ValueError):
        encode_truth([])


@pytest.mark.parametrize(
    "earlier",
    [
        "rows",
        [[1, 2, 3, 0.0, 0.0]],  # short row
        [[1, 2, 3, 0.0, 0.0, float("nan"), -1]],
        [[-1, 2, 3, 0.0, 0.0, 0.0, -1]],
        [[1, 2, 3, "x", 0.0, 0.0, -1]],
        [[1, 2, 3.5, 0.0, 0.0, 0.0, -1]],
        [[1, 2, 3, 0.0, 0.0, 0.0, -1]] * 1000,  # more than a batch may hold
    ],
)
def test_a_malformed_truth_batch_is_refused(earlier: object) -> None:
    m = msgpack.unpackb(encode_pose(Pose(5, 10, 5, 0.0, 0.0, 0.0)))
    m["earlier"] = earlier
    with pytest.raises(WireError):
        decode_truth(msgpack.packb(m))


def test_cmd_round_trip_and_minimal_foreign_client() -> None:
    c = CmdVel(3, 99, 0.25, -0.1, "op-1")
    assert decode_cmd_vel(encode_cmd_vel(c)) == c
    # A client written from docs/protocol.md alone: plain msgpack, no sender.
    raw = msgpack.packb({"ver": 1, "seq": 0, "stamp_ns": 1, "linear": 0.1, "angular": 0})
    assert decode_cmd_vel(raw) == CmdVel(0, 1, 0.1, 0.0, "")
    # A session's end: marked only when set, so older readers see nothing new.
    end = CmdVel(4, 100, 0.0, 0.0, "op-1", end=True)
    assert decode_cmd_vel(encode_cmd_vel(end)) == end
    assert "end" not in msgpack.unpackb(encode_cmd_vel(c))
    with pytest.raises(WireError, match="end"):
        decode_cmd_vel(_cmd(end=1))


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
