"""The robot as a ROS 2 node (``[remote] interface = "ros2"``), seen by a client that uses only
Zenoh and rosbags, no project code: the wire of a stock rmw_zenoh node (docs/ros2.md)."""

from __future__ import annotations

import json
import re
import signal
import struct
import subprocess
import threading
import time
from pathlib import Path

import zenoh
from conftest import start, write_config
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


def _key(topic: str, msgtype: str, domain: int = 0) -> str:
    pkg, kind, name = msgtype.split("/")
    return f"{domain}/{topic}/{pkg}::{kind}::dds_::{name}_/{TS.hash_rihs01(msgtype)}"


class RosClient:
    """A bare Zenoh session that listens on the robot's endpoint and reads its ROS 2 wire."""

    def __init__(self, endpoint: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.tokens: set[str] = set()
        self.gone: set[str] = set()
        self.msgs: dict[str, list[tuple[object, bytes]]] = {}
        self.session.liveliness().declare_subscriber("@ros2_lv/0/**", self._on_token, history=True)
        for topic, msgtype in (
            ("pose", "geometry_msgs/msg/PoseStamped"),
            ("odom", "nav_msgs/msg/Odometry"),
            ("ground_truth/pose", "geometry_msgs/msg/PoseStamped"),
            ("camera/image_raw", "sensor_msgs/msg/Image"),
        ):
            self.msgs[topic] = []
            self.session.declare_subscriber(_key(topic, msgtype), self._on(topic, msgtype))

    def _on_token(self, s: zenoh.Sample) -> None:
        with self.lock:
            if s.kind == zenoh.SampleKind.PUT:
                self.tokens.add(str(s.key_expr))
            else:
                self.gone.add(str(s.key_expr))

    def _on(self, topic: str, msgtype: str):  # type: ignore[no-untyped-def]
        def cb(s: zenoh.Sample) -> None:
            att = s.attachment.to_bytes() if s.attachment is not None else b""
            msg = TS.deserialize_cdr(s.payload.to_bytes(), msgtype)
            with self.lock:
                self.msgs[topic].append((msg, att))

        return cb

    def wait(self, topic: str, n: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.msgs[topic]) >= n:
                    return
            time.sleep(0.05)
        raise AssertionError(f"only {len(self.msgs[topic])} messages on /{topic}")

    def truth_x(self) -> float:
        with self.lock:
            return float(self.msgs["ground_truth/pose"][-1][0].pose.position.x)  # type: ignore[attr-defined]


def test_a_plain_zenoh_client_sees_and_drives_the_ros2_robot(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
interface = "ros2"
plant = "ideal"
camera_rate_hz = 5.0
""",
    )
    client = RosClient(endpoint)
    try:
        remote = start("remote_site", "--config", str(cfg))
        procs.append(remote)
        client.wait("pose", 500)
        client.wait("ground_truth/pose", 20)
        client.wait("odom", 20)
        client.wait("camera/image_raw", 2)

        # Every message carries the 33-byte attachment, seq counting up by one from 1.
        with client.lock:
            poses = list(client.msgs["pose"])
            frame, frame_att = client.msgs["camera/image_raw"][-1]
        seqs = [struct.unpack_from("<q", att)[0] for _, att in poses]
        assert all(len(att) == 33 and att[16] == 0x10 for _, att in poses)
        assert seqs[0] >= 1 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        # header.stamp is the measurement time: at most a few ms before the attachment's stamp.
        msg, att = poses[-1]
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec  # type: ignore[attr-defined]
        sent_ns = struct.unpack_from("<q", att, 8)[0]
        assert 0 <= sent_ns - stamp_ns < 50_000_000
        assert msg.header.frame_id == "map"  # type: ignore[attr-defined]
        assert len(frame_att) == 33
        assert (frame.height, frame.width, frame.encoding) == (120, 160, "rgb8")  # type: ignore[attr-defined]
        assert len(frame.data) == 3 * 160 * 120  # type: ignore[attr-defined]

        # The node and endpoint tokens of a stock rmw_zenoh node.
        with client.lock:
            tokens = set(client.tokens)
        zid = "[0-9a-f]{1,32}"
        node = [t for t in tokens if re.fullmatch(f"@ros2_lv/0/{zid}/0/0/NN/%/%/tp_remote", t)]
        assert len(node) == 1, tokens
        prefix = node[0].rsplit("/NN/", 1)[0].rsplit("/", 1)[0]  # @ros2_lv/0/<zid>/0
        sub = f"/MS/%/%/tp_remote/%cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}/"
        assert any(
            t.startswith(prefix) and sub in t and t.endswith("/::,10:,:,:,,") for t in tokens
        )
        for topic, msgtype in (
            ("%pose", "geometry_msgs/msg/PoseStamped"),
            ("%odom", "nav_msgs/msg/Odometry"),
            ("%ground_truth%pose", "geometry_msgs/msg/PoseStamped"),
            ("%camera%image_raw", "sensor_msgs/msg/Image"),
        ):
            pkg, kind, name = msgtype.split("/")
            part = f"/MP/%/%/tp_remote/{topic}/{pkg}::{kind}::dds_::{name}_/"
            assert any(part + TS.hash_rihs01(msgtype) + "/" in t for t in tokens), (topic, tokens)

        # Twists with the attachment move it; a Twist without one is dropped (as rmw_zenoh
        # drops it), as is one that is not CDR.
        twist_key = _key("cmd_vel", "geometry_msgs/msg/Twist")
        Twist = TS.types["geometry_msgs/msg/Twist"]
        Vector3 = TS.types["geometry_msgs/msg/Vector3"]
        payload = bytes(
            TS.serialize_cdr(
                Twist(linear=Vector3(x=0.2, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=0.0)),
                "geometry_msgs/msg/Twist",
            )
        )
        assert payload[:4] == b"\x00\x01\x00\x00"
        pub = client.session.declare_publisher(twist_key)
        gid = bytes(range(16))
        x0 = client.truth_x()
        for _ in range(50):
            pub.put(payload)  # no attachment
            pub.put(
                b"\x00\x01\x00\x00junk", attachment=struct.pack("<qqB", 1, time.time_ns(), 16) + gid
            )
            time.sleep(0.02)
        time.sleep(0.3)
        assert abs(client.truth_x() - x0) < 0.002

        for seq in range(1, 51):  # 1 s at 50 Hz, 0.2 m/s
            pub.put(payload, attachment=struct.pack("<qqB", seq, time.time_ns(), 16) + gid)
            time.sleep(0.02)
        time.sleep(0.6)  # the watchdog (0.25 s) brakes it once they stop
        x1 = client.truth_x()
        assert 0.1 < x1 - x0 < 0.3, x1 - x0
        # The odometry saw it: 0.2 m/s forward from the encoders, in odom -> base_link.
        with client.lock:
            odom = [msg for msg, _ in client.msgs["odom"]]
        v = max(o.twist.twist.linear.x for o in odom)  # type: ignore[attr-defined]
        assert 0.18 < v < 0.22, v
        assert (odom[-1].header.frame_id, odom[-1].child_frame_id) == ("odom", "base_link")  # type: ignore[attr-defined]
        assert odom[-1].pose.pose.position.x - x0 > 0.1  # type: ignore[attr-defined]
        time.sleep(0.5)
        assert abs(client.truth_x() - x1) < 0.002  # stopped

        remote.send_signal(signal.SIGINT)
        out, err = remote.communicate(timeout=30)
        assert remote.returncode == 0, err
        # The dropped ones were counted and reported.
        assert "'cmd_vel: no attachment': 50" in out, out
        assert "'cmd_vel: malformed geometry_msgs/msg/Twist (8 bytes)': 50" in out, out
        time.sleep(0.5)
        with client.lock:
            assert node[0] in client.gone  # the node left the graph
    finally:
        client.session.close()
