"""Fuzzing every subscriber of every process while valid traffic flows.

Each process under test is the real console script on loopback. Its subscribers
(and the channel's configuration queryable) are fed at least :data:`N_BAD`
malformed payloads each, from a seeded generator of our own (:class:`BadPayloads`:
random bytes, truncated msgpack, wrong types, NaN and infinities, huge arrays,
another ``ver``, missing fields, trailing bytes, deep nesting, mutated valid
messages), while valid messages flow on the same keys. Each test checks that
the process does not die, that every bad message is counted (the process's own
counters equal what was sent, exactly) and that no valid message is lost.

Commands and poses are fuzzed through the channel (``operator/out/...`` and
``remote/out/...``): the channel forwards opaque payloads, malformed ones
included, as a network does, so the same run shows that it forwards them all.
The ground truth never passes through the channel and is fuzzed directly.

The payload generator is checked without the network first: every payload it
calls bad is refused by the wire decoders with a :class:`WireError` (never
another exception), or, for decodable commands, by the command gate.
"""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from itertools import pairwise
from pathlib import Path
from typing import Any, ClassVar

import msgpack
import numpy as np
import zenoh
from conftest import start, write_config, zenoh_client
from test_fuzz import SEED, BadPayloads, bad_payloads

from tp_common.wire import (
    CmdVel,
    EStop,
    Pose,
    decode_pose,
    encode_cmd_vel,
    encode_estop,
    encode_pose,
)

#: Bad payloads fed to each subscriber of a process (``TP_FUZZ_N`` overrides it for
#: a quick local try; the suite runs with the default).
N_BAD = int(os.environ.get("TP_FUZZ_N", "100000"))


#: Rate of bad payloads per subscriber (messages/s): about 17 s for N_BAD, which
#: leaves the two cores of the development machine room for the valid traffic.
FUZZ_RATE_HZ = 6000.0


ROOT = "tp/robot1"


#: Least time between valid commands sent while fuzzing the robot (s), their speed
#: (m/s: the robot stays clear of the furniture) and how long one may take to be
#: applied (s).
COMMAND_PERIOD_S = 0.02


LINEAR_MPS = 0.1


#: Time for an e-stop clear to reach the robot before the next checked command (s).
CLEAR_SETTLE_S = 0.2


ECHO_TIMEOUT_S = 5.0


#: Time given to the operator to work through its queued messages (s).
OPERATOR_DRAIN_S = 1.0


#: Configuration queries in flight at once (fewer than the channel queues: every
#: one must reach its parser, not be refused as "busy").
QUERY_WINDOW = 24


#: How long the valid e-stop is held while fuzzing (s).
ESTOP_HOLD_S = 2.0


class Fuzz(threading.Thread):
    """Publishes ``N_BAD`` bad payloads of ``gen`` on ``key`` at ``rate_hz``.

    The payloads are made beforehand (while the processes start), so that
    publishing them costs the test process little.
    """

    def __init__(
        self, session: zenoh.Session, key: str, gen: BadPayloads, rate_hz: float = FUZZ_RATE_HZ
    ) -> None:
        super().__init__(daemon=True, name=f"fuzz {key}")
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._payloads = [next(gen) for _ in range(N_BAD)]
        self._n = N_BAD
        self._rate_hz = rate_hz
        self.sent = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            batch = max(1, round(self._rate_hz / 500))  # 500 wake-ups a second
            t = time.monotonic()
            while self.sent < self._n:
                for _ in range(min(batch, self._n - self.sent)):
                    self._pub.put(self._payloads[self.sent])
                    self.sent += 1
                t += batch / self._rate_hz
                time.sleep(max(0.0, t - time.monotonic()))
        except BaseException as exc:  # reported by the test
            self.error = exc


def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _join(fuzzers: list[Fuzz], procs: list[subprocess.Popen[str]], timeout_s: float) -> None:
    """Wait for the fuzzers; fail at once if a process dies meanwhile."""
    deadline = time.monotonic() + timeout_s
    for f in fuzzers:
        while f.is_alive():
            for p in procs:
                assert p.poll() is None, f"{p.args} died: {p.communicate()[1][-3000:]}"
            assert time.monotonic() < deadline, "fuzzing took too long"
            f.join(0.2)
        assert f.error is None, f.error
        assert f.sent == N_BAD


def _stop(p: subprocess.Popen[str]) -> str:
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    return out


def _channel_counts(out: str, direction: str) -> tuple[int, int]:
    m = re.search(rf"tp-channel: {direction}: received (\d+), forwarded (\d+)", out)
    assert m, out
    return int(m.group(1)), int(m.group(2))


class Truth:
    """The robot's ground truth as it arrives: (monotonic time, x, cmd_seq)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.rows: list[tuple[float, float, int]] = []
        self._echoed = -1
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(f"{ROOT}/truth", self._on)

    def _on(self, s: zenoh.Sample) -> None:
        p = decode_pose(s.payload.to_bytes())
        self.rows.append((time.monotonic(), p.x, p.cmd_seq))
        if p.cmd_seq > self._echoed:
            with self._cond:
                self._echoed = p.cmd_seq
                self._cond.notify_all()

    def wait_echo(self, seq: int, timeout_s: float) -> bool:
        """Wait until the robot has applied command ``seq`` (or a later one)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._echoed >= seq, timeout_s)

    def between(self, t0: float, t1: float) -> list[tuple[float, float, int]]:
        return [r for r in list(self.rows) if t0 <= r[0] <= t1]


def test_remote_survives_and_counts_fuzzed_commands_and_estops(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """Valid commands are sent closed-loop: each one only once the robot has applied
    the previous one (seen as the truth's ``cmd_seq``), so none can be superseded
    on a busy machine, and a command never applied is a lost one."""
    cfg = str(
        write_config(
            tmp_path / "fuzz.toml",
            f'[zenoh]\nendpoint = "{endpoint}"\n[remote]\ncamera_rate_hz = 0.0\n'
            '[channel.downlink.delay]\nmodel = "constant"\nmean_s = 0.0\n',
        )
    )
    channel = start("channel", "--config", cfg)
    procs.append(channel)
    remote = start("remote_site", "--config", cfg)
    procs.append(remote)
    session = zenoh_client(endpoint)
    stats: list[tuple[float, dict[str, Any]]] = []
    try:
        truth = Truth(session)
        session.declare_subscriber(
            f"{ROOT}/remote/out/stats",
            lambda s: stats.append((time.monotonic(), msgpack.unpackb(s.payload.to_bytes()))),
        )
        cmd_pub = session.declare_publisher(
            f"{ROOT}/operator/out/cmd_vel", congestion_control=zenoh.CongestionControl.BLOCK
        )
        estop_pub = session.declare_publisher(
            f"{ROOT}/operator/out/estop", congestion_control=zenoh.CongestionControl.BLOCK
        )
        uplink_sent = 0
        seq = 0

        def command(checked: bool = True) -> None:
            """Send the next valid command; if ``checked``, it must be applied."""
            nonlocal seq, uplink_sent
            cmd_pub.put(encode_cmd_vel(CmdVel(seq, time.time_ns(), LINEAR_MPS, 0.0, "valid")))
            uplink_sent += 1
            if checked:
                assert truth.wait_echo(seq, ECHO_TIMEOUT_S), f"valid command {seq} never applied"
            seq += 1
            time.sleep(COMMAND_PERIOD_S)

        fuzzers = [
            Fuzz(session, f"{ROOT}/operator/out/cmd_vel", bad_payloads("cmd_vel", 1)),
            Fuzz(session, f"{ROOT}/operator/out/estop", bad_payloads("estop", 2)),
        ]
        deadline = time.monotonic() + 30
        while not truth.rows:  # the robot is up
            assert time.monotonic() < deadline, "the robot never started"
            time.sleep(0.05)
        command()  # and obeys through the channel
        checked = 1
        for f in fuzzers:
            f.start()
        # Halfway through the fuzzing a valid e-stop, cleared 2 s later: while
        # latched, the commands (not checked) must not move the robot.
        t_engage = time.monotonic() + 0.5 * N_BAD / FUZZ_RATE_HZ
        while time.monotonic() < t_engage:
            command()
            checked += 1
        estop_pub.put(encode_estop(EStop(0, time.time_ns(), True)))
        t_engage = time.monotonic()
        t_clear = t_engage + ESTOP_HOLD_S
        while time.monotonic() < t_clear:
            command(checked=False)
        estop_pub.put(encode_estop(EStop(1, time.time_ns(), False)))
        t_clear = time.monotonic()
        uplink_sent += 2
        # The clear and the next command travel on different keys and may arrive
        # in either order; a command that lands before the clear is dropped by it,
        # by design (a clear never resumes motion by itself). Let the clear land
        # before the next command that must be applied.
        time.sleep(CLEAR_SETTLE_S)
        while any(f.is_alive() for f in fuzzers):
            command()
            checked += 1
            assert remote.poll() is None and channel.poll() is None, "a process died"
        _join(fuzzers, [remote, channel], timeout_s=120)
        t_end = time.monotonic()
        bad_sent = 2 * N_BAD
        uplink_sent += bad_sent
        _wait(lambda: bool(stats) and stats[-1][1]["bad_messages"] >= bad_sent, 30,
              "the robot's stats to count every bad message")  # fmt: skip
        time.sleep(0.3)
    finally:
        session.close()

    # Nothing died; every bad message is counted, by topic, and nothing else is.
    remote_out = _stop(remote)
    assert stats[-1][1]["bad_messages"] == bad_sent
    m = re.search(r"tp-remote: dropped commands: (\{.*\})", remote_out)
    assert m, remote_out
    by_topic: Counter[str] = Counter()
    for key, n in ast.literal_eval(m.group(1)).items():
        by_topic[key.split(":")[0]] += n
    assert by_topic == {"cmd_vel": N_BAD, "estop": N_BAD}
    assert checked > 100  # valid commands, each applied (checked as it was sent)

    # The valid e-stop stopped the robot (braking takes 0.05 s; the e-stop queues
    # behind the bad ones on a busy machine) and nothing moved it until the clear;
    # then it drove again, as commanded.
    latched = truth.between(t_engage + 0.5 * ESTOP_HOLD_S, t_clear)
    held = truth.between(t_engage, t_clear)
    moving = [t1 for (_, x0, _), (t1, x1, _) in pairwise(held) if abs(x1 - x0) > 1e-6]
    stopped_after_s = moving[-1] - t_engage if moving else 0.0
    assert latched and max(r[1] for r in latched) - min(r[1] for r in latched) < 1e-4, (
        f"still moving {stopped_after_s:.2f} s after the e-stop"
    )
    assert len({r[2] for r in latched}) == 1
    after = truth.between(t_clear + 0.3, t_end)
    assert after[-1][1] - after[0][1] > 0.5 * LINEAR_MPS * (after[-1][0] - after[0][0])

    # The channel forwarded everything, malformed payloads included.
    received, forwarded = _channel_counts(_stop(channel), "uplink")
    assert received == forwarded == uplink_sent


class BadRequests:
    """A seeded source of configuration requests the channel must refuse."""

    GOOD_DELAY: ClassVar[dict[str, Any]] = {"model": "constant", "mean_s": 0.01}

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self.counts: Counter[str] = Counter()

    def _pick(self, items: list[Any]) -> Any:
        return items[int(self._rng.integers(len(items)))]

    #: Values no numeric key takes: wrong types, negative, non-numbers.
    BAD_ANY: ClassVar[list[Any]] = [
        "x", -1.0, -1e-9, -1e308, True, False, None, [], [1.0] * 50, {}, {"a": 1}, "NaN",
    ]  # fmt: skip
    #: And, by the kind of key, values out of its range.
    BAD_RANGE: ClassVar[dict[str, list[Any]]] = {
        "delay": [1e308, 1e5], "probability": [1.5, 2.0, 1e308], "other": [],
    }  # fmt: skip

    def _bad_value(self, kind: str) -> Any:
        return self._pick(self.BAD_ANY + self.BAD_RANGE[kind])

    def _bad_table(self) -> dict[str, Any]:
        """A direction table with one bad entry (it reaches the config loader)."""
        rng = self._rng
        section = self._pick(["delay", "loss", "top"])
        if section == "delay":
            models = ["gamma", "gaussian", "lognormal", "pareto", "uniform", "constant"]
            delay: dict[str, Any] = {"model": self._pick(models)}
            keys = ["model", "mean_s", "std_s", "mean_steps", "std_steps", "trace_mode", "bogus"]
            if delay["model"] == "gamma":  # only a gamma reads shape and scale
                keys += ["shape", "scale_s"]
            key = self._pick(keys)
            delay.update(mean_s=0.05, std_s=0.01 if delay["model"] != "constant" else 0.0)
            if key == "model":
                delay["model"] = self._pick(["", "gama", 1, ["gamma"], {"m": 1}, None, "trace"])
            elif rng.random() < 0.3:  # extreme but finite moments (a tiny mean, a huge std)
                delay.update(mean_s=1e-300, std_s=1e300)
            else:
                delay[key] = "x" if key == "trace_mode" else self._bad_value("delay")
            return {"delay": delay}
        if section == "loss":
            loss: dict[str, Any] = {"model": self._pick(["bernoulli", "gilbert_elliott", "x", 3])}
            loss[self._pick(["prob", "p", "r", "h", "k", "bogus"])] = self._bad_value("probability")
            return {"loss": loss}
        key = self._pick(["reorder", "duplicate_prob", "bandwidth_bytes_per_s", "bogus"])
        if key == "reorder":
            return {key: self._pick([1, "yes", None, 0.0])}
        return {key: self._bad_value("probability" if key == "duplicate_prob" else "other")}

    #: Categories and weights. The last three reach the configuration loader,
    #: which takes about 2 ms a request (the rest is refused in µs): they are
    #: kept to a few thousand, so that the whole run takes seconds.
    CATEGORIES: ClassVar[dict[str, float]] = {
        "random bytes": 25, "truncated": 20, "not an object": 18, "unknown direction": 20,
        "deep nesting": 3, "huge": 0.5, "non-finite": 1.0, "one bad direction": 0.8,
        "bad value": 1.2,
    }  # fmt: skip

    def __next__(self) -> bytes:
        rng = self._rng
        names = list(self.CATEGORIES)
        w = np.array([self.CATEGORIES[c] for c in names])
        category = names[int(np.searchsorted(np.cumsum(w / w.sum()), rng.random()))]
        self.counts[category] += 1
        good = json.dumps({"downlink": {"delay": self.GOOD_DELAY}})
        if category == "random bytes":
            return b"{" + rng.bytes(int(rng.integers(1, 128)))
        if category == "truncated":
            return good.encode()[: int(rng.integers(1, len(good)))]
        if category == "not an object":
            return json.dumps(self._pick([[], [1, 2], 1, "downlink", None, True, {}, 1.5])).encode()
        if category == "unknown direction":
            return json.dumps({self._pick(["sideways", "Downlink", "", "seed"]): {}}).encode()
        if category == "non-finite":
            key = self._pick(["mean_s", "std_s"])
            return f'{{"downlink": {{"delay": {{"model": "gamma", "{key}": '.encode() + self._pick(
                [b"NaN", b"Infinity", b"-Infinity"]) + b"}}}"  # fmt: skip
        if category == "deep nesting":
            depth = int(rng.integers(2_000, 30_000))  # the larger ones beyond the size limit
            return b'{"downlink": ' + b"[" * depth + b"]" * depth + b"}"
        if category == "huge":
            return json.dumps({"downlink": {"delay": {"mean_s": [0.1] * 40_000}}}).encode()
        if category == "one bad direction":  # all or nothing: the good half is not applied
            return json.dumps({"uplink": {"delay": self.GOOD_DELAY},
                               "downlink": self._bad_table()}).encode()  # fmt: skip
        return json.dumps({self._pick(["downlink", "uplink"]): self._bad_table()}).encode()


def test_channel_config_refuses_fuzzed_requests_and_keeps_forwarding(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = str(
        write_config(
            tmp_path / "ch.toml",
            f'[zenoh]\nendpoint = "{endpoint}"\n'
            '[channel.downlink.delay]\nmodel = "constant"\nmean_s = 0.005\n'
            # The parser is under test here, not the rate limit (test_control_plane):
            # every request must reach it.
            "[channel.control]\nrequests_per_s = 1e9\nburst = 1000000000\n"
            "total_requests_per_s = 1e9\n",
        )
    )
    channel = start("channel", "--config", cfg)
    procs.append(channel)
    session = zenoh_client(endpoint)
    key = f"{ROOT}/channel/config"
    got: Counter[str] = Counter()
    inflight: deque[Any] = deque()
    try:
        _wait(lambda: _get(session, key)[0], 20, "the channel to answer")
        before = json.loads(_get(session, key)[1])
        poses: list[int] = []
        session.declare_subscriber(
            f"{ROOT}/operator/in/pose",
            lambda s: poses.append(msgpack.unpackb(s.payload.to_bytes())["seq"]),
        )
        stop_valid = threading.Event()
        sent_poses = [0]

        def valid_traffic() -> None:  # poses at 500 Hz through the downlink
            pub = session.declare_publisher(
                f"{ROOT}/remote/out/pose", congestion_control=zenoh.CongestionControl.BLOCK
            )
            t = time.monotonic()
            while not stop_valid.is_set():
                stamp = time.time_ns()
                pub.put(encode_pose(Pose(sent_poses[0], stamp, sent_poses[0], 0.0, 0.0, 0.0)))
                sent_poses[0] += 1
                t += 0.002
                time.sleep(max(0.0, t - time.monotonic()))

        traffic = threading.Thread(target=valid_traffic, daemon=True)
        traffic.start()
        gen = BadRequests(np.random.default_rng([SEED, 3]))
        requests = [next(gen) for _ in range(N_BAD)]
        querier = session.declare_querier(key, timeout=10.0)
        valid_means = [0.02, 0.03]
        n_valid = 0
        t0 = time.monotonic()
        for i, request in enumerate(requests):
            if i % 2000 == 1000:  # a valid request now and then: it must take effect
                mean = valid_means[n_valid % 2]
                ok, text = _get(session, key, json.dumps({"uplink": {"delay": {"mean_s": mean}}}))
                assert ok, text
                assert json.loads(text)["uplink"]["delay"]["mean_s"] == mean
                n_valid += 1
            if len(inflight) >= QUERY_WINDOW:
                got[_replies(inflight.popleft())] += 1
            inflight.append(querier.get(payload=request))
            if i % 5000 == 0:
                assert channel.poll() is None, channel.communicate()[1][-3000:]
        while inflight:
            got[_replies(inflight.popleft())] += 1
        elapsed = time.monotonic() - t0
        stop_valid.set()
        traffic.join(5)
        time.sleep(0.3)

        # Every bad request got an error reply, none an answer, none was lost.
        assert got == {"err": N_BAD}, (got, gen.counts)
        # Nothing changed but what the valid requests asked for.
        after = json.loads(_get(session, key)[1])
        before["uplink"]["delay"]["mean_s"] = valid_means[(n_valid - 1) % 2]
        assert after == before
        stats = _latest_stats(session)
        assert stats["config"] == {
            "updates": n_valid,
            "refused": N_BAD,
            "unchanged": 0,
            "limited": 0,
        }
        # The valid traffic went through meanwhile, none lost.
        assert len(poses) == sent_poses[0] and sorted(poses) == list(range(sent_poses[0]))
    finally:
        session.close()
    received, forwarded = _channel_counts(_stop(channel), "downlink")
    assert received == forwarded == sent_poses[0]
    print(f"{N_BAD} bad requests in {elapsed:.1f} s: {dict(gen.counts)}")


def _get(session: zenoh.Session, key: str, payload: str | None = None) -> tuple[bool, str]:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    if len(replies) != 1:
        return False, f"{len(replies)} replies"
    r = replies[0]
    if r.ok is not None:
        return True, r.ok.payload.to_bytes().decode()
    assert r.err is not None
    return False, r.err.payload.to_bytes().decode()


def _replies(handler: Any) -> str:
    """``ok``, ``err`` or how many replies a finished query got."""
    rs = list(handler)
    if len(rs) != 1:
        return f"{len(rs)} replies"
    return "ok" if rs[0].ok is not None else "err"


def _latest_stats(session: zenoh.Session) -> dict[str, Any]:
    """The next ``channel/stats`` message."""
    box: list[dict[str, Any]] = []
    sub = session.declare_subscriber(
        f"{ROOT}/channel/stats", lambda s: box.append(msgpack.unpackb(s.payload.to_bytes()))
    )
    try:
        _wait(lambda: bool(box), 5, "channel stats")
        return box[-1]
    finally:
        sub.undeclare()


def test_operator_survives_and_counts_fuzzed_poses_and_truth(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """The operator, as a black box: its process and its ``metrics.json``
    (``dropped_messages``: ``{"<topic>: <reason>": n}``; ``received``: valid
    messages per topic)."""
    out_dir = tmp_path / "runs"
    cfg = str(
        write_config(
            tmp_path / "op.toml",
            f'[zenoh]\nendpoint = "{endpoint}"\n'
            '[channel.downlink.delay]\nmodel = "constant"\nmean_s = 0.02\n'
            f'[operator]\nout_dir = "{out_dir}"\n[operator.raster]\nlegs = 4\nleg_m = 4.0\n',
        )
    )
    channel = start("channel", "--config", cfg)
    procs.append(channel)
    session = zenoh_client(endpoint)
    valid = {"pose": 0, "truth": 0}
    try:
        pose_pub = session.declare_publisher(
            f"{ROOT}/remote/out/pose", congestion_control=zenoh.CongestionControl.BLOCK
        )
        truth_pub = session.declare_publisher(
            f"{ROOT}/truth", congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(1.0)  # the channel is up
        operator = start("operator_site", "--config", cfg)
        procs.append(operator)
        # The operator subscribes to the truth with the delayed poses: once it
        # matches, both subscriptions are in place, and every valid message sent
        # from now on must be received.
        _wait(lambda: truth_pub.matching_status.matching, 30, "the operator's subscribers")
        time.sleep(1.0)  # and its session has joined every peer (routes settled)
        stop_valid = threading.Event()

        def valid_traffic() -> None:  # a robot standing still, at 500 Hz
            t = time.monotonic()
            step = 0
            while not stop_valid.is_set():
                stamp = time.time_ns()
                pose = encode_pose(Pose(step, stamp, step, 0.0, 0.0, 0.0, -1, (1e-6,) * 9))
                pose_pub.put(pose)
                truth_pub.put(pose)
                valid["pose"] += 1
                valid["truth"] += 1
                step += 1
                t += 0.002
                time.sleep(max(0.0, t - time.monotonic()))

        traffic = threading.Thread(target=valid_traffic, daemon=True)
        traffic.start()
        fuzzers = [
            Fuzz(session, f"{ROOT}/remote/out/pose", bad_payloads("pose", 4)),
            Fuzz(session, f"{ROOT}/truth", bad_payloads("pose", 5)),
        ]
        for f in fuzzers:
            f.start()
        _join(fuzzers, [operator, channel], timeout_s=120)
        time.sleep(0.3)
        stop_valid.set()
        traffic.join(5)
        # Everything delivered before the operator stops (what is still queued
        # when it stops is never counted).
        time.sleep(OPERATOR_DRAIN_S)
        assert operator.poll() is None, "the operator ended before the fuzzing did"
    finally:
        session.close()
    _stop(operator)
    _stop(channel)
    metrics_path = next(out_dir.glob("run-*/metrics.json"))
    metrics = json.loads(metrics_path.read_text())
    by_topic: Counter[str] = Counter()
    for key, n in metrics["dropped_messages"].items():
        by_topic[key.split(":")[0]] += n
    assert by_topic == {"pose": N_BAD, "truth": N_BAD}, (metrics_path, {
        k: v for k, v in metrics.items() if k not in ("metrics", "estimator_stats")})  # fmt: skip
    # No valid message lost: the operator received every one.
    received = {t: metrics["received"].get(t, 0) for t in valid}
    assert received == valid
