"""``tp-launch``: the three processes of a run on this host, as real separate processes.

Starts the channel, the remote site and the operator with the same flags;
forwards SIGINT/SIGTERM to all of them; when the operator finishes its run (or
any process ends), asks the others to stop with SIGINT; reports every exit code.
Each process keeps to one CPU unless ``--no-pin`` (:mod:`tp_common.cpu`).
A launcher that is killed outright takes its processes with it: each gets
SIGTERM the moment it ends, and ends itself with SIGKILL if it still runs
:data:`STOP_TIMEOUT_S` later (:mod:`tp_common.children`).
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import IO

from tp_common import children, cpu
from tp_common.cli import EXIT_USAGE, add_common_args, common_argv, load_run_config
from tp_common.config import ConfigError, check_operator_start

#: Processes in start order: (name, module).
PROCESSES = (("channel", "channel"), ("remote", "remote_site"), ("operator", "operator_site"))
#: How long a process may take to stop after SIGINT before it is killed (s).
STOP_TIMEOUT_S = children.STOP_GRACE_S
#: How long the channel may take to come up before the run is given up (s),
#: beyond the time it may wait for its router (``[zenoh] connect_timeout_s``).
CHANNEL_START_TIMEOUT_S = 60.0
#: What the channel logs once its session is open and it forwards.
CHANNEL_READY = b" forwarding "


def _relay(stream: IO[bytes], ready: threading.Event) -> None:
    """Copy the channel's stderr to ours, line by line; set ``ready`` at the line
    that says it forwards."""
    for line in iter(stream.readline, b""):
        if not ready.is_set() and b"tp-channel" in line and CHANNEL_READY in line:
            ready.set()
        sys.stderr.buffer.write(line)
        sys.stderr.buffer.flush()


def _stop(
    procs: dict[str, subprocess.Popen[bytes]], signalled: set[str], sig: int = signal.SIGINT
) -> None:
    """Signal every running process once (a second SIGINT would cut its clean exit short)."""
    for name, p in procs.items():
        if p.poll() is None and name not in signalled:
            signalled.add(name)
            p.send_signal(sig)


def _channel_up(channel: subprocess.Popen[bytes], signalled: set[str], timeout_s: float) -> bool:
    """Wait until the channel forwards; False if it ended first, the launcher
    was asked to stop, or it took longer than ``timeout_s`` (then it is stopped)."""
    ready = threading.Event()
    assert channel.stderr is not None
    threading.Thread(target=_relay, args=(channel.stderr, ready), daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not ready.wait(0.05):
        if channel.poll() is not None or signalled:
            return False
        if time.monotonic() > deadline:
            channel.send_signal(signal.SIGINT)
            return False
    return True


def launch(
    argv_common: list[str], viewer: str, pin: bool = True, connect_timeout_s: float = 0.0
) -> int:
    """Run the three processes to completion; return the launcher's exit status.

    ``pin``: keep each process on a CPU (:func:`tp_common.cpu.plan`).
    ``connect_timeout_s``: how long the channel may wait for its router (s),
    on top of :data:`CHANNEL_START_TIMEOUT_S`.
    """
    procs: dict[str, subprocess.Popen[bytes]] = {}
    cpus = cpu.plan([n for n, _ in PROCESSES], cpu.allowed()) if pin else {}
    signalled: set[str] = set()

    def forward(signum: int, _frame: object) -> None:
        _stop(procs, signalled, signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, forward)
    for name, module in PROCESSES:
        extra = ["--viewer", viewer] if name == "operator" else []
        if name in cpus:
            extra += ["--cpu", str(cpus[name])]
        first = name == "channel"
        # Each child in its own session: a Ctrl-C reaches them once, from here.
        # Started from this, the main thread: the children die with the launcher.
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", module, *argv_common, *extra],
            start_new_session=True,
            stderr=subprocess.PIPE if first else None,
            preexec_fn=children.die_with_parent(),
        )
        channel_timeout_s = CHANNEL_START_TIMEOUT_S + connect_timeout_s
        if first and not _channel_up(procs[name], signalled, channel_timeout_s):
            # Without their own channel the robot and the operator would join
            # whatever else listens there (another run's channel: its robot).
            code = procs[name].wait()
            print(
                f"tp-launch: the channel did not come up (exit code {code}); "
                "the robot and the operator were not started",
                file=sys.stderr,
                flush=True,
            )
            return code if code and code > 0 else 1
    # The run ends when the operator has finished, or when anything ends early.
    while all(p.poll() is None for p in procs.values()):
        time.sleep(0.05)
    _stop(procs, signalled)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for p in procs.values():
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    codes = {name: p.returncode for name, p in procs.items()}
    print(
        "tp-launch: exit codes: " + ", ".join(f"{n} {c}" for n, c in codes.items()),
        flush=True,
    )
    if codes["operator"] != 0:
        return codes["operator"] if codes["operator"] > 0 else 1
    bad = [c for c in codes.values() if c != 0]
    return (bad[0] if bad[0] > 0 else 1) if bad else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-launch``."""
    parser = argparse.ArgumentParser(
        prog="tp-launch", description="Run channel, remote and operator on this host."
    )
    add_common_args(parser)
    parser.add_argument("--viewer", default="none", help="passed to tp-operator")
    parser.add_argument(
        "--no-pin",
        action="store_true",
        help="let the three processes run on any CPU (by default each keeps to one: "
        "the operator on one, the channel and the robot on another)",
    )
    args = parser.parse_args(argv)
    try:
        cfg = load_run_config(args)  # refuse a bad config before starting anything
        check_operator_start(cfg)
    except ConfigError as exc:
        print(f"tp-launch: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return launch(
        common_argv(args),
        args.viewer,
        pin=not args.no_pin,
        connect_timeout_s=cfg.zenoh.connect_timeout_s,
    )


if __name__ == "__main__":
    sys.exit(main())
