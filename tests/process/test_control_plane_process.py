"""The channel's control plane cannot starve its data plane: a flood of
``channel/config`` requests at 1,000/s for 5 s, while poses flow down at 500 Hz
and commands up at 50 Hz through the real tp-channel and tp-remote, costs no
pose rate, opens no feedback gap and trips no watchdog; the flood is refused
with clear error replies and the channel still applies a real change.

Every process is a client of one tp-router, as in the secure deployment: the
channel's queries and its data then share one link, the case where a slow
query handler held up the data behind it."""

from __future__ import annotations

import itertools
import json
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import zenoh
from conftest import MachineStalls, free_port, start, write_config
from test_router import client_session, wait_listening

from tp_common.wire import CmdVel, encode_cmd_vel

ROOT = "tp/robot1"


#: Each way (s).
DELAY_S = 0.05


#: A request that changes nothing: the uplink as it is.
NOOP = json.dumps({"uplink": {"delay": {"model": "constant", "mean_s": DELAY_S}}})


FLOOD_HZ = 1000.0


FLOOD_S = 5.0


POSE_HZ = 500.0


#: The operator's default feedback timeout: a longer gap between poses is "feedback lost".
FEEDBACK_TIMEOUT_S = 0.05


def _config(tmp_path: Path, endpoint: str) -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
camera_rate_hz = 0.0
[channel.downlink.delay]
model = "constant"
mean_s = {DELAY_S}
[channel.uplink.delay]
model = "constant"
mean_s = {DELAY_S}
""",
    )


class Watch:
    """Pose arrivals at the operator's key, and the robot's and channel's stats."""

    def __init__(self, session: zenoh.Session) -> None:
        self.arrivals: list[float] = []
        self.remote: dict[str, object] = {}
        self.channel: dict[str, object] = {}
        self._subs = [
            session.declare_subscriber(
                f"{ROOT}/operator/in/pose", lambda s: self.arrivals.append(time.monotonic())
            ),
            session.declare_subscriber(f"{ROOT}/remote/out/stats", self._on_remote),
            session.declare_subscriber(f"{ROOT}/channel/stats", self._on_channel),
        ]

    def _on_remote(self, s: zenoh.Sample) -> None:
        self.remote = msgpack.unpackb(s.payload.to_bytes())

    def _on_channel(self, s: zenoh.Sample) -> None:
        self.channel = msgpack.unpackb(s.payload.to_bytes())


def _drive(session: zenoh.Session, stop: threading.Event) -> None:
    """Commands at 50 Hz, as a teleop node sends them (the robot holds the last)."""
    pub = session.declare_publisher(f"{ROOT}/operator/out/cmd_vel")
    seq = 0
    t = time.monotonic()
    while not stop.is_set():
        pub.put(encode_cmd_vel(CmdVel(seq, time.time_ns(), 0.05, 0.2, "test-operator")))
        seq += 1
        t += 0.02
        time.sleep(max(0.0, t - time.monotonic()))


def _query(session: zenoh.Session, payload: str | None = None) -> tuple[bool, str]:
    replies = list(session.get(f"{ROOT}/channel/config", payload=payload, timeout=5.0))
    assert len(replies) == 1, replies
    r = replies[0]
    if r.ok is not None:
        return True, r.ok.payload.to_string()
    assert r.err is not None
    return False, r.err.payload.to_string()


def test_a_reconfiguration_flood_does_not_starve_the_loop(
    tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = str(_config(tmp_path, endpoint))
    router = start("tp_common.router", "--listen", endpoint)
    procs.append(router)
    wait_listening("127.0.0.1", port, router)
    flags = ["--config", cfg, "--mode", "client", "--connect", endpoint]
    procs.append(start("channel", *flags))
    procs.append(start("remote_site", *flags))
    session = client_session(endpoint)
    flooder = client_session(endpoint)
    stop = threading.Event()
    try:
        watch = Watch(session)
        deadline = time.monotonic() + 30
        while len(watch.arrivals) < 500 and time.monotonic() < deadline:
            time.sleep(0.05)
        driver = threading.Thread(target=_drive, args=(session, stop), daemon=True)
        driver.start()
        time.sleep(2.0)  # driving; the first stats are in
        trips_before = watch.remote["watchdog_trips"]

        replies: dict[str, int] = {}
        lock = threading.Lock()

        def on_reply(reply: zenoh.Reply) -> None:
            text = "ok" if reply.ok is not None else reply.err.payload.to_string()  # type: ignore[union-attr]
            with lock:
                replies[text] = replies.get(text, 0) + 1

        stalls = MachineStalls()
        t0 = t = time.monotonic()
        sent = 0
        while t < t0 + FLOOD_S:
            flooder.get(f"{ROOT}/channel/config", on_reply, payload=NOOP, timeout=5.0)
            sent += 1
            t += 1.0 / FLOOD_HZ
            time.sleep(max(0.0, t - time.monotonic()))
        t1 = time.monotonic()
        stalls.stop()
        # A real change goes through once the buckets have refilled a little (the
        # flood and this session are both anonymous requesters), and takes effect.
        time.sleep(0.5)
        ok, text = _query(session, json.dumps({"uplink": {"delay": {"mean_s": 0.06}}}))
        assert ok, text
        assert json.loads(text)["uplink"]["delay"]["mean_s"] == 0.06
        time.sleep(2.5)  # the stats of the flood's last second are out
        stop.set()
        driver.join(2)
        trips_after = watch.remote["watchdog_trips"]
        control = watch.channel["config"]
    finally:
        stop.set()
        flooder.close()
        session.close()

    arrivals = [a for a in watch.arrivals if t0 <= a <= t1]
    windows = [sum(1 for a in arrivals if s <= a < s + 1.0) for s in (t0 + k for k in range(4))]
    assert min(windows) >= 0.95 * POSE_HZ, windows
    longest_gap = max(b - a for a, b in itertools.pairwise(arrivals))
    # No feedback lost to the flood: no gap beyond the operator's timeout, but
    # for what the machine itself stalled meanwhile (measured beside it).
    machine_s = stalls.longest_s(t0, t1)
    assert longest_gap < FEEDBACK_TIMEOUT_S + machine_s, (longest_gap, machine_s)
    assert trips_after == trips_before, (trips_before, trips_after)
    # Every query got an answer; most were refused, with a reply that says why.
    with lock:
        answered = dict(replies)
    assert sum(answered.values()) == sent, answered
    refused = {k: n for k, n in answered.items() if k != "ok"}
    assert set(refused) <= {
        "rate limited: too many channel/config requests",
        "busy: too many channel/config requests queued",
    }, refused
    assert sum(refused.values()) > 0.9 * sent, answered
    assert control["limited"] == sum(refused.values())
    assert control["updates"] == 1  # the real change; the no-ops changed nothing
