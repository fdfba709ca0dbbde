"""Idle and failed connections against ``tp-router``: can a new session still join?

An attacker who reaches the router's port opens N TCP connections and sends
nothing (no Zenoh handshake, no TLS ClientHello). For each N (0 is the baseline
of the same run, on the same router) this measures how long a *new* client
session takes from ``zenoh.open`` to its first put/subscribe round trip through
the router (it subscribes to ``bench/pong`` and puts ``bench/ping`` until an
echo session, joined before the flood, answers):

* **held**: while the N sockets stay open (trials start 0.5 s after they are
  opened, one after the other);
* **after**: right after they are closed, all at once;
* **held 10.5 s**: N opened again and held, from ``--late`` seconds after they
  were opened (past the 10 s accept and TLS handshake timeouts, when the router
  drops them, and each drop costs Zenoh admission time);
* **failed**: right after N connections that each begin a TLS handshake (a
  real ClientHello) or send bytes that are no TLS, and close, all at once;
* **reflood**: while N idle sockets are opened again every ``--reflood-period``
  seconds for ``--reflood-for`` seconds, a new session begun every second (or
  when the one before gives up, after ``--reflood-deadline``): the sustained
  attack of issue 31 (30 s, 300 sockets: no session of 11 got in);

and then how long until a session joins again (the next N starts only then).
Last, **reconnect**: the router is killed (SIGKILL) and started again on the same
port after ``--outage`` seconds; the time from the restart until a session that
had joined before (the robot's, in client mode) gets its ping echoed again,
which needs it and the echo session to reconnect by themselves.

A trial retries ``zenoh.open`` until it succeeds and gives up after
``--deadline`` seconds (counted as the deadline). Trials of a phase run one
after the other, so a lockout shows in the first one (the max). The routers
measured (``--variants``), each a real ``tp-router`` on a free loopback port:

* ``tcp``: plain TCP with the shipped ``config/zenoh/router.json5`` and
  ``client.json5``;
* ``tls``: mutual TLS with the ACL, from ``tp-certs`` output in a temporary
  directory (the robot's identity joins, the channel's answers), its handshakes
  done by tp-router's TLS front (``tp_common/tlsfront.py``);
* ``tls-direct``: the same with ``--direct-tls``: Zenoh's own TLS listener, the
  baseline the front is measured against, in the same run.

``--limits zenoh`` runs the same with every transport limit of
:data:`TUNED_KEYS` reset to Zenoh's own default, for a before/after comparison in
one run.

Printed per router, N and phase: median, p99 and max time to the round trip,
failures (trials that reached the deadline) and the ratio of the median to the
N = 0 baseline. For each router, first, **relay**: what the router costs per
message (its CPU time, and the latency from a put to its subscriber through it)
at ``--relay-rate`` messages a second; the front's cost is its row against
``tls-direct``'s.

    python benchmarks/idle_sockets.py [--counts 0,50,300,1000] [--trials 5]
        [--variants tcp,tls-direct,tls] [--limits shipped|zenoh|both] [--deadline 30]
        [--reflood-for 120] [--reflood-period 30] [--relay-rate 1000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import socket
import ssl
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

# Run from anywhere without this folder shadowing a package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for _proc alone
from _proc import cpu_s, descendants, free_port

sys.path.pop(0)

import numpy as np
import zenoh

#: The Zenoh config keys this project tunes against idle-socket floods
#: (docs/deploy.md, "Transport limits"); ``--limits zenoh`` resets them.
TUNED_KEYS = (
    "transport/unicast/accept_timeout",
    "transport/unicast/accept_pending",
    "transport/unicast/open_timeout",
    "transport/unicast/max_sessions",
    "transport/unicast/max_links",
    "connect/timeout_ms",
    "connect/exit_on_failure",
    "connect/retry",
)
#: What the new session puts and what the echo answers on. Under the TLS router's
#: ACL the new session is the robot (``remote`` may put ``*/*/remote/out/**``) and
#: the echo the channel (which alone may put ``*/*/remote/in/**``).
PING, PONG = "bench/robot1/remote/out/ping", "bench/robot1/remote/in/pong"
#: How often a trial repeats its ping until the first pong (s).
PING_PERIOD_S = 0.05
#: During a reflood, a new session is begun this often (s), or when the one before ends.
REFLOOD_ATTEMPT_S = 1.0


@dataclass(frozen=True)
class Router:
    """A running ``tp-router`` and how a client joins it."""

    proc: subprocess.Popen[str]
    endpoint: str
    port: int
    client_config: Path
    echo_config: Path


def _shipped(name: str) -> Path:
    return Path(str(resources.files("tp_config") / "zenoh" / name))


def _with_zenoh_defaults(src: Path, dst: Path) -> Path:
    """A copy of the Zenoh config ``src`` with every :data:`TUNED_KEYS` at Zenoh's default."""
    conf = zenoh.Config.from_file(str(src))
    default = zenoh.Config()
    for key in TUNED_KEYS:
        conf.insert_json5(key, default.get_json(key))
    dst.write_text(str(conf))
    return dst


def _configs(variant: str, tmp: Path, limits: str) -> tuple[Path, Path, Path]:
    """(router, new client, echo) Zenoh configs of ``variant`` (``tcp``, else TLS)."""
    if variant == "tcp":
        router = _shipped("router.json5")
        client = echo = _shipped("client.json5")
    else:
        certs = tmp / "certs"
        if not certs.exists():
            out = subprocess.run(
                [sys.executable, "-m", "tp_common.certs", str(certs)],
                capture_output=True,
                text=True,
                timeout=60,
            )
            if out.returncode != 0:
                raise RuntimeError(f"tp-certs: {out.stderr}")
        router = certs / "router.json5"
        client, echo = certs / "remote.json5", certs / "channel.json5"
    if limits == "zenoh":
        router = _with_zenoh_defaults(router, tmp / f"{variant}-router-zenoh.json5")
        client = _with_zenoh_defaults(client, tmp / f"{variant}-client-zenoh.json5")
        echo = _with_zenoh_defaults(echo, tmp / f"{variant}-echo-zenoh.json5")
    return router, client, echo


def _start_router(
    variant: str, configs: tuple[Path, Path, Path], port: int | None = None
) -> Router:
    router_config, client_config, echo_config = configs
    port = port or free_port()
    ep = f"{'tcp' if variant == 'tcp' else 'tls'}/127.0.0.1:{port}"
    flags = ["--direct-tls"] if variant == "tls-direct" else []
    proc = subprocess.Popen(
        [sys.executable, "-m", "tp_common.router", "--zenoh-config", str(router_config),
         "--listen", ep, *flags],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"tp-router exited: {proc.communicate()[1]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return Router(proc, ep, port, client_config, echo_config)
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError("tp-router did not listen")


def _client(router: Router, config: Path | None = None) -> zenoh.Session:
    conf = zenoh.Config.from_file(str(config or router.client_config))
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([router.endpoint]))
    return zenoh.open(conf)


def _echo(router: Router) -> zenoh.Session:
    """A session joined before any flood that answers every ping with a pong."""
    s = _client(router, router.echo_config)
    s.declare_subscriber(PING, lambda sample: s.put(PONG, sample.payload.to_bytes()))
    return s


def _echoed(s: zenoh.Session, until: float) -> bool:
    """Whether ``s`` gets a ping of its own echoed before ``time.monotonic()`` reaches ``until``."""
    got = threading.Event()
    token = str(time.monotonic_ns()).encode()

    def on_pong(sample: zenoh.Sample) -> None:
        if sample.payload.to_bytes() == token:
            got.set()

    s.declare_subscriber(PONG, on_pong)
    # Repeated: the first pings may go out before the router knows the subscription.
    while not got.is_set() and time.monotonic() < until:
        s.put(PING, token)
        got.wait(PING_PERIOD_S)
    return got.is_set()


def time_to_round_trip(router: Router, deadline_s: float) -> float:
    """Seconds from the first ``zenoh.open`` to the first echoed ping; ``deadline_s`` if none."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < deadline_s:
        try:
            s = _client(router)
        except zenoh.ZError:
            time.sleep(0.05)
            continue
        try:
            if _echoed(s, t0 + deadline_s):
                return time.monotonic() - t0
        finally:
            s.close()
    return deadline_s


class Flood:
    """``n`` idle TCP connections to ``port``: connected, never a byte sent."""

    def __init__(self, port: int, n: int) -> None:
        self.sockets: list[socket.socket] = []
        self.refused = 0
        for _ in range(n):
            s = socket.socket()
            s.settimeout(2.0)
            try:
                s.connect(("127.0.0.1", port))
                self.sockets.append(s)
            except OSError:
                self.refused += 1
                s.close()

    def close(self) -> None:
        for s in self.sockets:
            s.close()
        self.sockets.clear()


def client_hello(ca: Path | None) -> bytes:
    """The first flight of a real TLS client (trusting ``ca``, with no certificate)."""
    ctx = ssl.create_default_context(cafile=str(ca) if ca else None)
    incoming, outgoing = ssl.MemoryBIO(), ssl.MemoryBIO()
    tls = ctx.wrap_bio(incoming, outgoing, server_hostname="localhost")
    with contextlib.suppress(ssl.SSLWantReadError):
        tls.do_handshake()
    return outgoing.read()


def failed_handshakes(port: int, n: int, hello: bytes) -> int:
    """Open ``n`` connections at once; half send ``hello`` (a TLS handshake begun and
    never finished), half bytes that are no TLS; then close them all at once.
    Returns how many could not connect."""
    flood = Flood(port, n)
    for i, s in enumerate(flood.sockets):
        with contextlib.suppress(OSError):
            s.sendall(hello if i % 2 else b"GET / HTTP/1.0\r\n\r\n")
    flood.close()
    return flood.refused


def reflood_trials(
    router: Router, n: int, period_s: float, for_s: float, deadline_s: float
) -> list[float]:
    """New sessions, one begun each second (or when the one before gave up) for
    ``for_s``, while ``n`` idle sockets are opened again (the old ones closed)
    every ``period_s``: each one's time to the round trip, ``deadline_s`` if none."""
    stop = threading.Event()

    def attack() -> None:
        flood = Flood(router.port, n)
        while not stop.wait(period_s):
            flood.close()
            flood = Flood(router.port, n)
        flood.close()

    attacker = threading.Thread(target=attack, daemon=True)
    attacker.start()
    times: list[float] = []
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < for_s:
            time.sleep(max(0.0, t0 + len(times) * REFLOOD_ATTEMPT_S - time.monotonic()))
            times.append(time_to_round_trip(router, deadline_s))
    finally:
        stop.set()
        attacker.join()
    return times


def relay_cost(router: Router, rate_hz: float, seconds: float) -> tuple[float, float, list[float]]:
    """The router's CPU time per message (s), its TLS front's process included,
    and the front's part of it, while a client puts ``rate_hz`` messages a second
    for ``seconds`` to another's subscriber through it, and each message's
    latency from put to delivery (s)."""
    sub_s, pub_s = _client(router, router.echo_config), _client(router)
    latencies: list[float] = []

    def on_ping(sample: zenoh.Sample) -> None:
        sent_ns = int.from_bytes(sample.payload.to_bytes()[:8], "little")
        latencies.append((time.perf_counter_ns() - sent_ns) * 1e-9)

    try:
        sub_s.declare_subscriber(PING, on_ping)
        pub = pub_s.declare_publisher(PING)
        time.sleep(1.0)  # the subscription known at the router
        helpers = descendants(router.proc.pid)  # the TLS front's process, if any
        c0, h0 = cpu_s(router.proc.pid), sum(cpu_s(p) for p in helpers)
        t0, sent = time.monotonic(), 0
        while (now := time.monotonic()) - t0 < seconds:
            pub.put(time.perf_counter_ns().to_bytes(8, "little") + bytes(192))
            sent += 1
            time.sleep(max(0.0, t0 + sent / rate_hz - now))
        time.sleep(0.5)
        front_s = sum(cpu_s(p) for p in helpers) - h0
        cpu_per_msg_s = (cpu_s(router.proc.pid) - c0 + front_s) / max(sent, 1)
    finally:
        pub_s.close()
        sub_s.close()
    # Past the first second.
    return cpu_per_msg_s, front_s / max(sent, 1), latencies[len(latencies) // 10 :]


def reconnect_s(
    variant: str, configs: tuple[Path, Path, Path], router: Router, outage_s: float,
    deadline_s: float,
) -> tuple[Router, float]:  # fmt: skip
    """Kill ``router``, start it again on its port after ``outage_s``; the new router
    and the seconds until a session joined before gets a ping echoed again."""
    s = _client(router)
    try:
        router.proc.kill()
        router.proc.wait()
        time.sleep(outage_s)
        router = _start_router(variant, configs, router.port)
        t0 = time.monotonic()
        ok = _echoed(s, t0 + deadline_s)
        return router, (time.monotonic() - t0 if ok else deadline_s)
    finally:
        s.close()


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _stats(times: list[float], baseline_median: float | None, deadline_s: float) -> str:
    a = np.array(times)
    med = float(np.median(a))
    ratio = f"{med / baseline_median:7.1f}x" if baseline_median else "      -"
    fails = int(np.sum(a >= deadline_s))
    return (
        f"median {med * 1e3:6.0f} ms  p99 {np.percentile(a, 99) * 1e3:6.0f} ms"
        f"  max {a.max() * 1e3:6.0f} ms  failed {fails}/{len(a)}  ratio {ratio}"
    )


@dataclass(frozen=True)
class Plan:
    """What to measure on each router (the command line's options)."""

    counts: list[int]
    trials: int
    deadline_s: float
    late_s: float
    outage_s: float
    reflood_for_s: float
    reflood_period_s: float
    reflood_deadline_s: float
    relay_rate_hz: float
    relay_s: float


def _print_phases(head: str, phases: dict[str, list[float]], base: float | None,
                  deadline_s: dict[str, float]) -> None:  # fmt: skip
    for i, (phase, times) in enumerate(phases.items()):
        stats = _stats(times, base, deadline_s.get(phase, deadline_s["*"]))
        print(f"  {head if i == 0 else '':22s} {phase:10s} {stats}", flush=True)


def run(variant: str, limits: str, plan: Plan, tmp: Path) -> dict[str, object]:
    """Measure one router (``variant`` tcp, tls or tls-direct, ``limits`` shipped or
    zenoh); print a table."""
    configs = _configs(variant, tmp, limits)
    hello = client_hello(tmp / "certs" / "ca.pem" if variant != "tcp" else None)
    router = _start_router(variant, configs)
    out: dict[str, object] = {}
    deadline = plan.deadline_s
    try:
        echo = _echo(router)
        base: float | None = None
        print(f"{variant} router, {limits} limits ({router.endpoint}):", flush=True)
        if plan.relay_rate_hz > 0:  # first: on a router no flood has touched yet
            cpu_per_msg_s, front_per_msg_s, lat = relay_cost(
                router, plan.relay_rate_hz, plan.relay_s
            )
            a = np.array(lat) * 1e3
            print(
                f"  {'relay':22s} {f'{plan.relay_rate_hz:g}/s':10s} router CPU "
                f"{cpu_per_msg_s * 1e6:.0f} us/message ({cpu_per_msg_s * plan.relay_rate_hz:.1%}"
                f" of a core; the TLS front's process {front_per_msg_s * 1e6:.0f} us of it);"
                f" latency median {np.median(a):.2f} ms  p99 {np.percentile(a, 99):.2f} ms"
                f"  ({len(a)} messages)",
                flush=True,
            )
            out["relay"] = {
                "cpu_per_message_s": cpu_per_msg_s,
                "front_cpu_per_message_s": front_per_msg_s,
                "latency_s": lat,
            }
        for n in plan.counts:
            flood = Flood(router.port, n)
            time.sleep(0.5)
            rss_mb = _rss_mb(router.proc.pid)
            phases = {"held": [time_to_round_trip(router, deadline) for _ in range(plan.trials)]}
            flood.close()
            phases["after"] = [time_to_round_trip(router, deadline) for _ in range(plan.trials)]
            # Each attack starts on a router that admits sessions again.
            recovered = {"after": time_to_round_trip(router, 10 * deadline)}
            if n and plan.late_s > 0:
                t0 = time.monotonic()
                late = Flood(router.port, n)
                time.sleep(max(0.0, t0 + plan.late_s - time.monotonic()))
                phases[f"held {plan.late_s:g} s"] = [
                    time_to_round_trip(router, deadline) for _ in range(plan.trials)
                ]
                late.close()
                recovered["late"] = time_to_round_trip(router, 10 * deadline)
            if n:
                failed_handshakes(router.port, n, hello)
                phases["failed"] = [
                    time_to_round_trip(router, deadline) for _ in range(plan.trials)
                ]
                recovered["failed"] = time_to_round_trip(router, 10 * deadline)
            if n and plan.reflood_for_s > 0:
                phases["reflood"] = reflood_trials(
                    router, n, plan.reflood_period_s, plan.reflood_for_s, plan.reflood_deadline_s
                )
                recovered["reflood"] = time_to_round_trip(router, 10 * deadline)
            if base is None:
                base = float(np.median(phases["held"] + phases["after"]))
            head = f"N={n:5d}" + (f" ({flood.refused} refused)" if flood.refused else "")
            _print_phases(head, phases, base, {"*": deadline, "reflood": plan.reflood_deadline_s})
            again = ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in recovered.items())
            print(f"  {'':22s} router RSS {rss_mb:.0f} MB while held; a session again: {again}",
                  flush=True)  # fmt: skip
            out[str(n)] = {
                **{f"{k}_s": v for k, v in phases.items()},
                "refused": flood.refused,
                "router_rss_mb": rss_mb,
                "recovered_s": recovered,
            }
        if time_to_round_trip(router, deadline) >= deadline:
            # Still locked out (Zenoh's TLS listener after a long reflood): the
            # reconnection is measured on a fresh router.
            router.proc.kill()
            router.proc.wait()
            router = _start_router(variant, configs)
        back = []
        for _ in range(plan.trials):
            router, took_s = reconnect_s(variant, configs, router, plan.outage_s, deadline)
            back.append(took_s)
        print(f"  {'reconnect':22s} {f'{plan.outage_s:g} s down':10s} "
              f"{_stats(back, None, deadline)}")  # fmt: skip
        out["reconnect_s"] = back
        echo.close()
    finally:
        router.proc.terminate()
        try:
            router.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            router.proc.kill()
            router.proc.wait()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", default="0,50,300,1000", help="idle sockets per step")
    parser.add_argument("--trials", type=int, default=5, help="sessions timed per phase")
    parser.add_argument("--variants", default="tcp,tls-direct,tls", help="routers to measure")
    parser.add_argument("--limits", choices=("shipped", "zenoh", "both"), default="shipped",
                        help="transport limits: the shipped configs', Zenoh's defaults, or both")  # fmt: skip
    parser.add_argument("--deadline", type=float, default=30.0, help="give up a trial after (s)")
    parser.add_argument(
        "--late",
        type=float,
        default=10.5,
        help="also time sessions this long after the flood began, still held"
        " (past the 10 s accept and TLS handshake timeouts); 0: not",
    )
    parser.add_argument("--reflood-for", type=float, default=120.0,
                        help="how long the sockets are opened again and again (s); 0: not")  # fmt: skip
    parser.add_argument("--reflood-period", type=float, default=30.0,
                        help="how often they are closed and opened again (s)")  # fmt: skip
    parser.add_argument("--reflood-deadline", type=float, default=10.0,
                        help="give up a trial during the reflood after (s)")  # fmt: skip
    parser.add_argument("--relay-rate", type=float, default=1000.0,
                        help="messages a second for the relay cost; 0: not measured")  # fmt: skip
    parser.add_argument("--relay-seconds", type=float, default=10.0, help="relay cost run (s)")
    parser.add_argument("--outage", type=float, default=1.0,
                        help="how long the router is down before it restarts (s)")  # fmt: skip
    args = parser.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    plan = Plan(counts, args.trials, args.deadline, args.late, args.outage, args.reflood_for,
                args.reflood_period, args.reflood_deadline, args.relay_rate, args.relay_seconds)  # fmt: skip
    # The flood's own sockets must not hit this process's descriptor limit.
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, 4 * max(counts) + 256)), hard))
    tmp = Path(tempfile.mkdtemp(prefix="tp-idle-"))
    limits = ("zenoh", "shipped") if args.limits == "both" else (args.limits,)
    report = {
        f"{v}/{lim}": run(v, lim, plan, tmp) for v in args.variants.split(",") for lim in limits
    }
    out = Path("benchmarks/results/idle_sockets.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"written: {out}")


if __name__ == "__main__":
    main()
