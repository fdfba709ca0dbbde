"""A reconfiguration flood against the running loop: does the control plane
starve the data plane?

Runs the real loop (tp-channel, tp-remote, tp-operator on the raster path,
camera off), every process a client of one tp-router as in the secure
deployment (``--peer`` for the loopback default), twice in one go: a baseline,
then with ``--rate`` no-op
``channel/config`` requests a second for ``--flood-s`` seconds from a peer
session (the attack of issue 17, from an identity that may query). For each run
it prints the downlink pose rate seen at the operator's key (the worst 1 s
window during the flood, as a share of the 500 Hz sent), the operator's
feedback losses, the robot's watchdog trips while the operator drove, the
AS-EKF RMSE, and the channel's control counters; then the ratios flood /
baseline.

    python benchmarks/control_flood.py [--rate 1000] [--flood-s 5] [--peer]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
from _proc import free_port, peer_session

ROOT = "tp/robot1"
NOOP = json.dumps({"uplink": {"delay": {"model": "constant", "mean_s": 0.0}}})


def _config(tmp: Path, endpoint: str) -> Path:
    path = tmp / "run.toml"
    path.write_text(
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
camera_rate_hz = 0.0
[operator]
out_dir = "{tmp / "runs"}"
settle_s = 0.5
view_rate_hz = 0.0
view_error_rate_hz = 0.0
[operator.raster]
legs = 2
leg_m = 1.5
"""
    )
    return path


def _start(module: str, cfg: Path, *flags: str) -> subprocess.Popen[str]:
    # From the run's directory: this folder's scripts would shadow the packages.
    return subprocess.Popen(
        [sys.executable, "-m", module, "--config", str(cfg), *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cfg.parent,
    )


class Probe:
    """Pose arrivals at the operator's key and the robot's latest stats."""

    def __init__(self, session) -> None:  # type: ignore[no-untyped-def]
        self.arrivals: list[float] = []
        self.remote_stats: dict[str, object] = {}
        self.channel_stats: dict[str, object] = {}
        self._subs = [
            session.declare_subscriber(
                f"{ROOT}/operator/in/pose", lambda s: self.arrivals.append(time.monotonic())
            ),
            session.declare_subscriber(f"{ROOT}/remote/out/stats", self._on_remote),
            session.declare_subscriber(f"{ROOT}/channel/stats", self._on_channel),
        ]

    def _on_remote(self, s) -> None:  # type: ignore[no-untyped-def]
        self.remote_stats = msgpack.unpackb(s.payload.to_bytes())

    def _on_channel(self, s) -> None:  # type: ignore[no-untyped-def]
        self.channel_stats = msgpack.unpackb(s.payload.to_bytes())

    def worst_rate_hz(self, t0: float, t1: float) -> float:
        """Fewest poses in any 1 s window within [t0, t1] (Hz)."""
        a = [t for t in self.arrivals if t0 <= t <= t1]
        worst, j = float("inf"), 0
        for i, start in enumerate(a):
            if start + 1.0 > t1:
                break
            while j < len(a) and a[j] < start + 1.0:
                j += 1
            worst = min(worst, j - i)
        return worst


def flood(session, rate_hz: float, seconds: float, counts: dict[str, int]) -> None:  # type: ignore[no-untyped-def]
    """``rate_hz`` no-op reconfigurations a second for ``seconds``; replies counted."""
    lock = threading.Lock()

    def on_reply(reply) -> None:  # type: ignore[no-untyped-def]
        key = "ok" if reply.ok is not None else reply.err.payload.to_string().split(":")[0]
        with lock:
            counts[key] = counts.get(key, 0) + 1

    t = time.monotonic()
    end = t + seconds
    while t < end:
        session.get(f"{ROOT}/channel/config", on_reply, payload=NOOP, timeout=2.0)
        counts["sent"] = counts.get("sent", 0) + 1
        t += 1.0 / rate_hz
        time.sleep(max(0.0, t - time.monotonic()))


def _client_session(endpoint: str):  # type: ignore[no-untyped-def]
    from tp_common.session import join

    return join(endpoint, "client")


def run(rate_hz: float, flood_s: float, peer: bool) -> dict[str, object]:
    """One loop; a flood of ``rate_hz`` for ``flood_s`` (0: none) 2 s into the drive."""
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cfg = _config(tmp, endpoint)
        router = None
        flags: tuple[str, ...] = ()
        if not peer:
            router = subprocess.Popen(
                [sys.executable, "-m", "tp_common.router", "--listen", endpoint],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp,
            )  # fmt: skip
            time.sleep(1.5)
            flags = ("--mode", "client", "--connect", endpoint)
        channel = _start("channel", cfg, *flags)
        remote = _start("remote_site", cfg, *flags)
        session = peer_session(endpoint) if peer else _client_session(endpoint)
        probe = Probe(session)
        deadline = time.monotonic() + 30
        while len(probe.arrivals) < 500 and time.monotonic() < deadline:
            time.sleep(0.05)
        operator = _start("operator_site", cfg, *flags)
        time.sleep(2.5)
        counts: dict[str, int] = {}
        t0 = time.monotonic()
        if flood_s > 0:
            flood(session, rate_hz, flood_s, counts)
        else:
            time.sleep(5.0)
        t1 = time.monotonic()
        trips_seen = []
        while operator.poll() is None:
            trips_seen.append(probe.remote_stats.get("watchdog_trips", 0))
            time.sleep(0.1)
        time.sleep(1.2)
        out = {
            "worst_pose_rate_hz": probe.worst_rate_hz(t0, t1 + 1.0),
            "watchdog_trips_while_driving": max(trips_seen[:-3] or [0]),
            "channel_config": probe.channel_stats.get("config", {}),
            "replies": counts,
        }
        session.close()
        for p in (channel, remote, router):
            if p is not None:
                p.send_signal(signal.SIGINT)
                p.communicate(timeout=30)
        _, op_err = operator.communicate()
        files = list((tmp / "runs").glob("*/metrics.json"))
        if not files:
            raise SystemExit(f"the operator wrote no metrics: {op_err[-2000:]}")
        metrics_file = files[0]
        summary = json.loads(metrics_file.read_text())
        out["feedback_losses"] = summary["faults"]["feedback_losses"]
        out["asekf_rmse_mm"] = summary["metrics"]["asekf"]["rmse_mm"]
        out["operator_exit"] = operator.returncode
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="requests a second")
    parser.add_argument("--flood-s", type=float, default=5.0, help="flood duration (s)")
    parser.add_argument("--peer", action="store_true", help="peer mode, no router")
    args = parser.parse_args()
    base = run(args.rate, 0.0, args.peer)
    attack = run(args.rate, args.flood_s, args.peer)
    for name, r in (("baseline", base), ("flood", attack)):
        print(
            f"{name:>8}: worst 1 s pose rate {r['worst_pose_rate_hz']:.0f} Hz "
            f"({r['worst_pose_rate_hz'] / 500 * 100:.1f} % of 500); feedback losses "
            f"{r['feedback_losses']}; watchdog trips while driving "
            f"{r['watchdog_trips_while_driving']}; AS-EKF RMSE {r['asekf_rmse_mm']:.2f} mm; "
            f"channel config {r['channel_config']}; replies {r['replies']}"
        )
    print(
        f"ratio flood / baseline: worst pose rate "
        f"{attack['worst_pose_rate_hz'] / base['worst_pose_rate_hz']:.3f}, AS-EKF RMSE "
        f"{attack['asekf_rmse_mm'] / base['asekf_rmse_mm']:.2f}"
    )
    ok = (
        attack["worst_pose_rate_hz"] >= 0.95 * 500
        and attack["feedback_losses"] == 0
        and attack["watchdog_trips_while_driving"] == 0
    )
    print(
        "target (poses >= 95 % of rate, no feedback lost, no watchdog trip):",
        "met" if ok else "NOT met",
    )


if __name__ == "__main__":
    main()
