"""``tp-certs`` in-process (the same code as the console script, much faster): it
writes only into OUTDIR, all or nothing, and ``add`` issues from an unchanged CA."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
from cryptography import x509

from tp_common import certs
from tp_common.certs import IDENTITIES

#: The installed console script (next to this interpreter in the venv).


#: An identity that is not one of the run's own four.
STATION = "station2"


def _run(capsys: pytest.CaptureFixture[str], *args: str | Path) -> tuple[int, list[str]]:
    """``tp-certs`` in-process: its exit status and its stderr lines."""
    status = certs.main([str(a) for a in args])
    return status, capsys.readouterr().err.strip().splitlines()


def _snapshot(directory: Path) -> dict[str, bytes | str]:
    """Every entry of ``directory`` (hidden ones too): its bytes, or where a link points."""
    return {
        p.name: f"-> {os.readlink(p)}" if p.is_symlink() else p.read_bytes()
        for p in directory.iterdir()
    }


def test_add_does_not_write_through_a_symlink_even_with_force(
    ca_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    victim = tmp_path / "victim.pem"
    victim.write_bytes(b"not yours\n")
    dangling = tmp_path / "nothing-here.pem"
    (ca_dir / f"{STATION}-key.pem").symlink_to(victim)
    (ca_dir / f"{STATION}.json5").symlink_to(dangling)
    before = _snapshot(ca_dir)
    for extra in ((), ("--force",)):
        status, err = _run(capsys, "add", ca_dir, STATION, *extra)
        assert status == 2
        assert len(err) == 1 and "symbolic link" in err[0]
    assert victim.read_bytes() == b"not yours\n"
    assert not dangling.exists()
    assert _snapshot(ca_dir) == before


def test_an_outdir_that_is_a_symlink_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    real, link = tmp_path / "real", tmp_path / "link"
    real.mkdir()
    link.symlink_to(real)
    for args in ((link,), (link, "--force"), ("add", link, STATION)):
        status, err = _run(capsys, *args)
        assert status == 2
        assert err == [f"tp-certs: {link} is a symbolic link: give the real directory"]
    assert list(real.iterdir()) == []
    # A dangling link is not followed to make the directory it names.
    (tmp_path / "dangling").symlink_to(tmp_path / "made-elsewhere")
    status, err = _run(capsys, tmp_path / "dangling")
    assert status == 2 and len(err) == 1
    assert not (tmp_path / "made-elsewhere").exists()


def test_an_unsafe_outdir_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    status, err = _run(capsys, shared)
    assert status == 2
    assert err == [f"tp-certs: {shared} is world-writable: use a directory only you can change"]
    (tmp_path / "file").write_text("")
    status, err = _run(capsys, tmp_path / "file")
    assert status == 2
    assert err == [f"tp-certs: {tmp_path / 'file'} is not a directory"]
    owned = tmp_path / "theirs"
    owned.mkdir()
    # As if another user ran tp-certs into this user's directory.
    monkeypatch.setattr(os, "geteuid", lambda: owned.stat().st_uid + 1)
    status, err = _run(capsys, owned)
    assert status == 2 and len(err) == 1 and "is owned by uid" in err[0]
    assert list(owned.iterdir()) == list(shared.iterdir()) == []


def test_add_refuses_an_existing_identity_and_force_replaces_only_it(
    ca_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run(capsys, "add", ca_dir, STATION)[0] == 0
    before = _snapshot(ca_dir)
    status, err = _run(capsys, "add", ca_dir, "station3", STATION)
    assert status == 2
    assert err == [
        f"tp-certs: {ca_dir / (STATION + '.pem')} exists "
        "(use --force to replace that identity's files)"
    ]
    assert _snapshot(ca_dir) == before  # not even station3 was written
    assert _run(capsys, "add", ca_dir, STATION, "--force")[0] == 0
    after = _snapshot(ca_dir)
    mine = {f"{STATION}.pem", f"{STATION}-key.pem"}
    assert set(after) == set(before)
    assert all(after[k] != before[k] for k in mine)
    assert {k: v for k, v in after.items() if k not in mine} == {
        k: v for k, v in before.items() if k not in mine
    }
    ca = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
    x509.load_pem_x509_certificate(
        (ca_dir / f"{STATION}.pem").read_bytes()
    ).verify_directly_issued_by(ca)


@pytest.mark.parametrize(
    "name", ["../x", "a/b", ".hidden", "", "-h2", "ca", "CA", "operator-key", "é", "x" * 65]
)
def test_add_refuses_a_name_that_is_not_a_safe_file_name(
    ca_dir: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    before = _snapshot(ca_dir)
    status, err = _run(capsys, "add", ca_dir, "--", name)
    assert status == 2
    assert len(err) == 1 and err[0].startswith("tp-certs: identity ")
    assert _snapshot(ca_dir) == before
    # The full run checks --name the same way, before it writes anything.
    fresh = ca_dir.parent / "fresh"
    status, err = _run(capsys, fresh, f"--name={name}")
    assert status == 2 and len(err) == 1
    assert not fresh.exists()


def test_add_refuses_without_a_usable_ca(
    ca_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    status, err = _run(capsys, "add", empty, STATION)
    assert status == 2
    assert err == [f"tp-certs: {empty / 'ca.pem'} is missing (make a CA with: tp-certs OUTDIR)"]
    status, err = _run(capsys, "add", tmp_path / "nowhere", STATION)
    assert (status, err) == (2, [f"tp-certs: {tmp_path / 'nowhere'}: no such directory"])
    # Another CA's key next to this CA's certificate.
    other = tmp_path / "other"
    assert certs.main([str(other)]) == 0
    (ca_dir / "ca-key.pem").write_bytes((other / "ca-key.pem").read_bytes())
    status, err = _run(capsys, "add", ca_dir, STATION)
    assert status == 2
    assert err == [f"tp-certs: {ca_dir / 'ca-key.pem'} does not match {ca_dir / 'ca.pem'}"]
    # An identity's certificate is no CA, even with its own key.
    (ca_dir / "ca.pem").write_bytes((other / "operator.pem").read_bytes())
    (ca_dir / "ca-key.pem").write_bytes((other / "operator-key.pem").read_bytes())
    status, err = _run(capsys, "add", ca_dir, STATION)
    assert (status, err) == (2, [f"tp-certs: {ca_dir / 'ca.pem'} is not a CA certificate"])
    # The CA is read without following a link either.
    (ca_dir / "ca.pem").unlink()
    (ca_dir / "ca.pem").symlink_to(other / "ca.pem")
    status, err = _run(capsys, "add", ca_dir, STATION)
    assert status == 2
    assert err == [f"tp-certs: {ca_dir / 'ca.pem'} is a symbolic link: refusing to read it"]
    assert not (ca_dir / f"{STATION}.pem").exists()


class _Interrupt:
    """Stands in for an ``os`` function: Ctrl-C on call number ``calls + 1``, and only then."""

    def __init__(self, real: Callable[..., object], calls: int) -> None:
        self.real, self.calls, self.n = real, calls, 0

    def __call__(self, *args: object, **kwargs: object) -> object:
        self.n += 1
        if self.n == self.calls + 1:
            raise KeyboardInterrupt
        return self.real(*args, **kwargs)


@pytest.mark.parametrize(
    ("os_call", "calls", "force"),
    [
        ("fsync", 1, True),  # while the new files are being written
        ("replace", 1, True),  # after one file of the identity has replaced its old one
        ("link", 2, False),  # after two new files got their names
    ],
)
def test_an_interrupted_run_leaves_the_earlier_files_as_they_were(
    ca_dir: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    os_call: str,
    calls: int,
    force: bool,
) -> None:
    assert _run(capsys, "add", ca_dir, STATION)[0] == 0
    before = _snapshot(ca_dir)
    name = STATION if force else "station3"
    interrupt = _Interrupt(getattr(os, os_call), calls)
    monkeypatch.setattr(os, os_call, interrupt)
    with pytest.raises(KeyboardInterrupt):
        certs.add(ca_dir, [name], force=force)
    monkeypatch.undo()
    assert interrupt.n > calls  # it was interrupted where the case says
    # No half-written key, no temporary file, no mix of old and new: as before.
    assert _snapshot(ca_dir) == before


def test_the_full_run_with_force_still_replaces_every_file(
    ca_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = _snapshot(ca_dir)
    assert _run(capsys, ca_dir, "--force")[0] == 0
    after = _snapshot(ca_dir)
    assert set(after) == set(before)
    pems = [k for k in before if k.endswith(".pem")]
    assert all(after[k] != before[k] for k in pems)
    ca = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
    for name in IDENTITIES:
        x509.load_pem_x509_certificate(
            (ca_dir / f"{name}.pem").read_bytes()
        ).verify_directly_issued_by(ca)
