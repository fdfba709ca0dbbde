"""One model of the link: a scenario with reordering (or FIFO), duplication, loss
and a bandwidth cap, run through the real ``tp-channel`` and offline
(:class:`~channel.link.SimulatedLink`, as the lab runs it) with the same seed,
delivers the same copies of the same messages at the same times, within the
live run's scheduling error: the channel's release error, and the two Zenoh
hops (to the channel and from it), which probes sent through the undelayed
uplink at the same time measure."""

from __future__ import annotations

import subprocess
import threading
import time
import tomllib
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import start, write_config, zenoh_client

from channel.link import Impairer, SimulatedLink, link_rngs
from tp_common.config import parse_config
from tp_common.wire import LinkCounters, decode_channel_stats

ROBOT = "robot1"
SEED = 2026
#: Messages sent, one every PERIOD_S; every third is a camera frame of FRAME_BYTES
#: (37.5 ms at the cap of BANDWIDTH: the frames queue up), the others poses.
N, PERIOD_S, FRAME_BYTES, POSE_BYTES = 240, 0.010, 15_000, 80
BANDWIDTH = 400_000.0
#: Messages whose copies are not timed: the channel declares its publisher for a
#: key when the first message on it arrives, which holds back the messages
#: behind it by up to tens of milliseconds. They are lost and duplicated as
#: offline all the same.
WARMUP = 20
#: Margin on top of the live run's own errors (s): its release error and the
#: slowest trip of a probe through the two Zenoh hops, both measured in the run.
MARGIN_S = 5e-3
#: Bound on the median of live minus offline delivery times (s): a systematic
#: offset (another delay, another draw) is tens of milliseconds.
MEDIAN_S = 5e-3

CHANNEL = """
[zenoh]
endpoint = "{endpoint}"
[channel]
seed = {seed}
[channel.downlink]
reorder = {reorder}
duplicate_prob = 0.3
bandwidth_bytes_per_s = {bandwidth}
[channel.downlink.loss]
model = "bernoulli"
prob = 0.15
[channel.downlink.delay]
model = "gamma"
mean_s = 0.05
std_s = 0.02
"""


def _wait_for_channel(session: zenoh.Session) -> None:
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.get(f"tp/{ROBOT}/channel/config", timeout=1.0)):
            return
        time.sleep(0.1)
    raise AssertionError("the channel never answered its configuration query")


def _topic(i: int) -> tuple[str, int]:
    return ("camera", FRAME_BYTES) if i % 3 == 0 else ("pose", POSE_BYTES)


@pytest.mark.parametrize("reorder", [True, False], ids=["reorder", "fifo"])
def test_offline_and_live_links_deliver_the_same_copies_at_the_same_times(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]], reorder: bool
) -> None:
    text = CHANNEL.format(
        endpoint=endpoint, seed=SEED, reorder=str(reorder).lower(), bandwidth=BANDWIDTH
    )
    procs.append(start("channel", "--config", str(write_config(tmp_path / "ch.toml", text))))
    link_cfg = parse_config(tomllib.loads(text)).channel.downlink

    live: list[tuple[int, float]] = []  # (message, delivery time on the monotonic clock)
    got = threading.Condition()
    # (when received, the channel's downlink counters)
    counters: list[tuple[float, LinkCounters]] = []
    probes_rx: dict[int, float] = {}

    def on_message(s: zenoh.Sample) -> None:
        t = time.monotonic()
        with got:
            live.append((int(s.payload.to_bytes().split(b"|", 1)[0]), t))
            got.notify_all()

    def on_probe(s: zenoh.Sample) -> None:
        t = time.monotonic()
        with got:
            probes_rx[int(s.payload.to_bytes())] = t

    def on_stats(s: zenoh.Sample) -> None:
        st = decode_channel_stats(s.payload.to_bytes())
        with got:
            counters.append((time.monotonic(), st.downlink))
            got.notify_all()

    session = zenoh_client(endpoint)
    try:
        _wait_for_channel(session)
        sub = session.declare_subscriber(f"tp/{ROBOT}/operator/in/**", on_message)
        stats = session.declare_subscriber(f"tp/{ROBOT}/channel/stats", on_stats)
        probe_sub = session.declare_subscriber(f"tp/{ROBOT}/remote/in/probe", on_probe)
        probe = session.declare_publisher(f"tp/{ROBOT}/operator/out/probe")
        probes_tx: list[float] = []
        pubs = {
            t: session.declare_publisher(f"tp/{ROBOT}/remote/out/{t}") for t in ("pose", "camera")
        }
        sent: list[tuple[float, str, int]] = []
        t_next = time.monotonic() + 0.2
        for i in range(N):
            time.sleep(max(0.0, t_next - time.monotonic()))
            topic, size = _topic(i)
            payload = f"{i}|".encode().ljust(size, b".")
            sent.append((time.monotonic(), topic, size))
            pubs[topic].put(payload)
            probes_tx.append(time.monotonic())
            probe.put(str(i).encode())
            t_next += PERIOD_S

        # Offline: the same messages, at the times they were sent, through the
        # channel's own link in simulated time, with the channel's generator.
        sim: SimulatedLink[int] = SimulatedLink(
            Impairer(link_cfg, link_rngs(SEED, ROBOT)["downlink"])
        )
        for i, (t, topic, size) in enumerate(sent):
            sim.send(t, topic, size, i)
        offline = [(i, t) for t, i in sim.release(np.inf)]

        # Wait for the channel's counters from after the last copy was due, and
        # for every copy they count as forwarded.
        last_due = max(t for _, t in offline)
        deadline = time.monotonic() + 15
        final: LinkCounters | None = None
        with got:
            while time.monotonic() < deadline:
                after = [c for t, c in counters if t > last_due + 0.05]
                if after and len(live) >= after[0].forwarded:
                    final = after[0]
                    break
                got.wait(0.1)
            live_now = list(live)
            hops_s = [probes_rx[i] - t for i, t in enumerate(probes_tx) if i in probes_rx]
            hops_s = hops_s[WARMUP:] if len(hops_s) == N else []
        sub.undeclare()
        stats.undeclare()
        probe_sub.undeclare()
    finally:
        session.close()

    assert final is not None, "no channel stats after the last copy was due"
    # The channel lost, duplicated and forwarded what the offline link did.
    lost = N - len({i for i, _ in offline})
    assert (final.received, final.lost) == (N, lost)
    assert final.forwarded == len(offline) == len(live_now)
    sched_err_s = final.release_error_max_us * 1e-6

    def copies(seq: list[tuple[int, float]]) -> dict[int, list[float]]:
        out: dict[int, list[float]] = defaultdict(list)
        for i, t in seq:
            out[i].append(t)
        return {i: sorted(ts) for i, ts in out.items()}

    on_live, off = copies(live_now), copies(offline)
    assert on_live.keys() == off.keys()
    assert {i: len(v) for i, v in on_live.items()} == {i: len(v) for i, v in off.items()}
    dup = sum(len(v) == 2 for v in off.values())
    assert final.duplicated == dup
    assert 0.05 * N < lost < 0.3 * N and dup > 0.15 * len(off)

    # Each copy delivered at the offline time, within the scheduling error.
    assert hops_s, "a probe was lost"
    # A copy's two hops are each at most a probe's slowest trip (which has both).
    tol_s = sched_err_s + 2 * max(hops_s) + MARGIN_S
    timed = sorted(i for i in off if i >= WARMUP)
    dev = np.array([tl - to for i in timed for tl, to in zip(on_live[i], off[i], strict=True)])
    print(f"reorder={reorder}: {len(offline)} copies ({lost} lost, {dup} duplicated); "
          f"live - offline: median {np.median(dev) * 1e3:.2f} ms, "
          f"min {dev.min() * 1e3:.2f} ms, max {dev.max() * 1e3:.2f} ms; channel's release "
          f"error max {sched_err_s * 1e3:.2f} ms; probes' hops median "
          f"{np.median(hops_s) * 1e3:.2f} ms, max {max(hops_s) * 1e3:.2f} ms")  # fmt: skip
    assert np.all(dev > -1e-3) and np.all(dev < tol_s), (dev.min(), dev.max(), tol_s)
    assert abs(np.median(dev)) < MEDIAN_S

    # The same order: live deliveries out of the offline order only where their
    # offline times are closer than the error.
    seen: dict[int, int] = defaultdict(int)
    order = []
    for i, _ in sorted(live_now, key=lambda e: e[1]):
        if i >= WARMUP:
            order.append(off[i][seen[i]])
            seen[i] += 1
    running = -np.inf
    for t in order:
        assert t >= running - tol_s
        running = max(running, t)
    # The cap held the frames back: serialised one after the other from the
    # first one sent, the last cannot leave before all of them have passed.
    frames = sorted(t for i, ts in on_live.items() if _topic(i)[0] == "camera" for t in ts)
    assert frames[-1] - sent[0][0] > len(frames) * FRAME_BYTES / BANDWIDTH
    if not reorder:
        for topic in ("pose", "camera"):
            ids = [i for i, _ in sorted(live_now, key=lambda e: e[1]) if _topic(i)[0] == topic]
            assert ids == sorted(ids)
