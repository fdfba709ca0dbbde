"""``tp-certs`` as the installed console script: a symlink planted in OUTDIR is
refused, ``add`` issues from an unchanged CA, and an added identity connects to
a running router over mutual TLS."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID
from test_certs import STATION, _run, _snapshot
from test_router import client_session, stop_ok, tls_router_at

from tp_common import certs
from tp_common.session import SessionError

#: The installed console script (next to this interpreter in the venv).
TP_CERTS = Path(sys.executable).with_name("tp-certs")


def _tp_certs(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(TP_CERTS), *map(str, args)], capture_output=True, text=True, timeout=60
    )


def _cn(cert: x509.Certificate) -> str:
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


@pytest.mark.parametrize("planted", ["router-key.pem", "ca-key.pem"])
def test_a_dangling_symlink_in_outdir_is_refused_and_nothing_is_written(
    tmp_path: Path, planted: str
) -> None:
    outdir, outside = tmp_path / "certs", tmp_path / "outside"
    outdir.mkdir()
    outside.mkdir()
    (outdir / planted).symlink_to(outside / "stolen-key.pem")
    for extra in ((), ("--force",)):
        out = _tp_certs(outdir, *extra)
        assert out.returncode == 2
        assert out.stderr.splitlines() == [
            f"tp-certs: {outdir / planted} is a symbolic link: refusing to write through it"
        ]
        assert list(outside.iterdir()) == []
        assert [p.name for p in outdir.iterdir()] == [planted]
        assert (outdir / planted).is_symlink()


def test_add_issues_an_identity_from_the_unchanged_ca(ca_dir: Path) -> None:
    before = _snapshot(ca_dir)
    out = _tp_certs("add", ca_dir, STATION, "operator-robot7", "--host", "10.231.0.7")
    assert out.returncode == 0, out.stderr
    after = _snapshot(ca_dir)
    # Nothing that was there changed: not the CA, not the four identities.
    assert {k: after[k] for k in before} == before
    new = {f"{n}{s}" for n in (STATION, "operator-robot7") for s in (".pem", "-key.pem", ".json5")}
    assert set(after) - set(before) == new
    ca = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
    for name in (STATION, "operator-robot7"):
        cert = x509.load_pem_x509_certificate((ca_dir / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert _cn(cert) == name
        assert cert.not_valid_after_utc <= ca.not_valid_after_utc
        key = serialization.load_pem_private_key(
            (ca_dir / f"{name}-key.pem").read_bytes(), password=None
        )
        assert key.public_key() == cert.public_key()
        assert stat.S_IMODE((ca_dir / f"{name}-key.pem").stat().st_mode) == 0o600
        assert stat.S_IMODE((ca_dir / f"{name}.pem").stat().st_mode) == 0o644
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in san.get_values_for_type(x509.DNSName)
        ips = {str(a) for a in san.get_values_for_type(x509.IPAddress)}
        assert ips == {"127.0.0.1", "10.231.0.7"}
        conf = zenoh.Config.from_file(str(ca_dir / f"{name}.json5"))
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["connect_certificate"] == str(ca_dir / f"{name}.pem")
        assert tls["connect_private_key"] == str(ca_dir / f"{name}-key.pem")
        assert tls["root_ca_certificate"] == str(ca_dir / "ca.pem")


@pytest.fixture
def tls_router(ca_dir: Path) -> Iterator[str]:
    """``tp-router`` with mutual TLS from ``ca_dir``'s router identity; its endpoint."""
    with tls_router_at(ca_dir / "router.json5") as (ep, router):
        yield ep
        stop_ok(router)


def test_an_added_identity_connects_to_the_running_router(
    ca_dir: Path, tls_router: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Issued after the router started: the router needs no restart, only its CA.
    assert _run(capsys, "add", ca_dir, STATION)[0] == 0
    session = client_session(tls_router, ca_dir / f"{STATION}.json5")
    try:
        assert session.info.routers_zid()
    finally:
        session.close()
    # The same name from another CA is refused: the connection above was the CA's doing.
    rogue = tmp_path / "rogue"
    assert certs.main([str(rogue), f"--name={STATION}"]) == 0
    with pytest.raises(SessionError, match="cannot open the Zenoh session"):
        client_session(tls_router, rogue / f"{STATION}.json5").close()
