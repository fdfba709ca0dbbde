"""``tp-router``'s audit log of denied requests, from the real router.

``tp-router`` with mutual TLS and the ACL from ``tp-certs``: an identity the ACL
does not name tries to command the robot, subscribe and query the channel, and
the router's output names it, the key and the action; a flood of 1000 denied puts
is counted exactly in a handful of lines; the operator's allowed puts are not
audited. The parsing and the rate limit alone are ``tests/unit/test_router_audit.py``.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from test_router import client_session, stop_ok, tls_router_at

INTRUDER = "intruder"
CMD_VEL = "tp/robot1/operator/out/cmd_vel"


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A development CA, the run's identities and an intruder's, from ``tp-certs``."""
    outdir = tmp_path_factory.mktemp("certs")
    out = subprocess.run(
        [sys.executable, "-m", "tp_common.certs", str(outdir), "--name", INTRUDER],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return outdir


@pytest.fixture
def tls_router(certs: Path) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """``tp-router`` with mutual TLS and the ACL on a free loopback port."""
    with tls_router_at(certs / "router.json5") as running:
        yield running


#: An audit line: action, key, identity, zid, and how many more within the window.
_AUDIT = re.compile(
    r"tp-router WARNING denied (?P<action>\S+) on (?P<key>\S+) by (?P<who>\S+) "
    r"\(zid (?P<zid>[0-9a-f]+), [^)]*\)(?:: (?P<more>\d+) more within 1 s)?$"
)


def _audit_lines(stderr: str) -> list[re.Match[str]]:
    return [m for line in stderr.splitlines() if (m := _AUDIT.search(line))]


def test_router_logs_who_was_denied_what_on_which_key(
    certs: Path, tls_router: tuple[str, subprocess.Popen[str]]
) -> None:
    ep, router = tls_router
    intruder = client_session(ep, certs / f"{INTRUDER}.json5")
    operator = client_session(ep, certs / "operator.json5")
    try:
        intruder_zid = str(intruder.info.zid())
        block = zenoh.CongestionControl.BLOCK  # every put reaches the router
        intruder.put(CMD_VEL, b"go", congestion_control=block)
        intruder.declare_subscriber("tp/robot1/truth", lambda _s: None)
        assert not [r for r in intruder.get("tp/robot1/channel/config", timeout=1.0) if r.ok]
        # The operator may command: nothing of it is audited.
        for _ in range(100):
            operator.put(CMD_VEL, b"go", congestion_control=block)
        time.sleep(1.5)  # the next puts start a new window
        t0 = time.monotonic()
        for _ in range(1000):
            intruder.put(CMD_VEL, b"go", congestion_control=block)
        flood_s = time.monotonic() - t0
        time.sleep(1.0)
    finally:
        intruder.close()
        operator.close()
    _, err = stop_ok(router)
    audit = _audit_lines(err)
    assert {(m["who"], m["zid"]) for m in audit} == {(INTRUDER, intruder_zid)}, err
    assert {(m["action"], m["key"]) for m in audit} == {
        ("put", CMD_VEL),
        ("declare_subscriber", "tp/robot1/truth"),
        ("query", "tp/robot1/channel/config"),
    }, err
    puts = [m for m in audit if m["action"] == "put"]
    # Every denied put is counted, in a few lines: one per window of 1 s at most.
    assert sum(int(m["more"]) if m["more"] else 1 for m in puts) == 1001, err
    assert len(puts) <= 2 + 2 * (flood_s + 2), err
