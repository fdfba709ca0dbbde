"""The browser console, measured in a real headless Chromium against the three
real processes (``tp-channel``, ``tp-remote``, ``tp-operator``) on loopback.

* **Key to wire**: a key pressed in the page (Playwright's keyboard, through
  Chromium's input pipeline) to the first ``cmd_vel`` that carries it on the
  operator's command key (``operator/out/cmd_vel``, a Zenoh subscriber in this
  script, before the channel); and a key released to the first zero command.
  Timed from just before the key is sent to Chromium (so the input pipeline is
  included), and from the page's own event time (``performance.timeOrigin +
  event.timeStamp``), both on this machine's wall clock. Up and down arrows
  alternate, held 0.25 s, at random phases against the 50 Hz commands.
  Baseline, in the same run: a bare WebSocket client (aiohttp, no browser)
  sending the same drive messages. For scale: a command that waited for the
  50 Hz command clock instead of going out at once (``TickInput.command_now``)
  would wait up to a period for it (median 10 ms, p99 19.8 ms) on top.
* **CPU**: the operator process's CPU (its main process, from ``/proc``; its
  renderer child apart) while the raster path drives, with ``--ui web`` and a
  page open against ``--ui none``, at the default rates, in alternating runs
  of one invocation; with the operator's own loop timing from its metrics.json
  (longest command period, pose-to-estimate p99): the console must not disturb
  the 500 Hz estimator loop.
* **Images**: what a frame costs as raw RGB and as JPEG (Pillow, the
  configured quality), on the robot's real camera frames.

Targets (issue 16): key press to cmd_vel p99 <= 30 ms; key release to zero
p99 <= 30 ms; the console adds at most 10 % of a core to the operator process.

    python benchmarks/console.py [--trials 60] [--cpu-runs 2] [--window-s 20]
                                 [--screenshot docs/console.png]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import random
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

# Run from anywhere without this folder shadowing a package (channel, estimator)
# or the standard library (operator); the folder is on the path only for _proc.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for _proc alone
from _proc import cpu_s, descendants, free_port, peer_session

sys.path.pop(0)

import numpy as np
import zenoh

from tp_common.config import load_config
from tp_common.wire import decode_camera, decode_cmd_vel

ROOT = "tp/robot1"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: The operator's command period at the default rate (s): the floor's width.
COMMAND_PERIOD_S = 0.02
HOLD_S = 0.25
#: Time from "driving" to the CPU window (s): start-up, the first page's load.
WARMUP_S = 6.0
TARGET_MS = 30.0
TARGET_CPU_PCT = 10.0
_URL = re.compile(r"operator console: (http://\S+)")
# Records the page's own key event times (epoch ms), for the second clock.
_EVENT_PROBE = """
window.__keys = [];
for (const type of ["keydown", "keyup"]) document.addEventListener(type, (e) =>
  window.__keys.push([type, performance.timeOrigin + e.timeStamp]), true);
"""


def pct(x: list[float], q: float) -> float:
    """The ``q`` percentile of ``x`` (NaN if empty)."""
    return float(np.percentile(x, q)) if x else float("nan")


class Procs:
    """The three processes of one run, their output in files."""

    def __init__(self, workdir: Path, toml: str, operator_flags: tuple[str, ...]) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        workdir.mkdir(parents=True, exist_ok=True)
        self.dir = workdir
        self.cfg = workdir / "run.toml"
        self.cfg.write_text(f'[zenoh]\nendpoint = "{self.endpoint}"\n{toml}')
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        for name, module, flags in (
            ("channel", "channel", ()),
            ("remote", "remote_site", ()),
            ("operator", "operator_site", operator_flags),
        ):
            out = (workdir / f"{name}.out").open("wb")
            err = (workdir / f"{name}.err").open("wb")
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", module, "--config", str(self.cfg), *flags],
                stdout=out, stderr=err, cwd=workdir,
            )  # fmt: skip

    def output(self, name: str) -> str:
        return (self.dir / f"{name}.out").read_text() + (self.dir / f"{name}.err").read_text()

    def wait_for(self, name: str, pattern: str, timeout_s: float = 60.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = re.search(pattern, self.output(name))
            if m:
                return m
            if self.procs[name].poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(f"{name}: no {pattern!r}:\n{self.output(name)[-3000:]}")

    def stop(self) -> None:
        for name in ("operator", "remote", "channel"):
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class Commands:
    """The operator's commands as they go out, with their arrival times (ns)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.rows: list[tuple[int, float]] = []
        self.frames: list[bytes] = []
        self._subs = [
            session.declare_subscriber(f"{ROOT}/operator/out/cmd_vel", self._on_cmd),
            session.declare_subscriber(f"{ROOT}/operator/in/camera", self._on_camera),
        ]

    def _on_cmd(self, s: zenoh.Sample) -> None:
        now = time.time_ns()
        c = decode_cmd_vel(s.payload.to_bytes())
        with self._lock:
            self.rows.append((now, c.linear))

    def _on_camera(self, s: zenoh.Sample) -> None:
        if len(self.frames) < 50:
            self.frames.append(decode_camera(s.payload.to_bytes()).data)

    def first_after(self, t_ns: int, pred: Any, timeout_s: float = 2.0) -> int:
        """Arrival (ns) of the first command after ``t_ns`` whose linear speed
        satisfies ``pred``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                hits = [t for t, v in self.rows if t > t_ns and pred(v)]
            if hits:
                return hits[0]
            time.sleep(0.001)
        raise RuntimeError("no such command on the wire")


def _web_toml(workdir: Path) -> str:
    return f"""
[operator]
source = "web"
out_dir = "{workdir / "runs"}"
[operator.ui]
bind = "127.0.0.1:0"
"""


def _trial_keys(trials: int) -> list[str]:
    return ["ArrowUp" if i % 2 == 0 else "ArrowDown" for i in range(trials)]


def latency_browser(page: Any, cmds: Commands, trials: int, rng: random.Random) -> dict[str, Any]:
    """Key press and release to the wire, through Chromium."""
    page.evaluate(_EVENT_PROBE)
    press, release, press_ev, release_ev = [], [], [], []
    for key in _trial_keys(trials):
        time.sleep(rng.uniform(0.15, 0.35))
        sign = 1.0 if key == "ArrowUp" else -1.0
        t0 = time.time_ns()
        page.keyboard.down(key)
        t_on = cmds.first_after(t0, lambda v, s=sign: v * s > 0)
        time.sleep(HOLD_S)
        t1 = time.time_ns()
        page.keyboard.up(key)
        t_off = cmds.first_after(t1, lambda v: v == 0.0)
        (down_ms, up_ms) = [t for _, t in page.evaluate("window.__keys.splice(0)")][:2]
        press.append((t_on - t0) * 1e-6)
        release.append((t_off - t1) * 1e-6)
        press_ev.append(t_on * 1e-6 - down_ms)
        release_ev.append(t_off * 1e-6 - up_ms)
    return {"press_ms": press, "release_ms": release, "press_event_ms": press_ev,
            "release_event_ms": release_ev}  # fmt: skip


def latency_bare(url: str, cmds: Commands, trials: int, rng: random.Random) -> dict[str, Any]:
    """The same with a bare WebSocket client: no browser."""
    import aiohttp

    ws_url = url.replace("http", "ws", 1).replace("/?", "/ws?")

    async def go() -> dict[str, Any]:
        press, release = [], []
        async with aiohttp.ClientSession() as s, s.ws_connect(ws_url) as ws:
            while json.loads((await ws.receive()).data)["type"] != "role":
                pass
            await ws.send_json({"type": "drive", "linear": 0, "angular": 0})
            loop = asyncio.get_running_loop()
            for key in _trial_keys(trials):
                await asyncio.sleep(rng.uniform(0.15, 0.35))
                sign = 1.0 if key == "ArrowUp" else -1.0
                t0 = time.time_ns()
                await ws.send_json({"type": "drive", "linear": sign, "angular": 0})
                t_on = await loop.run_in_executor(
                    None, cmds.first_after, t0, lambda v, s=sign: v * s > 0
                )
                held_until = time.monotonic() + HOLD_S
                while time.monotonic() < held_until:  # the page's heartbeat
                    await asyncio.sleep(0.05)
                    await ws.send_json({"type": "drive", "linear": sign, "angular": 0})
                t1 = time.time_ns()
                await ws.send_json({"type": "drive", "linear": 0, "angular": 0})
                t_off = await loop.run_in_executor(None, cmds.first_after, t1, lambda v: v == 0.0)
                press.append((t_on - t0) * 1e-6)
                release.append((t_off - t1) * 1e-6)
        return {"press_ms": press, "release_ms": release}

    with ThreadPoolExecutor(1) as pool:
        return pool.submit(lambda: asyncio.run(go())).result()


def screenshot(workdir: Path, path: Path) -> None:
    """The console while driving an arc through 0.25 s each way (so that the
    delayed pose lags the estimate visibly), with its trails."""
    from playwright.sync_api import sync_playwright

    delay = '{ model = "constant", mean_s = 0.25 }'
    toml = (f"{_web_toml(workdir)}[channel.uplink]\ndelay = {delay}\n"
            f"[channel.downlink]\ndelay = {delay}\n")  # fmt: skip
    procs = Procs(workdir, toml, ())
    try:
        url = procs.wait_for("operator", _URL.pattern).group(1)
        procs.wait_for("operator", "driving with the web source")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 860})
            page.goto(url)
            page.wait_for_selector("#robot-status:has-text('alive')")
            page.keyboard.press("+")
            page.keyboard.down("ArrowUp")
            time.sleep(1.5)
            page.keyboard.down("ArrowLeft")
            time.sleep(3.0)
            page.screenshot(path=str(path))
            page.keyboard.up("ArrowLeft")
            page.keyboard.up("ArrowUp")
            browser.close()
    finally:
        procs.stop()


def run_latency(workdir: Path, trials: int) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    procs = Procs(workdir, _web_toml(workdir), ())
    session = peer_session(procs.endpoint)
    rng = random.Random(16)
    try:
        url = procs.wait_for("operator", _URL.pattern).group(1)
        procs.wait_for("operator", "driving with the web source")
        cmds = Commands(session)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(url)
            page.wait_for_selector("#role:has-text('you drive')")
            page.wait_for_selector("#robot-status:has-text('alive')")
            out = {"browser": latency_browser(page, cmds, trials, rng)}
            page.close()
            browser.close()
        time.sleep(0.5)  # the page's socket is closed: the bare client drives
        out["bare"] = latency_bare(url, cmds, trials, rng)
        out["frames"] = list(cmds.frames)
        return out
    finally:
        session.close()
        procs.stop()


def run_cpu(workdir: Path, ui: str, window_s: float) -> dict[str, Any]:
    """The operator's CPU while the raster path drives, with the console and a
    page open (``ui = "web"``) or without (``"none"``)."""
    from playwright.sync_api import sync_playwright

    toml = f'[operator]\nout_dir = "{workdir / "runs"}"\n[operator.ui]\nbind = "127.0.0.1:0"\n'
    procs = Procs(workdir, toml, ("--ui", ui))
    try:
        procs.wait_for("operator", "driving with the raster source")
        with sync_playwright() as pw:
            browser = None
            if ui == "web":
                url = procs.wait_for("operator", _URL.pattern).group(1)
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(url)
                page.wait_for_selector("#robot-status:has-text('alive')")
            pid = procs.procs["operator"].pid
            time.sleep(WARMUP_S)
            kids = descendants(pid)
            # The browser: this script's descendants but the run's processes and theirs.
            run = {p.pid for p in procs.procs.values()}
            run |= {k for p in run for k in descendants(p)}
            page_procs = [k for k in descendants(os.getpid()) if k not in run]

            def sample() -> tuple[float, float, float, float]:
                return (cpu_s(pid), sum(cpu_s(k) for k in kids),
                        sum(cpu_s(k) for k in page_procs), time.monotonic())  # fmt: skip

            c0, k0, b0, t0 = sample()
            time.sleep(window_s)
            c1, k1, b1, t1 = sample()
            if browser is not None:
                states = page.evaluate("document.getElementById('cmd').textContent")
                assert states.startswith("command:"), states
                browser.close()
        procs.procs["operator"].send_signal(signal.SIGINT)
        procs.procs["operator"].wait(timeout=60)
        metrics = json.loads(next((workdir / "runs").glob("*/metrics.json")).read_text())
        return {
            "cpu_main_pct": 100.0 * (c1 - c0) / (t1 - t0),
            "cpu_children_pct": 100.0 * (k1 - k0) / (t1 - t0),
            "cpu_browser_pct": 100.0 * (b1 - b0) / (t1 - t0),
            "longest_period_ms": metrics["loop"]["longest_period_ms"],
            "pose_to_estimate_p99_ms": metrics["pose_to_estimate_latency_ms"]["p99"],
            "states_sent": metrics.get("console", {}).get("states_sent", 0),
        }
    finally:
        procs.stop()


def image_costs(frames: list[bytes], quality: int) -> dict[str, float]:
    """Bytes and encoding time (µs) of a camera frame, raw and as JPEG."""
    from PIL import Image

    cfg = load_config()
    w, h = cfg.remote.camera_width_px, cfg.remote.camera_height_px
    sizes, times = [], []
    for data in frames or [bytes(w * h * 3)]:
        t0 = time.perf_counter()
        buf = io.BytesIO()
        Image.frombytes("RGB", (w, h), data).save(buf, "JPEG", quality=quality)
        times.append((time.perf_counter() - t0) * 1e6)
        sizes.append(len(buf.getvalue()))
    return {"raw_bytes": float(w * h * 3), "jpeg_bytes": statistics.median(sizes),
            "jpeg_encode_us": statistics.median(times), "frames": float(len(frames))}  # fmt: skip


def _line(name: str, x: list[float], base: list[float] | None = None) -> str:
    s = f"  {name:<38} median {pct(x, 50):6.1f} ms  p99 {pct(x, 99):6.1f} ms  max {max(x):6.1f} ms"
    if base:
        s += f"  ({pct(x, 50) / pct(base, 50):.2f}x / {pct(x, 99) / pct(base, 99):.2f}x the bare client)"
    return s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=100, help="key presses (default 100)")
    parser.add_argument("--cpu-runs", type=int, default=2, help="runs of each mode (default 2)")
    parser.add_argument("--window-s", type=float, default=20.0, help="CPU window (s)")
    parser.add_argument("--screenshot", type=Path, help="also save the console while driving")
    args = parser.parse_args()
    if CHROMIUM is None:
        print("benchmarks/console.py: no Chromium (apt-get install -y chromium)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        if args.screenshot is not None:
            screenshot(root / "screenshot", args.screenshot)
        lat = run_latency(root / "latency", args.trials)
        cpu: dict[str, list[dict[str, Any]]] = {"none": [], "web": []}
        for i in range(args.cpu_runs):
            for ui in ("none", "web"):
                cpu[ui].append(run_cpu(root / f"cpu-{ui}-{i}", ui, args.window_s))
    quality = load_config().operator.ui.jpeg_quality
    images = image_costs(lat.pop("frames"), quality)
    b, bare = lat["browser"], lat["bare"]
    floor = list(np.linspace(0.0, COMMAND_PERIOD_S * 1e3, 1001))
    print(f"key to cmd_vel on the wire ({args.trials} presses and releases, {CHROMIUM}):")
    print(_line("press -> cmd_vel (from the key sent)", b["press_ms"], bare["press_ms"]))
    print(_line("release -> zero (from the key sent)", b["release_ms"], bare["release_ms"]))
    print(_line("press -> cmd_vel (from the page's event)", b["press_event_ms"]))
    print(_line("release -> zero (from the page's event)", b["release_event_ms"]))
    print(_line("bare WebSocket client: drive -> cmd_vel", bare["press_ms"]))
    print(_line("bare WebSocket client: zero -> zero", bare["release_ms"]))
    print(_line("for scale: waiting for the 50 Hz clock", floor))
    print("operator process CPU while the raster path drives (% of one core, main process):")
    rows = []
    for ui in ("none", "web"):
        for i, r in enumerate(cpu[ui]):
            rows.append(r)
            print(f"  --ui {ui:<4} run {i + 1}: main {r['cpu_main_pct']:5.1f} %  renderer "
                  f"{r['cpu_children_pct']:5.1f} %  browser {r['cpu_browser_pct']:5.1f} %  "
                  f"longest command period "
                  f"{r['longest_period_ms']:5.1f} ms  pose->estimate p99 "
                  f"{r['pose_to_estimate_p99_ms']:5.2f} ms  states sent {r['states_sent']}")  # fmt: skip
    if args.cpu_runs:
        off = statistics.median(r["cpu_main_pct"] for r in cpu["none"])
        on = statistics.median(r["cpu_main_pct"] for r in cpu["web"])
        added = on - off
        print(f"  median: --ui none {off:.1f} %, --ui web with a page {on:.1f} % "
              f"({on / off:.2f}x): the console adds {added:.1f} % of a core")  # fmt: skip
    else:
        added = float("nan")
    print(f"images, a {int(images['raw_bytes'])}-byte camera frame ({int(images['frames'])} real "
          f"frames): raw costs no encoding; JPEG q{quality} {images['jpeg_bytes'] / 1e3:.1f} kB "
          f"({images['jpeg_bytes'] / images['raw_bytes']:.2f}x), {images['jpeg_encode_us']:.0f} "
          f"µs to encode")  # fmt: skip
    met = {
        "press p99 <= 30 ms": pct(b["press_ms"], 99) <= TARGET_MS,
        "release p99 <= 30 ms": pct(b["release_ms"], 99) <= TARGET_MS,
    }
    if args.cpu_runs:
        met["console CPU <= 10 % of a core"] = added <= TARGET_CPU_PCT
    print("targets: " + "; ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in met.items()))
    out = Path(__file__).parent / "results" / "console.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"latency": lat, "cpu": cpu, "images": images, "targets": met},
                              indent=1))  # fmt: skip
    return 0 if all(met.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
