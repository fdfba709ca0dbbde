"""The channel's overhead, fidelity and throughput, measured on the real process.

Runs ``python -m channel`` with a publisher and a subscriber in two other
processes (real Zenoh sessions on loopback) and prints:

* zero-delay overhead: one-way latency through the channel minus the direct
  publisher -> subscriber hop measured in the same run, at 500 Hz each way
  (targets: median <= 200 µs, p99 <= 600 µs);
* fidelity under gamma(100 ms, 20 ms) and gaussian(100 ms, 10 ms), 10,000
  messages each: realized minus target release time (the channel's own
  figures; targets median <= 100 µs, p99 <= 1 ms) and the Kolmogorov-Smirnov
  distance between realized delays and the configured distribution (target
  <= 0.015);
* throughput: the highest rate forwarded with a 10 ms delay and nothing lost
  (target >= 20,000 messages/s).

    python benchmarks/channel.py [--quick]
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
from pathlib import Path

# Run from anywhere without this folder shadowing a package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for _proc alone
from _proc import free_port, peer_session

sys.path.pop(0)

import msgpack
import numpy as np

NS = "tp/robot1"


def subscriber(endpoint: str, keys: list[str], ready: object, done: object, out: object) -> None:
    """Record (key, seq, latency s) of every message on ``keys`` until ``done``."""
    s = peer_session(endpoint)
    rows: dict[str, list[tuple[int, float]]] = {k: [] for k in keys}

    def make(k: str):  # type: ignore[no-untyped-def]
        lst = rows[k]

        def cb(sample) -> None:  # type: ignore[no-untyped-def]
            now = time.time_ns()
            m = msgpack.unpackb(sample.payload.to_bytes())
            if m["seq"] < 0:
                warm.add(k)  # a warm-up message: the path is up
                return
            lst.append((m["seq"], (now - m["stamp_ns"]) * 1e-9))

        return cb

    warm: set[str] = set()
    subs = [s.declare_subscriber(k, make(k)) for k in keys]
    deadline = time.monotonic() + 30
    while len(warm) < len(keys) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # let warm-up messages still in flight drain
    ready.set()  # type: ignore[attr-defined]
    done.wait()  # type: ignore[attr-defined]
    time.sleep(0.5)
    for sub in subs:
        sub.undeclare()
    out.put({k: v for k, v in rows.items()})  # type: ignore[attr-defined]
    s.close()


def publisher(endpoint: str, keys: list[str], n: int, rate_hz: float, go: object) -> None:
    """Publish ``n`` stamped messages on every key of ``keys`` at ``rate_hz``."""
    s = peer_session(endpoint)
    pubs = [s.declare_publisher(k) for k in keys]
    while not go.wait(0.01):  # type: ignore[attr-defined]
        for p in pubs:  # warm-up until every path is up (seq -1 is not recorded)
            p.put(msgpack.packb({"ver": 1, "seq": -1, "stamp_ns": time.time_ns()}))
    batch = max(1, int(rate_hz / 1000))  # at most 1000 wake-ups a second
    period = batch / rate_hz
    t = time.monotonic()
    for seq0 in range(0, n, batch):
        for seq in range(seq0, min(n, seq0 + batch)):
            stamp = time.time_ns()
            for p in pubs:
                p.put(msgpack.packb({"ver": 1, "seq": seq, "stamp_ns": stamp}))
        t += period
        time.sleep(max(0.0, t - time.monotonic()))
    time.sleep(0.3)
    s.close()


def _start_channel(tmp: Path, endpoint: str, downlink: str, uplink: str) -> subprocess.Popen[str]:
    cfg = tmp / "bench.toml"
    cfg.write_text(
        f'[zenoh]\nendpoint = "{endpoint}"\n'
        f"[channel.downlink.delay]\n{downlink}\n[channel.uplink.delay]\n{uplink}\n"
    )
    p = subprocess.Popen(
        [sys.executable, "-m", "channel", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(1.5)
    return p


def _stop_channel(p: subprocess.Popen[str]) -> dict[str, dict[str, float]]:
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    if p.returncode != 0 or "Traceback" in err:
        print(f"channel exited {p.returncode}:\n{err[-2000:]}", file=sys.stderr)
    res = {}
    for m in re.finditer(
        r"tp-channel: (\w+): received (\d+), forwarded (\d+), lost (\d+), duplicated \d+, "
        r"late (\d+), release error p50 (\d+) µs p99 (\d+) µs",
        out,
    ):
        res[m.group(1)] = {
            "received": int(m.group(2)),
            "forwarded": int(m.group(3)),
            "release_p50_us": float(m.group(6)),
            "release_p99_us": float(m.group(7)),
        }
    return res


def _run(endpoint: str, pub_keys: list[str], sub_keys: list[str], n: int, rate: float) -> dict:
    ctx = mp.get_context("spawn")
    ready, go, done = ctx.Event(), ctx.Event(), ctx.Event()
    q = ctx.Queue()
    sub = ctx.Process(target=subscriber, args=(endpoint, sub_keys, ready, done, q))
    pub = ctx.Process(target=publisher, args=(endpoint, pub_keys, n, rate, go))
    sub.start()
    pub.start()
    if not ready.wait(40):
        raise RuntimeError("the subscriber never heard the publisher")
    go.set()
    pub.join()
    time.sleep(0.5)
    done.set()
    rows = q.get(timeout=60)
    sub.join()
    return rows


def _ks(delays: np.ndarray, model) -> float:  # type: ignore[no-untyped-def]
    x = np.sort(delays)
    F = model.cdf(x)
    n = len(x)
    return float(max(np.max(np.arange(1, n + 1) / n - F), np.max(F - np.arange(n) / n)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer messages (a smoke run)")
    args = parser.parse_args()
    from tp_common.model.delays import make_delay

    scale = 0.2 if args.quick else 1.0
    tmp = Path(tempfile.mkdtemp(prefix="tp-bench-"))
    report: dict[str, object] = {}

    # 1. Zero-delay overhead against the direct hop, 500 Hz each way.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ch = _start_channel(
        tmp, endpoint, 'model = "constant"\nmean_s = 0.0', 'model = "constant"\nmean_s = 0.0'
    )
    n = int(5000 * scale)
    down, up = f"{NS}/remote/out/pose", f"{NS}/operator/out/cmd_vel"
    rows = _run(
        endpoint,
        [down, up, "bench/direct/a", "bench/direct/b"],
        [f"{NS}/operator/in/pose", f"{NS}/remote/in/cmd_vel", "bench/direct/a", "bench/direct/b"],
        n,
        500.0,
    )
    _stop_channel(ch)
    via = np.array([d for _, d in rows[f"{NS}/operator/in/pose"] + rows[f"{NS}/remote/in/cmd_vel"]])
    direct = np.array([d for _, d in rows["bench/direct/a"] + rows["bench/direct/b"]])
    over = {
        "direct_median_us": float(np.median(direct) * 1e6),
        "direct_p99_us": float(np.percentile(direct, 99) * 1e6),
        "channel_median_us": float(np.median(via) * 1e6),
        "channel_p99_us": float(np.percentile(via, 99) * 1e6),
        "received": [len(via), 2 * n],
    }
    over["overhead_median_us"] = over["channel_median_us"] - over["direct_median_us"]
    over["overhead_p99_us"] = over["channel_p99_us"] - over["direct_p99_us"]
    report["overhead"] = over
    hop_s = float(np.median(direct))

    # 2. Fidelity: 10,000 messages through each uncertain delay.
    fid = {}
    n = int(10000 * scale)
    for name, spec, model in (
        ("gamma(100 ms, 20 ms)", 'model = "gamma"\nmean_s = 0.1\nstd_s = 0.02',
         make_delay("gamma", 0.1, 0.02)),
        ("gaussian(100 ms, 10 ms)", 'model = "gaussian"\nmean_s = 0.1\nstd_s = 0.01',
         make_delay("gaussian", 0.1, 0.01)),
    ):  # fmt: skip
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        ch = _start_channel(tmp, endpoint, spec, 'model = "constant"\nmean_s = 0.0')
        rows = _run(endpoint, [down], [f"{NS}/operator/in/pose"], n, 2000.0)
        chs = _stop_channel(ch)
        d = np.array([v for _, v in rows[f"{NS}/operator/in/pose"]]) - hop_s
        fid[name] = {
            "messages": len(d),
            "release_error_p50_us": chs["downlink"]["release_p50_us"],
            "release_error_p99_us": chs["downlink"]["release_p99_us"],
            "ks": _ks(d, model),
            "realized_mean_ms": float(d.mean() * 1e3),
            "realized_std_ms": float(d.std() * 1e3),
        }
    report["fidelity"] = fid

    # 3. Throughput with a 10 ms delay: the highest rate with nothing lost.
    thr = {}
    best = 0
    for rate in (5000, 10000, 20000, 30000, 40000):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        ch = _start_channel(
            tmp, endpoint, 'model = "constant"\nmean_s = 0.01', 'model = "constant"\nmean_s = 0.0'
        )
        n = int(rate * 2 * max(scale, 0.5))
        rows = _run(endpoint, [down], [f"{NS}/operator/in/pose"], n, float(rate))
        _stop_channel(ch)
        got = len(rows[f"{NS}/operator/in/pose"])
        thr[str(rate)] = {"sent": n, "received": got}
        if got == n:
            best = rate
        else:
            break
    report["throughput"] = {"by_rate": thr, "max_lossless_msgs_per_s": best}

    o = report["overhead"]
    print("zero-delay overhead (channel minus direct hop), 500 Hz each way:")
    print(
        f"  direct hop       median {o['direct_median_us']:7.0f} µs   p99 {o['direct_p99_us']:7.0f} µs"
    )
    print(
        f"  through channel  median {o['channel_median_us']:7.0f} µs   p99 {o['channel_p99_us']:7.0f} µs"
    )
    print(f"  overhead         median {o['overhead_median_us']:7.0f} µs   p99 {o['overhead_p99_us']:7.0f} µs"
          "   (targets 200 / 600)")  # fmt: skip
    print("fidelity:")
    for name, f in fid.items():
        print(f"  {name:24s} n={f['messages']:5d}  release error p50 {f['release_error_p50_us']:5.0f} µs"
              f" p99 {f['release_error_p99_us']:5.0f} µs  KS {f['ks']:.4f}"
              f"  (realized {f['realized_mean_ms']:.2f} ± {f['realized_std_ms']:.2f} ms)")  # fmt: skip
    print("  targets: release p50 <= 100 µs, p99 <= 1000 µs, KS <= 0.015")
    print("throughput (10 ms delay), sent / received:")
    for rate, t in thr.items():
        print(f"  {int(rate):6d} msg/s: {t['sent']} / {t['received']}")
    print(f"  highest lossless rate: {best} msg/s   (target >= 20000)")
    out = Path("benchmarks/results/channel.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"written: {out}")


if __name__ == "__main__":
    main()
