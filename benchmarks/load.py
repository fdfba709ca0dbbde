"""Ten robots at 500 Hz through one ``tp-channel`` process: delay fidelity, loss, CPU.

Starts one real channel (``python -m channel --robots robot1,...,robotN``) and the
two sites of every robot, each site one process for all robots:

* ``--source synthetic`` (default): a remote-site generator publishing, for every
  robot, a pose and an odometry message (the real wire messages of
  ``tp_common.wire``) every 2 ms, and an operator-site generator publishing a
  velocity command every 2 ms per robot: 3 x 500 Hz x N messages/s through the
  channel (15,000/s for ten robots). Each site also receives what the channel
  forwards to it and records, per robot and topic, every ``seq`` and its
  end-to-end delay (arrival minus ``stamp_ns``).
* ``--source remote``: N real ``tp-remote`` processes (pybullet at 500 Hz, camera
  off) in place of the remote-site generator. One remote costs about 20 % of a
  core, so ten of them alone fill the two cores of the development machine:
  this mode shows what happens when the machine is overloaded, not the
  channel's own limit.

The channel's downlink is constant 100 ms with 1 % Bernoulli loss, its uplink
constant 50 ms with none. Printed, for a baseline of one robot and for the load
of N robots measured in the same run (the machine is shared and noisy), with
their ratio:

* the channel's own release error (realized minus target release time; whole-run
  p50 and p99 per robot and direction, from its exit report): target median
  <= 1 ms on every link;
* the end-to-end delay at the receiver minus the configured delay (two Zenoh
  hops, the release error and the receiver's own queueing): median and p99;
  target: the load adds at most 1 ms to the baseline's median;
* loss: per robot and direction, messages sent, received, lost by the channel's
  loss model, and lost otherwise (target 0), and the loss rate against the
  configured one;
* CPU per process (share of one core over the measured window).

Results go to ``benchmarks/results/load.json``.

    python benchmarks/load.py [--duration 60] [--robots 10] [--source synthetic|remote|both]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import re
import signal
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path
from typing import Any

# Run from anywhere without this folder shadowing a package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for _proc alone
from _proc import free_port, peer_session

sys.path.pop(0)

import msgpack
import numpy as np
import psutil

NS = "tp"
RATE_HZ = 500.0
DOWNLINK_DELAY_S = 0.1
UPLINK_DELAY_S = 0.05
DOWNLINK_LOSS = 0.01
#: Topics each site publishes, by the direction they travel.
TOPICS = {"downlink": ("pose", "odom"), "uplink": ("cmd_vel",)}
#: Time after the traffic stops for delayed messages to arrive (s).
DRAIN_S = 1.0


def _robots(n: int) -> list[str]:
    return [f"robot{i + 1}" for i in range(n)]


def _encoder(topic: str, robot_index: int):  # type: ignore[no-untyped-def]
    """A function seq, stamp_ns -> payload: the real wire message of ``topic``."""
    from tp_common.wire import CmdVel, Odometry, Pose, encode_cmd_vel, encode_odom, encode_pose

    cov = (3.58e-6, 0.0, 0.0, 0.0, 3.58e-6, 0.0, 0.0, 0.0, 1e-6)
    x0 = float(robot_index)
    if topic == "pose":
        return lambda seq, stamp: encode_pose(Pose(seq, stamp, seq, x0, 0.1, 0.2, seq - 50, cov))
    if topic == "odom":
        return lambda seq, stamp: encode_odom(Odometry(seq, stamp, seq, x0, 0.1, 0.2, 3.0, 3.1))
    return lambda seq, stamp: encode_cmd_vel(CmdVel(seq, stamp, 0.3, 0.1, f"load-{robot_index}"))


def site(
    role: str,
    endpoint: str,
    robots: list[str],
    send: bool,
    subscribed: Any,
    warm: Any,
    quiet: Any,
    go: Any,
    stop: Any,
    out: Any,
    duration_s: float,
) -> None:
    """One site of every robot: publish its topics at 500 Hz (if ``send``) and record
    what the channel forwards to it.

    ``role`` is ``remote`` (publishes downlink topics, receives uplink ones) or
    ``operator``. Warm-up messages (negative ``seq``) are sent until ``quiet``,
    until every path is up; they are not counted.
    """
    import zenoh

    s = peer_session(endpoint)
    direction = "downlink" if role == "remote" else "uplink"
    expected = [t for d, ts in TOPICS.items() if d != direction for t in ts]
    recv: dict[tuple[str, str], tuple[array, array]] = {}
    heard: set[tuple[str, str]] = set()
    ns_len = len(NS) + 1

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        robot, _, rest = str(sample.key_expr)[ns_len:].partition("/")
        topic = rest.rsplit("/", 1)[-1]
        m = msgpack.unpackb(sample.payload.to_bytes())
        rows = recv.get((robot, topic))
        if rows is None:
            rows = recv[(robot, topic)] = (array("q"), array("d"))
        rows[0].append(m["seq"])
        rows[1].append((now - m["stamp_ns"]) * 1e-9)
        heard.add((robot, topic))

    sub = s.declare_subscriber(f"{NS}/*/{role}/in/**", on_sample)
    subscribed.set()
    pubs = []
    if send:
        for i, robot in enumerate(robots):
            for topic in TOPICS[direction]:
                pub = s.declare_publisher(
                    f"{NS}/{robot}/{role}/out/{topic}",
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                pubs.append((robot, topic, pub, _encoder(topic, i)))
    sent: dict[str, int] = {f"{r}/{t}": 0 for r, t, _, _ in pubs}
    while not quiet.is_set():
        for _, _, pub, enc in pubs:
            pub.put(enc(-1, time.time_ns()))
        if all((r, t) in heard for r in robots for t in expected) and not warm.is_set():
            warm.set()
        quiet.wait(0.02)
    go.wait()
    period = 1.0 / RATE_HZ
    n_ticks = round(duration_s * RATE_HZ) if send else 0
    late_ticks = 0
    t_next = time.monotonic()
    for seq in range(n_ticks):
        for robot, topic, pub, enc in pubs:
            pub.put(enc(seq, time.time_ns()))
            sent[f"{robot}/{topic}"] += 1
        t_next += period
        lag = t_next - time.monotonic()
        if lag > 0:
            time.sleep(lag)
        elif lag < -period:
            late_ticks += 1
    stop.wait()
    sub.undeclare()
    out.put(
        {
            "role": role,
            "sent": sent,
            "ticks": n_ticks,
            "late_ticks": late_ticks,
            "received": {
                f"{r}/{t}": (np.frombuffer(v[0], np.int64), np.frombuffer(v[1], np.float64))
                for (r, t), v in recv.items()
            },
        }
    )
    s.close()


def _set_loss(endpoint: str, robots: list[str]) -> None:
    """Switch every robot's downlink to the configured Bernoulli loss."""
    request = json.dumps({"downlink": {"loss": {"model": "bernoulli", "prob": DOWNLINK_LOSS}}})
    s = peer_session(endpoint)
    try:
        for robot in robots:
            replies = list(s.get(f"{NS}/{robot}/channel/config", payload=request, timeout=10.0))
            if len(replies) != 1 or replies[0].ok is None:
                raise RuntimeError(f"{robot}: the channel refused the loss model")
    finally:
        s.close()


def _config(tmp: Path, endpoint: str) -> Path:
    cfg = tmp / f"load-{endpoint.rsplit(':', 1)[1]}.toml"
    cfg.write_text(
        f'[zenoh]\nendpoint = "{endpoint}"\n'
        "[remote]\ncamera_rate_hz = 0.0\n"
        f'[channel.downlink.delay]\nmodel = "constant"\nmean_s = {DOWNLINK_DELAY_S}\n'
        f'[channel.uplink.delay]\nmodel = "constant"\nmean_s = {UPLINK_DELAY_S}\n'
    )
    return cfg


_REPORT = re.compile(
    r"tp-channel: (?:(\S+) )?(downlink|uplink): received (\d+), forwarded (\d+), lost (\d+), "
    r"duplicated (\d+), late (\d+), release error p50 (\d+) µs p99 (\d+) µs"
)


def _channel_report(text: str, single: str) -> dict[str, dict[str, dict[str, int]]]:
    out: dict[str, dict[str, dict[str, int]]] = {}
    for m in _REPORT.finditer(text):
        robot = m.group(1) or single
        out.setdefault(robot, {})[m.group(2)] = {
            "received": int(m.group(3)),
            "forwarded": int(m.group(4)),
            "lost": int(m.group(5)),
            "late": int(m.group(7)),
            "release_p50_us": int(m.group(8)),
            "release_p99_us": int(m.group(9)),
        }
    return out


class CpuMeter:
    """CPU share (of one core) of processes between :meth:`start` and :meth:`stop`."""

    def __init__(self, pids: dict[str, int]) -> None:
        self._procs = {name: psutil.Process(pid) for name, pid in pids.items()}
        self._t0 = 0.0
        self._c0: dict[str, float] = {}
        self.share: dict[str, float] = {}

    def _cpu(self, p: psutil.Process) -> float:
        try:
            t = p.cpu_times()
            return float(t.user + t.system)
        except psutil.Error:
            return 0.0

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._c0 = {n: self._cpu(p) for n, p in self._procs.items()}

    def stop(self) -> None:
        wall = time.monotonic() - self._t0
        self.share = {n: (self._cpu(p) - self._c0[n]) / wall for n, p in self._procs.items()}


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"n": 0, "p50_us": float("nan"), "p99_us": float("nan")}
    return {
        "n": int(x.size),
        "p50_us": float(np.median(x) * 1e6),
        "p99_us": float(np.percentile(x, 99) * 1e6),
    }


def run(n_robots: int, duration_s: float, source: str, tmp: Path) -> dict[str, Any]:
    """One measurement: ``n_robots`` through one channel for ``duration_s``."""
    robots = _robots(n_robots)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = _config(tmp, endpoint)
    channel = subprocess.Popen(
        [sys.executable, "-m", "channel", "--config", str(cfg), "--robots", ",".join(robots)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    remotes: list[subprocess.Popen[str]] = []
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    quiet, go, stop = ctx.Event(), ctx.Event(), ctx.Event()
    procs = []
    try:
        time.sleep(1.0)
        synthetic = source == "synthetic"
        readies = []
        for role, send in (("remote", synthetic), ("operator", True)):
            subscribed, warm = ctx.Event(), ctx.Event()
            p = ctx.Process(
                target=site,
                args=(
                    role,
                    endpoint,
                    robots,
                    send,
                    subscribed,
                    warm,
                    quiet,
                    go,
                    stop,
                    q,
                    duration_s,
                ),
            )
            p.start()
            procs.append(p)
            readies.append((role, subscribed, warm))
        for role, subscribed, _ in readies:
            if not subscribed.wait(30):
                raise RuntimeError(f"the {role} site did not start")
        if not synthetic:
            for robot in robots:
                remotes.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "remote_site", "--config", str(cfg),
                         "--robot-id", robot],
                        stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE,
                        text=True,
                    )
                )  # fmt: skip
        for role, _, warm in readies:
            # The remote site hears the operator's warm-up commands; with real
            # remotes the operator site hears their poses once they are up.
            if not warm.wait(90):
                raise RuntimeError(f"the {role} site never heard every robot")
        # Warm-up over: the loss model is switched on now, so that it counts only
        # the measured messages (this also exercises every robot's config queryable).
        quiet.set()
        time.sleep(0.5)
        _set_loss(endpoint, robots)
        pids = {"channel": channel.pid, "remote site": procs[0].pid, "operator site": procs[1].pid}
        pids.update({f"tp-remote {r}": p.pid for r, p in zip(robots, remotes, strict=False)})
        cpu = CpuMeter({k: v for k, v in pids.items() if v is not None})
        time.sleep(0.5)
        go.set()
        cpu.start()
        time.sleep(duration_s)
        cpu.stop()
        for rp in remotes:
            rp.send_signal(signal.SIGINT)
        time.sleep(DRAIN_S + 0.5)
        stop.set()
        results = {r["role"]: r for r in (q.get(timeout=120) for _ in procs)}
        for p in procs:
            p.join(30)
        remote_out = []
        for rp in remotes:
            out, _ = rp.communicate(timeout=30)
            remote_out.append(out)
        channel.send_signal(signal.SIGINT)
        ch_out, ch_err = channel.communicate(timeout=30)
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
        for rp in [*remotes, channel]:
            if rp.poll() is None:
                rp.kill()
                rp.wait()
    if channel.returncode != 0:
        raise RuntimeError(f"the channel exited {channel.returncode}: {ch_err[-2000:]}")
    report = _channel_report(ch_out, robots[0])
    return _analyse(robots, source, results, report, cpu.share, remote_out, duration_s)


def _analyse(
    robots: list[str],
    source: str,
    results: dict[str, dict[str, Any]],
    channel: dict[str, dict[str, dict[str, int]]],
    cpu: dict[str, float],
    remote_out: list[str],
    duration_s: float,
) -> dict[str, Any]:
    sender = {"downlink": results["remote"], "uplink": results["operator"]}
    receiver = {"downlink": results["operator"], "uplink": results["remote"]}
    configured = {"downlink": DOWNLINK_DELAY_S, "uplink": UPLINK_DELAY_S}
    per_robot: dict[str, Any] = {}
    excess_all: list[np.ndarray] = []
    for robot in robots:
        row: dict[str, Any] = {}
        for direction, topics in TOPICS.items():
            ch = channel.get(robot, {}).get(direction, {})
            got = 0
            unique = 0
            excess = []
            for key, (seqs, delays) in receiver[direction]["received"].items():
                r, topic = key.split("/", 1)
                if r != robot:
                    continue
                if source == "synthetic" or direction == "uplink":
                    keep = seqs >= 0  # warm-up messages are not counted
                    seqs, delays = seqs[keep], delays[keep]
                got += len(seqs)
                unique += len(np.unique(seqs))
                if topic in topics:
                    excess.append(delays - configured[direction])
            if source == "synthetic" or direction == "uplink":
                sent = sum(sender[direction]["sent"].get(f"{robot}/{t}", 0) for t in topics)
            else:  # real remotes: what entered the channel on these topics
                sent = ch.get("received", 0)
            x = np.concatenate(excess) if excess else np.zeros(0)
            excess_all.append(x)
            lost_ch = ch.get("lost", 0)
            row[direction] = {
                "sent": sent,
                "channel_received": ch.get("received", 0),
                "channel_forwarded": ch.get("forwarded", 0),
                "received": got,
                "duplicates": got - unique,
                "lost_by_loss_model": lost_ch,
                "lost_otherwise": sent - unique - lost_ch,
                "loss_rate": lost_ch / max(ch.get("received", 0), 1),
                "release_p50_us": ch.get("release_p50_us"),
                "release_p99_us": ch.get("release_p99_us"),
                "late": ch.get("late"),
                "e2e_excess": _stats(x),
            }
        per_robot[robot] = row
    x_all = np.concatenate(excess_all)
    links = [per_robot[r][d] for r in robots for d in TOPICS]
    release_p50 = [lk["release_p50_us"] for lk in links if lk["release_p50_us"] is not None]
    release_p99 = [lk["release_p99_us"] for lk in links if lk["release_p99_us"] is not None]
    down_rx = sum(per_robot[r]["downlink"]["lost_by_loss_model"] for r in robots)
    down_n = sum(channel.get(r, {}).get("downlink", {}).get("received", 0) for r in robots)
    forwarded = sum(
        channel.get(r, {}).get(d, {}).get("forwarded", 0) for r in robots for d in TOPICS
    )
    return {
        "robots": len(robots),
        "source": source,
        "duration_s": duration_s,
        "channel_msgs_per_s": forwarded / duration_s,
        "release_error_p50_us_worst_link": max(release_p50) if release_p50 else None,
        "release_error_p50_us_median_link": float(np.median(release_p50)) if release_p50 else None,
        "release_error_p99_us_worst_link": max(release_p99) if release_p99 else None,
        "e2e_excess_all": _stats(x_all),
        "lost_otherwise_total": int(sum(lk["lost_otherwise"] for lk in links)),
        "downlink_loss_rate": down_rx / max(down_n, 1),
        "configured_downlink_loss": DOWNLINK_LOSS,
        "generator_late_ticks": {k: v["late_ticks"] for k, v in results.items()},
        "cpu_share": cpu,
        "remote_summaries": [
            line for out in remote_out for line in out.splitlines() if "steps;" in line
        ],
        "per_robot": per_robot,
    }


def _print(name: str, r: dict[str, Any]) -> None:
    e = r["e2e_excess_all"]
    print(f"{name}: {r['robots']} robot(s), {r['source']}, {r['duration_s']:.0f} s, "
          f"{r['channel_msgs_per_s']:.0f} msg/s through the channel")  # fmt: skip
    print(f"  channel release error: median link p50 {r['release_error_p50_us_median_link']:.0f} µs, "
          f"worst link p50 {r['release_error_p50_us_worst_link']:.0f} µs, "
          f"worst link p99 {r['release_error_p99_us_worst_link']:.0f} µs   (target median <= 1000)")  # fmt: skip
    print(f"  end-to-end delay - configured: median {e['p50_us']:.0f} µs, p99 {e['p99_us']:.0f} µs "
          f"over {e['n']} messages")  # fmt: skip
    print(f"  lost other than by the loss model: {r['lost_otherwise_total']}   (target 0); "
          f"downlink loss {100 * r['downlink_loss_rate']:.2f} % (configured "
          f"{100 * r['configured_downlink_loss']:.0f} %)")  # fmt: skip
    print(f"  generator ticks more than a period late: {r['generator_late_ticks']}")
    print("  per robot (sent / received / lost by model / lost otherwise; "
          "release p50/p99 µs; e2e excess p50/p99 µs):")  # fmt: skip
    for robot, row in r["per_robot"].items():
        parts = []
        for d, lk in row.items():
            ee = lk["e2e_excess"]
            parts.append(f"{d} {lk['sent']}/{lk['received']}/{lk['lost_by_loss_model']}/"
                         f"{lk['lost_otherwise']}  {lk['release_p50_us']}/{lk['release_p99_us']}"
                         f"  {ee['p50_us']:.0f}/{ee['p99_us']:.0f}")  # fmt: skip
        print(f"    {robot:8s} " + "   ".join(parts))
    print(
        "  CPU, % of one core: "
        + ", ".join(f"{k} {100 * v:.0f}" for k, v in r["cpu_share"].items())
    )
    for line in r["remote_summaries"][:3]:
        print(f"  {line}")


def _ratios(base: dict[str, Any], load: dict[str, Any]) -> dict[str, float]:
    def ratio(a: float | None, b: float | None) -> float:
        return float(b / a) if a and b is not None else float("nan")

    return {
        "release_error_p50": ratio(
            base["release_error_p50_us_median_link"], load["release_error_p50_us_median_link"]
        ),
        "e2e_excess_p50": ratio(base["e2e_excess_all"]["p50_us"], load["e2e_excess_all"]["p50_us"]),
        "e2e_excess_p99": ratio(base["e2e_excess_all"]["p99_us"], load["e2e_excess_all"]["p99_us"]),
        "channel_cpu_per_robot": ratio(
            base["cpu_share"]["channel"] / base["robots"],
            load["cpu_share"]["channel"] / load["robots"],
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="load run length (s)")
    parser.add_argument("--baseline-duration", type=float, default=20.0,
                        help="one-robot baseline length (s)")  # fmt: skip
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--source", choices=("synthetic", "remote", "both"), default="synthetic")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="tp-load-"))
    sources = ("synthetic", "remote") if args.source == "both" else (args.source,)
    report: dict[str, Any] = {}
    for source in sources:
        base = run(1, args.baseline_duration, source, tmp)
        _print(f"baseline [{source}]", base)
        load = run(args.robots, args.duration, source, tmp)
        _print(f"load [{source}]", load)
        ratios = _ratios(base, load)
        print("  ratio load / baseline: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
        # The receiver's figure holds two Zenoh hops and its own queueing: what the
        # load adds to it is measured against the baseline of the same run.
        added_us = load["e2e_excess_all"]["p50_us"] - base["e2e_excess_all"]["p50_us"]
        ok = (
            load["release_error_p50_us_worst_link"] is not None
            and load["release_error_p50_us_worst_link"] <= 1000
            and added_us <= 1000
            and load["lost_otherwise_total"] == 0
        )
        print(f"  end-to-end median excess added by the load: {added_us:.0f} µs")
        print(f"  targets (median release error <= 1 ms on every link, <= 1 ms added end to end, "
              f"nothing lost but by the loss model): {'met' if ok else 'NOT met'}")  # fmt: skip
        report[source] = {"baseline": base, "load": load, "ratio": ratios, "targets_met": ok}
    out = Path("benchmarks/results/load.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"written: {out}")


if __name__ == "__main__":
    main()
