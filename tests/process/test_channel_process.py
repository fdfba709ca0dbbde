"""The real ``tp-channel``: it releases at the configured delays, reconfigures and
refuses bad requests over ``channel/config``, and serves many robots, each with
its own keys, models and counters."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import start, write_config, zenoh_client
from test_channel import _ks

from tp_common.model.delays import make_delay


class Receiver:
    """Counts the delays (arrival - stamp) of messages on a key."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.delays: list[float] = []
        self.seqs: list[int] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        m = msgpack.unpackb(s.payload.to_bytes())
        with self._lock:
            self.delays.append((time.time_ns() - m["stamp_ns"]) * 1e-9)
            self.seqs.append(m["seq"])


def _publish(session: zenoh.Session, key: str, n: int, rate_hz: float) -> None:
    pub = session.declare_publisher(key)
    period = 1.0 / rate_hz
    t = time.monotonic()
    for seq in range(n):
        pub.put(msgpack.packb({"ver": 1, "seq": seq, "stamp_ns": time.time_ns()}))
        t += period
        time.sleep(max(0.0, t - time.monotonic()))


def _channel(tmp_path: Path, endpoint: str, downlink_delay: str) -> subprocess.Popen[str]:
    cfg = write_config(
        tmp_path / "ch.toml",
        f'[zenoh]\nendpoint = "{endpoint}"\n[channel.downlink.delay]\n{downlink_delay}\n',
    )
    return start("channel", "--config", str(cfg))


def _query(session: zenoh.Session, key: str, payload: str | None = None) -> tuple[bool, str]:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1
    r = replies[0]
    if r.ok is not None:
        return True, r.ok.payload.to_bytes().decode()
    assert r.err is not None
    return False, r.err.payload.to_bytes().decode()


def test_real_channel_delays_reconfigures_and_refuses_bad_requests(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    channel = _channel(tmp_path, endpoint, 'model = "gamma"\nmean_s = 0.05\nstd_s = 0.01')
    procs.append(channel)
    session = zenoh_client(endpoint)
    try:
        rx = Receiver(session, "tp/robot1/operator/in/pose")
        cfg_key = "tp/robot1/channel/config"
        deadline = time.monotonic() + 20
        while True:  # wait for the channel to answer
            try:
                ok, text = _query(session, cfg_key)
                break
            except AssertionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        assert ok and json.loads(text)["downlink"]["delay"]["model"] == "gamma"
        _publish(session, "tp/robot1/remote/out/pose", 3000, 1000.0)
        time.sleep(0.3)
        realized = np.array(rx.delays)
        assert len(realized) == 3000  # nothing lost
        ks = _ks(realized - 2e-4, make_delay("gamma", 0.05, 0.01))  # minus the extra hop
        assert ks < 0.05, ks
        assert np.sum(np.diff(rx.seqs) < 0) > 0  # independent delays reorder

        # A bad request is refused with a reason and changes nothing.
        ok, text = _query(session, cfg_key, json.dumps({"downlink": {"delay": {"std_s": -1}}}))
        assert not ok and "channel.downlink.delay.std_s" in text
        ok, text = _query(session, cfg_key, "not json")
        assert not ok
        ok, text = _query(session, cfg_key, json.dumps({"sideways": {}}))
        assert not ok and "sideways" in text
        # Values the loader does not expect (a list as a model name, a delay that
        # would hold messages forever, nesting deeper than the parser's stack).
        for bad in (
            {"downlink": {"delay": {"model": ["gamma"]}}},
            {"downlink": {"delay": {"model": "constant", "mean_s": 1e308}}},
            {"downlink": {"delay": {"mean_steps": 1e308}}},
        ):
            ok, text = _query(session, cfg_key, json.dumps(bad))
            assert not ok, bad
        # A file path from the network would let a querier make the channel read
        # any file on its host: trace files are for the channel's own config.
        trace = {"downlink": {"delay": {"model": "trace", "trace_file": "/etc/passwd"}}}
        ok, text = _query(session, cfg_key, json.dumps(trace))
        assert not ok and "trace_file" in text
        ok, text = _query(session, cfg_key, '{"downlink": ' + "[" * 20_000 + "]" * 20_000 + "}")
        assert not ok and "nested" in text
        ok, text = _query(session, cfg_key)
        assert json.loads(text)["downlink"]["delay"]["std_s"] == 0.01

        # A good one takes effect for the next messages.
        ok, text = _query(
            session, cfg_key,
            json.dumps({"downlink": {"delay": {"model": "constant", "mean_s": 0.2}}}),
        )  # fmt: skip
        assert ok, text
        rx.delays.clear()
        _publish(session, "tp/robot1/remote/out/pose", 200, 500.0)
        time.sleep(0.5)
        assert len(rx.delays) == 200
        assert 0.2 <= float(np.median(rx.delays)) <= 0.202
    finally:
        session.close()
    channel.send_signal(signal.SIGINT)
    out, err = channel.communicate(timeout=20)
    assert channel.returncode == 0, err
    assert "downlink: received 3200, forwarded 3200, lost 0" in out


def _stats_by_robot(session: zenoh.Session, robots: list[str]) -> dict[str, dict]:
    """The next ``channel/stats`` message of each robot."""
    got: dict[str, dict] = {}

    def on(s: zenoh.Sample) -> None:
        got[str(s.key_expr).split("/")[1]] = msgpack.unpackb(s.payload.to_bytes())

    sub = session.declare_subscriber("tp/*/channel/stats", on)
    deadline = time.monotonic() + 5
    while set(got) < set(robots) and time.monotonic() < deadline:
        time.sleep(0.05)
    sub.undeclare()
    return got


@pytest.mark.parametrize("robots_flag", ["robot1,robot2,robot3", "*"])
def test_one_channel_serves_many_robots_each_with_its_own_keys_models_and_counters(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]], robots_flag: str
) -> None:
    robots = ["robot1", "robot2", "robot3"]
    cfg = write_config(
        tmp_path / "ch.toml",
        f'[zenoh]\nendpoint = "{endpoint}"\n'
        '[channel.downlink.delay]\nmodel = "constant"\nmean_s = 0.02\n'
        '[channel.uplink.delay]\nmodel = "constant"\nmean_s = 0.01\n',
    )
    channel = start("channel", "--config", str(cfg), "--robots", robots_flag)
    procs.append(channel)
    session = zenoh_client(endpoint)
    try:
        # robot2's downlink is reconfigured alone; with '*' the query itself
        # makes the channel serve robot2.
        deadline = time.monotonic() + 20
        while True:
            try:
                ok, text = _query(
                    session, "tp/robot2/channel/config",
                    json.dumps({"downlink": {"delay": {"model": "constant", "mean_s": 0.06}}}),
                )  # fmt: skip
                break
            except AssertionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        assert ok, text
        down = {r: Receiver(session, f"tp/{r}/operator/in/pose") for r in robots}
        up = {r: Receiver(session, f"tp/{r}/remote/in/cmd_vel") for r in robots}
        # Nothing of a robot reaches another's keys.
        other = Receiver(session, "tp/robot9/**")
        threads = [
            threading.Thread(target=_publish, args=(session, f"tp/{r}/{key}", 500, 500.0))
            for r in robots
            for key in ("remote/out/pose", "operator/out/cmd_vel")
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        time.sleep(0.3)
        for r in robots:
            assert sorted(down[r].seqs) == list(range(500)), r
            assert sorted(up[r].seqs) == list(range(500)), r
            want = 0.06 if r == "robot2" else 0.02
            assert want <= float(np.median(down[r].delays)) <= want + 0.003, r
            assert 0.01 <= float(np.median(up[r].delays)) <= 0.013, r
        assert not other.seqs
        ok, text = _query(session, "tp/robot1/channel/config")
        assert json.loads(text)["downlink"]["delay"]["mean_s"] == 0.02
        stats = _stats_by_robot(session, robots)
        for r in robots:
            assert stats[r]["downlink"]["forwarded"] == 500
            assert stats[r]["uplink"]["received"] == 500
        assert stats["robot2"]["config"]["updates"] == 1
        assert stats["robot1"]["config"]["updates"] == 0
    finally:
        session.close()
    channel.send_signal(signal.SIGINT)
    out, err = channel.communicate(timeout=20)
    assert channel.returncode == 0, err
    for r in robots:
        assert f"tp-channel: {r} downlink: received 500, forwarded 500, lost 0" in out
        assert f"tp-channel: {r} uplink: received 500, forwarded 500, lost 0" in out


@pytest.mark.parametrize("delay_s", [0.0, 0.001, 0.02])
def test_a_constant_delay_is_fifo_through_the_real_channel(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]], delay_s: float
) -> None:
    """With the default ``reorder = true`` every message gets its own delay; a
    constant one gives release times in arrival order, so nothing may overtake:
    5,000 messages at 1 kHz, then 5,000 back to back (the channel's receiving
    thread and its release thread both forward: the old race that dropped
    commands as out of order) arrive complete and in order."""
    channel = _channel(tmp_path, endpoint, f'model = "constant"\nmean_s = {delay_s}')
    procs.append(channel)
    session = zenoh_client(endpoint)
    try:
        rx = Receiver(session, "tp/robot1/operator/in/pose")
        pub = session.declare_publisher("tp/robot1/remote/out/pose")
        deadline = time.monotonic() + 20
        while not rx.seqs:  # warm-up: the path through the channel is up
            assert time.monotonic() < deadline, "the channel never forwarded"
            pub.put(msgpack.packb({"ver": 1, "seq": 0, "stamp_ns": time.time_ns()}))
            time.sleep(0.05)
        time.sleep(0.2)
        with rx._lock:
            rx.seqs.clear()
        _publish(session, "tp/robot1/remote/out/pose", 5000, 1000.0)
        for seq in range(5000, 10000):
            pub.put(msgpack.packb({"ver": 1, "seq": seq, "stamp_ns": time.time_ns()}))
        time.sleep(delay_s + 1.0)
        with rx._lock:
            seqs = list(rx.seqs)
    finally:
        session.close()
    assert seqs == list(range(10000))
