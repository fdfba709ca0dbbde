"""ROS 2 mode in the secure deployment: mutual TLS and the router's ACL (issue 31).

The robot, the channel and the operator all speak rmw_zenoh's wire
(``interface = "ros2"``, docs/ros2.md), each with its own identity from the real
``tp-certs``, every one a client of ``tp-router`` with the shipped
``router-tls.json5``. The loop must run as it does on the native keys, and the
ACL must still keep every other identity, and a member on another member's keys,
out: nobody but the channel puts the robot's ``/cmd_vel``, nobody but the channel
puts into the operator's domain, and a stranger reads nothing and is in no graph.
"""

from __future__ import annotations

import json
import re
import subprocess
import threading
import time
from pathlib import Path

import zenoh
from conftest import start, write_config
from test_router import LEG_M, client_session, stop_ok, tls_router_at
from test_security import INTRUDER, certs

from tp_common.config import Ros2Config
from tp_common.ros2 import messages, rmw
from tp_common.ros2.node import data_key

__all__ = ["certs"]  # the module's fixture, from test_security

ROS = Ros2Config()
#: The robot's and the operator's domains (the defaults, which router-tls.json5 names).
ROBOT_DOM, OPERATOR_DOM = ROS.domain_id, ROS.operator_domain_id
TRUTH_KEY = data_key(ROBOT_DOM, "/ground_truth/pose", messages.POSE_STAMPED, ROS)
#: The delayed pose, in the operator's domain (forwarded by the channel).
POSE_KEY = data_key(OPERATOR_DOM, "/pose", messages.POSE_STAMPED, ROS)
#: The robot's command, which the channel alone may put, and the operator's.
ROBOT_CMD_KEY = data_key(ROBOT_DOM, "/cmd_vel", messages.TWIST, ROS)
OPERATOR_CMD_KEY = data_key(OPERATOR_DOM, "/cmd_vel", messages.TWIST, ROS)
#: A forged pose's x (m): the robot never gets there in this run.
FORGED_X = 42.0


def _run_config(tmp_path: Path, ep: str) -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{ep}"
[remote]
interface = "ros2"
plant = "ideal"
[channel]
interface = "ros2"
[channel.downlink.delay]
model = "constant"
mean_s = 0.1
[operator]
interface = "ros2"
out_dir = "{tmp_path / "runs"}"
settle_s = 0.5
[operator.raster]
legs = 1
leg_m = {LEG_M}
""",
    )


def _flags(certs: Path, identity: str, cfg: Path, ep: str) -> list[str]:
    return [
        "--config", str(cfg),
        "--zenoh-config", str(certs / f"{identity}.json5"),
        "--mode", "client",
        "--connect", ep,
    ]  # fmt: skip


class RosProbe:
    """What a session receives of the run's ROS 2 wire: the truth's x, the delayed
    poses' x, and the liveliness tokens of both domains."""

    def __init__(self, session: zenoh.Session) -> None:
        self.truth_x: list[float] = []
        self.pose_x: list[float] = []
        self.tokens: set[str] = set()
        self.other = 0
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(TRUTH_KEY, self._on(self.truth_x)),
            session.declare_subscriber(POSE_KEY, self._on(self.pose_x)),
        ]
        self._lv = session.liveliness().declare_subscriber(
            "@ros2_lv/**", self._on_token, history=True
        )

    def _on(self, into: list[float]):  # type: ignore[no-untyped-def]
        def cb(sample: zenoh.Sample) -> None:
            msg = messages.decode(sample.payload.to_bytes(), messages.POSE_STAMPED)
            with self._lock:
                into.append(messages.pose_from_msg(msg, messages.POSE_STAMPED)[1])

        return cb

    def _on_token(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.tokens.add(str(sample.key_expr))

    def wait_for(self, n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while min(len(self.truth_x), len(self.pose_x)) < n:
            assert time.monotonic() < deadline, (
                f"{len(self.truth_x)} truth and {len(self.pose_x)} delayed poses in {timeout_s} s"
            )
            time.sleep(0.05)


class Everything:
    """The keys of every sample from elsewhere and every token a session receives
    (a stranger must get none but its own tokens)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.keys: set[str] = set()
        self._subs = [
            session.declare_subscriber(f"{d}/**", self._on, allowed_origin=zenoh.Locality.REMOTE)
            for d in (ROBOT_DOM, OPERATOR_DOM)
        ]
        self._lv = session.liveliness().declare_subscriber("@ros2_lv/**", self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        self.keys.add(str(sample.key_expr))


def _twists(session: zenoh.Session, key: str, seconds: float, linear: float) -> None:
    """Put Twists with rmw_zenoh's attachment on ``key`` at 100 Hz, as a ROS 2 node would."""
    gid = rmw.gid_for(f"{key}/{session.info.zid()}")
    payload = messages.encode(messages.twist(linear, 0.0), messages.TWIST)
    pub = session.declare_publisher(key)
    for seq in range(1, int(seconds * 100) + 1):
        att = rmw.encode_attachment(rmw.Attachment(seq, time.time_ns(), gid))
        pub.put(payload, attachment=att)
        time.sleep(0.01)
    pub.undeclare()


def _forged_poses(session: zenoh.Session, key: str) -> None:
    gid = rmw.gid_for(f"{key}/{session.info.zid()}")
    for seq in range(1, 51):
        msg = messages.pose_stamped(time.time_ns(), "map", FORGED_X, 0.0, 0.0)
        att = rmw.encode_attachment(rmw.Attachment(seq, time.time_ns(), gid))
        session.put(key, messages.encode(msg, messages.POSE_STAMPED), attachment=att)
        time.sleep(0.005)


#: An audit line of tp-router: the action, the key and the identity.
_DENIED = re.compile(r"denied (?P<action>\S+) on (?P<key>\S+) by (?P<who>\S+) \(zid (?P<zid>\w+)")


def test_ros2_mode_runs_over_tls_with_the_acl_and_strangers_stay_out(
    certs: Path, tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    with tls_router_at(certs / "router.json5") as (ep, router):
        cfg = _run_config(tmp_path, ep)
        channel = start("channel", *_flags(certs, "channel", cfg, ep))
        procs.append(channel)
        remote = start("remote_site", *_flags(certs, "remote", cfg, ep))
        procs.append(remote)
        watcher = client_session(ep, certs / "operator.json5")
        intruder = client_session(ep, certs / f"{INTRUDER}.json5")
        # The robot's own certificate, as if stolen from it, and the operator's
        # used past the channel: members, on keys that are not theirs.
        stolen = client_session(ep, certs / "remote.json5")
        operator = client_session(ep, certs / "operator.json5")
        attackers = {str(s.info.zid()) for s in (intruder, stolen, operator)}
        try:
            probe = RosProbe(watcher)
            seen_by_intruder = Everything(intruder)
            probe.wait_for(200, timeout_s=60)
            x0 = probe.truth_x[-1]
            # The robot's graph, mirrored into the operator's domain by the channel.
            mirrored = f"@ros2_lv/{OPERATOR_DOM}/"
            assert any(mirrored in t and "/tp_remote/" in t for t in probe.tokens), probe.tokens

            # Nobody but the channel moves the robot: not a stranger, not the
            # robot's own identity, not the operator's past the channel.
            for session in (intruder, stolen, operator):
                _twists(session, ROBOT_CMD_KEY, seconds=0.5, linear=0.3)
            for session in (intruder, stolen):
                _twists(session, OPERATOR_CMD_KEY, seconds=0.5, linear=0.3)
            # Nobody but the channel feeds the operator's display, nor joins its graph.
            for session in (intruder, stolen):
                _forged_poses(session, POSE_KEY)
            fake = (
                f"@ros2_lv/{OPERATOR_DOM}/{stolen.info.zid()}/0/1/MS/%/%/tp_remote/%cmd_vel/"
                f"{messages.dds_type_name(messages.TWIST)}/{messages.type_hash(messages.TWIST)}/"
                "::,10:,:,:,,"
            )
            tokens = [s.liveliness().declare_token(fake) for s in (intruder, stolen)]
            time.sleep(0.5)
            assert abs(probe.truth_x[-1] - x0) < 0.002, (
                "the robot obeyed a command not the channel's"
            )
            assert FORGED_X not in probe.pose_x, (
                "the operator's domain took a pose not the channel's"
            )
            assert fake not in probe.tokens, "a member declared a token in another's domain"
            # A stranger reads nothing: no data, no graph.
            assert seen_by_intruder.keys <= {fake}, seen_by_intruder.keys
            for t in tokens:
                t.undeclare()

            # The loop itself: the operator's node drives the robot over ROS 2.
            op = start("operator_site", *_flags(certs, "operator", cfg, ep))
            procs.append(op)
            _, err = op.communicate(timeout=120)
            assert op.returncode == 0, err
            summary = json.loads(
                next((tmp_path / "runs").iterdir()).joinpath("metrics.json").read_text()
            )
            assert summary["received"]["pose"] > 500, summary["received"]
            assert summary["received"]["truth"] > 50, summary["received"]
            metrics = summary["metrics"]
            assert metrics["asekf"]["rmse_mm"] < 0.5 * metrics["ekf"]["rmse_mm"], metrics
            assert 0.5 * LEG_M < probe.truth_x[-1] - x0 < 1.5 * LEG_M  # it drove the leg
        finally:
            for s in (watcher, intruder, stolen, operator):
                s.close()
        assert "forwarded" in stop_ok(channel)[0]
        assert "steps" in stop_ok(remote)[0]
        _, audit = stop_ok(router)
    # Every request the ACL denied was an attacker's: none of the run's own.
    denied = [m for m in _DENIED.finditer(audit)]
    assert denied, audit
    assert {m["zid"] for m in denied} <= attackers, audit
    assert "not logged" not in audit, audit
