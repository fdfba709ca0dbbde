"""Mutual TLS and access control through ``tp-router``, on loopback (docs/security.md).

Certificates come from the real ``tp-certs``; the router runs with the Zenoh
config it writes from ``config/zenoh/router-tls.json5``, and every process with
its own identity's config, in client mode.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from conftest import start
from cryptography import x509
from cryptography.x509.oid import NameOID
from test_loop import PoseProbe
from test_router import (
    LEG_M,
    client_session,
    run_operator_leg,
    short_run_config,
    stop_ok,
    tls_router_at,
)

from tp_common.certs import IDENTITIES
from tp_common.wire import CmdVel, EStop, encode_cmd_vel, encode_estop

#: A CA-signed identity that the router's access control does not name.
INTRUDER = "intruder"
#: The channel's queryable: its delay and loss models, read and replaced at run time.
CHANNEL_CONFIG = "tp/robot1/channel/config"


def _tp_certs(outdir: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tp_common.certs", str(outdir), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A development CA and the run's identities, plus an intruder's, from ``tp-certs``."""
    outdir = tmp_path_factory.mktemp("certs")
    out = _tp_certs(outdir, "--name", INTRUDER)
    assert out.returncode == 0, out.stderr
    return outdir


@pytest.fixture
def tls_router(certs: Path) -> Iterator[str]:
    """``tp-router`` with mutual TLS and the ACL on a free loopback port; its endpoint."""
    with tls_router_at(certs / "router.json5") as (ep, router):
        yield ep
        stop_ok(router)


def _flags(certs: Path, identity: str, cfg: Path, ep: str) -> list[str]:
    return [
        "--config", str(cfg),
        "--zenoh-config", str(certs / f"{identity}.json5"),
        "--mode", "client",
        "--connect", ep,
    ]  # fmt: skip


def _open(ep: str, conf: zenoh.Config) -> zenoh.Session:
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    return zenoh.open(conf)


def test_tp_certs_writes_a_ca_and_one_identity_per_process(certs: Path) -> None:
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for name in (*IDENTITIES, INTRUDER):
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == name
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in san.get_values_for_type(x509.DNSName)
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        assert stat.S_IMODE(os.stat(certs / f"{name}-key.pem").st_mode) == 0o600
        conf = zenoh.Config.from_file(str(certs / f"{name}.json5"))
        tls = json.loads(conf.get_json("transport/link/tls"))
        own = "listen" if name == "router" else "connect"
        assert tls[f"{own}_certificate"] == str(certs / f"{name}.pem")
        assert tls["root_ca_certificate"] == str(certs / "ca.pem")
    assert stat.S_IMODE(os.stat(certs / "ca-key.pem").st_mode) == 0o600


def test_tp_certs_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    first = _tp_certs(tmp_path, "--host", "robot.example", "--host", "10.231.0.1")
    assert first.returncode == 0, first.stderr
    san = (
        x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
        .extensions.get_extension_for_class(x509.SubjectAlternativeName)
        .value
    )
    assert "robot.example" in san.get_values_for_type(x509.DNSName)
    assert "10.231.0.1" in [str(a) for a in san.get_values_for_type(x509.IPAddress)]
    before = (tmp_path / "ca.pem").read_bytes()
    again = _tp_certs(tmp_path)
    assert again.returncode == 2
    assert again.stderr.strip().splitlines() == [
        f"tp-certs: {tmp_path / 'ca.pem'} exists (use --force to overwrite every file)"
    ]
    assert (tmp_path / "ca.pem").read_bytes() == before
    forced = _tp_certs(tmp_path, "--force")
    assert forced.returncode == 0, forced.stderr
    assert (tmp_path / "ca.pem").read_bytes() != before


def test_session_without_a_valid_certificate_cannot_connect(
    certs: Path, tls_router: str, tmp_path: Path
) -> None:
    port = tls_router.rsplit(":", 1)[1]
    # The server side checked, but no client certificate.
    no_cert = zenoh.Config()
    ca = json.dumps(str(certs / "ca.pem"))
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", ca)
    with pytest.raises(zenoh.ZError):
        _open(tls_router, no_cert).close()
    # Plain TCP to the TLS port.
    with pytest.raises(zenoh.ZError):
        _open(f"tcp/127.0.0.1:{port}", zenoh.Config()).close()
    # A well-formed identity named "operator", signed by another CA.
    rogue = tmp_path / "rogue"
    assert _tp_certs(rogue).returncode == 0
    rogue_conf = zenoh.Config.from_file(str(rogue / "operator.json5"))
    with pytest.raises(zenoh.ZError):
        _open(tls_router, rogue_conf).close()
    # The real operator's identity does connect: the refusals above are the router's.
    session = _open(tls_router, zenoh.Config.from_file(str(certs / "operator.json5")))
    try:
        assert session.info.routers_zid()
    finally:
        session.close()


class TruthCount:
    """Counts truth samples a session receives."""

    def __init__(self, session: zenoh.Session) -> None:
        self.n = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("tp/robot1/truth", self._on)

    def _on(self, _sample: zenoh.Sample) -> None:
        with self._lock:
            self.n += 1


def _drive(session: zenoh.Session, key: str, sender: str, seconds: float, linear: float) -> None:
    """Put velocity commands on ``key`` at 500 Hz for ``seconds``, as the operator would."""
    pub = session.declare_publisher(key)
    for seq in range(int(seconds * 500)):
        pub.put(encode_cmd_vel(CmdVel(seq, time.time_ns(), linear, 0.0, sender)))
        time.sleep(0.002)
    pub.undeclare()


def test_another_identity_cannot_move_the_robot(
    certs: Path, tls_router: str, tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = short_run_config(tmp_path, tls_router)
    procs.append(start("channel", *_flags(certs, "channel", cfg, tls_router)))
    procs.append(start("remote_site", *_flags(certs, "remote", cfg, tls_router)))
    operator = client_session(tls_router, certs / "operator.json5")
    intruder = client_session(tls_router, certs / f"{INTRUDER}.json5")
    # The remote's own certificate, as if stolen from the robot: it may publish
    # telemetry, not commands.
    stolen = client_session(tls_router, certs / "remote.json5")
    try:
        probe = PoseProbe(operator)
        intruder_truth = TruthCount(intruder)
        probe.wait_for(200, timeout_s=30)
        x0 = probe.truth[-1].x
        foreign = ((INTRUDER, intruder), ("stolen-remote", stolen))
        for who, session in foreign:
            for key in ("tp/robot1/remote/in/cmd_vel", "tp/robot1/operator/out/cmd_vel"):
                _drive(session, key, who, seconds=0.5, linear=0.3)
        time.sleep(0.3)
        assert abs(probe.truth[-1].x - x0) < 0.002, "the robot obeyed a foreign identity"
        # ...nor read the run: the intruder's subscription got no ground truth.
        assert intruder_truth.n == 0 and len(probe.truth) > 200
        # ...nor stop it: their emergency stops do not latch.
        for _, session in foreign:
            for key in ("tp/robot1/remote/in/estop", "tp/robot1/operator/out/estop"):
                session.put(key, encode_estop(EStop(0, time.time_ns(), True)))
        # ...nor turn the emulated link off: the channel never sees their request.
        cut = json.dumps({"uplink": {"loss": {"model": "bernoulli", "prob": 1.0}}})
        for _, session in foreign:
            answers = session.get(CHANNEL_CONFIG, payload=cut, timeout=2.0)
            assert not [r for r in answers if r.ok]
        time.sleep(0.3)
        models = [r.ok for r in operator.get(CHANNEL_CONFIG, timeout=5.0) if r.ok]
        assert models, "the operator may read the channel's models"
        uplink = json.loads(models[0].payload.to_string())["uplink"]
        assert uplink["loss"]["model"] == "none"
        # The operator's identity does move it, through the channel: this test can fail.
        _drive(operator, "tp/robot1/operator/out/cmd_vel", "operator", seconds=1.0, linear=0.2)
        time.sleep(0.4)
        assert probe.truth[-1].x - x0 > 0.1
    finally:
        for s in (operator, intruder, stolen):
            s.close()


def test_loop_runs_over_mutual_tls(
    certs: Path, tls_router: str, tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = short_run_config(tmp_path, tls_router)
    channel = start("channel", *_flags(certs, "channel", cfg, tls_router))
    procs.append(channel)
    remote = start("remote_site", *_flags(certs, "remote", cfg, tls_router))
    procs.append(remote)
    session = client_session(tls_router, certs / "operator.json5")
    try:
        probe = PoseProbe(session)
        probe.wait_for(200, timeout_s=30)
        x0 = probe.truth[-1].x
        operator = start("operator_site", *_flags(certs, "operator", cfg, tls_router))
        procs.append(operator)
        run_operator_leg(operator, tmp_path)
        assert 0.5 * LEG_M < probe.truth[-1].x - x0 < 1.5 * LEG_M
    finally:
        session.close()
    assert "forwarded" in stop_ok(channel)[0]
    assert "steps" in stop_ok(remote)[0]
