"""Time to build, encode and decode each ROS 2 message type of tp_common/ros2/messages.py.

The robot publishes /pose at its step rate (500 Hz) in ROS 2 mode, and the operator decodes
it at that rate: the per-message cost is what those loops pay. Printed: microseconds per
message (median of several repeats), and the share of one core at 500 Hz.

    python benchmarks/ros2_messages.py
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# Run from anywhere without this folder shadowing a package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

import numpy as np

from tp_common.ros2 import messages as m

STAMP_NS = 1_765_800_000_123_456_789


def _us(fn: Callable[[], object], n: int) -> float:
    """Median over 5 repeats of the time of one call (µs)."""
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(runs)


def _row(msgtype: str, build: Callable[[], object], n: int) -> None:
    """Print one type's costs."""
    msg = build()
    data = m.encode(msg, msgtype)
    decoded = m.decode(data, msgtype)
    if msgtype in m.POSE_TYPES:
        read: Callable[[], object] = lambda: m.pose_from_msg(decoded, msgtype)  # noqa: E731
    elif msgtype in m.TWIST_TYPES:
        read = lambda: m.twist_from_msg(decoded, msgtype)  # noqa: E731
    else:
        read = lambda: m.image_from_msg(decoded)  # noqa: E731
    t_build = _us(build, n)
    t_enc = _us(lambda: m.encode(msg, msgtype), n)
    t_dec = _us(lambda: m.decode(data, msgtype), n)
    t_read = _us(read, n)
    publish = (t_build + t_enc) * 500 * 1e-4  # % of one core at 500 Hz
    receive = (t_dec + t_read) * 500 * 1e-4
    print(
        f"{msgtype:<46} {t_build:7.2f} {t_enc:7.2f} {t_dec:7.2f} {t_read:7.2f}  "
        f"publish {publish:.2f} %, receive {receive:.2f} % of a core ({len(data)} B)"
    )


def main() -> int:
    cov = np.diag([1e-4, 1e-4, 1e-5])
    rgb = np.zeros((120, 160, 3), dtype=np.uint8)
    cases: list[tuple[str, Callable[[], object], int]] = [
        (m.TWIST, lambda: m.twist(0.3, 0.5), 20000),
        (m.TWIST_STAMPED, lambda: m.twist_stamped(STAMP_NS, "base_link", 0.3, 0.5), 20000),
        (m.POSE_STAMPED, lambda: m.pose_stamped(STAMP_NS, "map", 1.0, 2.0, 0.3), 20000),
        (
            m.POSE_WITH_COVARIANCE_STAMPED,
            lambda: m.pose_with_covariance_stamped(STAMP_NS, "map", 1.0, 2.0, 0.3, cov),
            10000,
        ),
        (
            m.ODOMETRY,
            lambda: m.odometry(STAMP_NS, "odom", "base_link", 1.0, 2.0, 0.3, 0.3, 0.5),
            10000,
        ),
        (m.IMAGE, lambda: m.image(STAMP_NS, "camera_link", rgb), 2000),
    ]
    print(f"{'type':<46} {'build':>7} {'encode':>7} {'decode':>7} {'read':>7}  µs; 500 Hz")
    for msgtype, build, n in cases:
        _row(msgtype, build, n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
