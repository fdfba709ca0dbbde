"""``tp-certs``: a development certificate authority and one identity per process.

``tp-certs OUTDIR [--host NAME]... [--name IDENTITY]... [--days N] [--force]``
writes into ``OUTDIR`` (created if missing):

- ``ca.pem``, ``ca-key.pem``: a self-signed CA (the only trust anchor of a run);
- ``<name>.pem``, ``<name>-key.pem`` for ``router``, ``remote``, ``channel`` and
  ``operator`` (and any ``--name``): a certificate signed by that CA whose common
  name is the identity the router's access control knows it by
  (``cert_common_names``), valid for TLS server and client use, with subject
  alternative names ``localhost``, ``127.0.0.1`` and every ``--host``;
- ``<name>.json5``: a ready Zenoh config for that identity, made from the shipped
  example ``config/zenoh/router-tls.json5`` (the router) or
  ``config/zenoh/client-tls.json5`` (everyone else) with this directory's
  absolute certificate paths filled in, so that e.g.
  ``tp-operator --zenoh-config OUTDIR/operator.json5 --connect tls/HOST:7447``
  joins the run with the operator's identity.

``tp-certs add OUTDIR NAME [NAME...] [--host NAME]... [--days N] [--force]``
issues the three files of each ``NAME`` from the CA already in ``OUTDIR``,
exactly as the full run does, and touches nothing else: not the CA, not any
other identity. ``--force`` replaces only the named identities' files. It
refuses a missing CA, a CA key that does not match ``ca.pem``, and an expired
CA; a certificate never outlives its CA.

An identity name becomes a common name and three file names, so it is 1 to 64
letters, digits, ``-``, ``_`` or ``.``, starting with a letter or digit; ``ca``
and names ending in ``-key`` (which would collide with a key file) are refused.

How files are written, because ``OUTDIR`` holds private keys:

- ``OUTDIR`` must be a real directory (not a symbolic link) owned by the user
  running ``tp-certs`` and not world-writable; every file is created relative
  to that opened directory, so swapping a path component afterwards changes
  nothing.
- No symbolic link is ever followed: a file is first written in full under a
  temporary name created exclusively (``O_CREAT | O_EXCL | O_NOFOLLOW``) in
  ``OUTDIR``, then hard-linked to its name, which fails if anything, even a
  dangling link, has that name. With ``--force`` it is renamed over the old
  entry instead, which replaces the entry and never writes through it; a
  symbolic link in the way is refused even then.
- All keys and certificates are made before the first file is written, each
  file is complete (written and synced) before it gets its name, and the files
  of a run appear together or not at all: a run that fails or is interrupted
  (Ctrl-C) puts back every entry it had replaced, so it leaves no half-written
  key and no mix of old and new files. Only a hard kill (power loss, SIGKILL)
  during the final renames can leave such a mix, each file still complete,
  and hidden ``.tp-certs-*.tmp`` files, which may be deleted.

Keys are ECDSA P-256 in PKCS#8 PEM, mode 0600 (certificates and configs 0644).
This is a development CA: no revocation, no intermediate, an unencrypted CA
key. Keep that key off the machines of a run: make the CA on an offline
machine, copy to each host only ``ca.pem`` and that host's identity
(``<name>.pem``, ``<name>-key.pem``, ``<name>.json5``), and run
``tp-certs add`` where the CA key lives (``docs/deploy.md``,
``docs/security.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import errno
import ipaddress
import json
import os
import re
import secrets
import stat
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.types import CertificatePublicKeyTypes
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

#: The identities of a run, as common names; the router's ACL names the last three.
IDENTITIES = ("router", "remote", "channel", "operator")
#: The identity whose Zenoh config is made from the router example; all others are clients.
ROUTER_IDENTITY = "router"
#: Names every certificate is valid for, besides ``--host``.
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
#: Validity of the CA and of every certificate (days).
DEFAULT_VALIDITY_DAYS = 825
#: Common name of the development CA.
CA_NAME = "telepresence-delay development CA"
#: File names of the CA's certificate and private key in ``OUTDIR``.
CA_CERT_FILE = "ca.pem"
CA_KEY_FILE = "ca-key.pem"
#: The shipped example Zenoh configs (in package ``tp_config``) the per-identity ones start from.
ROUTER_TEMPLATE = "router-tls.json5"
CLIENT_TEMPLATE = "client-tls.json5"
#: Zenoh config keys of the certificate files: (CA, own certificate, own key).
ROUTER_TLS_KEYS = ("root_ca_certificate", "listen_certificate", "listen_private_key")
CLIENT_TLS_KEYS = ("root_ca_certificate", "connect_certificate", "connect_private_key")
#: A usable identity name: a common name of at most 64 characters (X.509's upper
#: bound) that is also a plain file name, and not an option on a command line.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
#: Permission bits of private keys, and of certificates and Zenoh configs.
KEY_MODE = 0o600
PUBLIC_MODE = 0o644

_HINT_FULL = "use --force to overwrite every file"
_HINT_ADD = "use --force to replace that identity's files"


class CertsError(RuntimeError):
    """The certificates could not be written; ``str()`` is one clear line."""


@dataclass(frozen=True)
class Identity:
    """The files of one identity in the output directory."""

    name: str
    cert: Path
    key: Path
    zenoh_config: Path


@dataclass(frozen=True)
class _File:
    """One file to write: its name in ``OUTDIR``, its contents and permission bits."""

    name: str
    data: bytes
    mode: int


def identity_files(outdir: Path, name: str) -> Identity:
    """Where the certificate, key and Zenoh config of identity ``name`` go in ``outdir``."""
    return Identity(
        name=name,
        cert=outdir / f"{name}.pem",
        key=outdir / f"{name}-key.pem",
        zenoh_config=outdir / f"{name}.json5",
    )


def check_name(name: str) -> None:
    """Check that ``name`` can be an identity: a common name and three file names.

    Raises
    ------
    CertsError
        It does not match `NAME_PATTERN`, or its files would collide with the
        CA's or with another identity's key.
    """
    if not NAME_PATTERN.fullmatch(name):
        raise CertsError(
            f"identity {name!r}: use 1 to 64 letters, digits, '-', '_' or '.', "
            "starting with a letter or digit"
        )
    # Compared without case: on a case-insensitive file system CA.pem is ca.pem.
    if name.lower() == "ca":
        raise CertsError("identity 'ca' is the certificate authority's file name")
    if name.lower().endswith("-key"):
        raise CertsError(f"identity {name!r}: names ending in '-key' are key files")


def _check_request(names: Sequence[str], days: int) -> list[str]:
    """The distinct ``names``, in order, once they and ``days`` are known to be usable."""
    for name in names:
        check_name(name)
    if days <= 0:
        raise CertsError(f"--days {days}: must be positive")
    try:
        datetime.datetime.now(datetime.UTC) + datetime.timedelta(days=days)
    except OverflowError:
        raise CertsError(f"--days {days}: beyond the year 9999") from None
    return list(dict.fromkeys(names))


def example_config_path(name: str) -> Path:
    """Path of a shipped example Zenoh config (``config/zenoh/<name>``)."""
    return Path(str(resources.files("tp_config").joinpath("zenoh", name)))


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    seen: set[str] = set()
    for host in hosts:
        if host in seen:
            continue
        seen.add(host)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def make_ca(
    days: int, common_name: str = CA_NAME
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A self-signed CA certificate named ``common_name``, valid ``days``, and its key."""
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(_name(common_name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def issue(
    common_name: str,
    hosts: Sequence[str],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    days: int,
    not_after: datetime.datetime | None = None,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A certificate for ``common_name`` (server and client use, valid for ``hosts``)
    signed by ``ca_cert``, and its key; valid ``days``, or until ``not_after`` if
    that is sooner, and never beyond the CA."""
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    # A chain is invalid once its CA has expired, so a longer validity would
    # only promise what it cannot keep (this matters for ``add`` to an older CA).
    not_after = min(
        now + datetime.timedelta(days=days),
        ca_cert.not_valid_after_utc,
        *(() if not_after is None else (not_after,)),
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        # Every identity both connects (client) and may listen (a router, or a
        # peer that others reach directly).
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(_san(hosts), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return cert, key


def cert_pem(cert: x509.Certificate) -> bytes:
    """``cert`` as PEM."""
    return cert.public_bytes(serialization.Encoding.PEM)


def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    """``key`` as unencrypted PKCS#8 PEM."""
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _spki(key: CertificatePublicKeyTypes) -> bytes:
    return key.public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )


def _open_outdir(outdir: Path, create: bool) -> int:
    """Open ``outdir`` for writing into; a directory file descriptor the caller closes.

    Parameters
    ----------
    outdir
        The output directory.
    create
        Make it (mode 0755, and its parents) if it is missing.

    Raises
    ------
    CertsError
        It is missing (without ``create``), a symbolic link, not a directory, not
        owned by this process's user, or world-writable: anyone else who may
        change its entries could swap a certificate or key for their own.
    """
    if create and not os.path.lexists(outdir):
        try:
            outdir.mkdir(mode=0o755, parents=True, exist_ok=True)
        except OSError as exc:
            raise CertsError(f"cannot create {outdir}: {exc.strerror or exc}") from None
    try:
        # O_NOFOLLOW: the checks below are of this directory, and every file is
        # then made relative to this very descriptor.
        fd = os.open(outdir, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except FileNotFoundError:
        raise CertsError(f"{outdir}: no such directory") from None
    except OSError as exc:
        if os.path.islink(outdir):
            raise CertsError(f"{outdir} is a symbolic link: give the real directory") from None
        if exc.errno == errno.ENOTDIR:
            raise CertsError(f"{outdir} is not a directory") from None
        raise CertsError(f"cannot open {outdir}: {exc.strerror or exc}") from None
    st = os.fstat(fd)
    problem = None
    if st.st_uid != os.geteuid():
        problem = f"{outdir} is owned by uid {st.st_uid}, not by this user (uid {os.geteuid()})"
    elif st.st_mode & stat.S_IWOTH:
        problem = f"{outdir} is world-writable: use a directory only you can change"
    if problem is not None:
        os.close(fd)
        raise CertsError(problem)
    return fd


def _check_entries(
    dir_fd: int, outdir: Path, names: Sequence[str], replace: bool, hint: str
) -> None:
    """Check that each of ``names`` in the directory may be written.

    A missing entry may; an existing regular file only when ``replace``; a
    symbolic link (dangling or not) or anything else never.

    Raises
    ------
    CertsError
        An entry may not be written; ``hint`` is appended to the message for an
        existing file.
    """
    for name in names:
        try:
            st = os.stat(name, dir_fd=dir_fd, follow_symlinks=False)
        except FileNotFoundError:
            continue
        if stat.S_ISLNK(st.st_mode):
            raise CertsError(f"{outdir / name} is a symbolic link: refusing to write through it")
        if not stat.S_ISREG(st.st_mode):
            raise CertsError(f"{outdir / name} exists and is not a regular file")
        if not replace:
            raise CertsError(f"{outdir / name} exists ({hint})")


def _read(dir_fd: int, outdir: Path, name: str) -> bytes:
    """The contents of regular file ``name`` in the directory, not through a symbolic link."""
    try:
        # O_NONBLOCK: a FIFO in its place must not hang the run (a regular file ignores it).
        fd = os.open(
            name, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, dir_fd=dir_fd
        )
    except FileNotFoundError:
        raise CertsError(f"{outdir / name} is missing (make a CA with: tp-certs OUTDIR)") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise CertsError(f"{outdir / name} is a symbolic link: refusing to read it") from None
        raise CertsError(f"cannot read {outdir / name}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise CertsError(f"{outdir / name} is not a regular file")
        return f.read()


def _temp_name() -> str:
    """A fresh hidden name in ``OUTDIR``; no identity name starts with ``.``."""
    return f".tp-certs-{secrets.token_hex(8)}.tmp"


def _stage(dir_fd: int, f: _File) -> str:
    """Write ``f`` in full and synced under a new, exclusively created name; that name."""
    tmp = _temp_name()
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    fd = os.open(tmp, flags, f.mode, dir_fd=dir_fd)
    try:
        os.fchmod(fd, f.mode)  # os.open's mode is masked by the umask
        view = memoryview(f.data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp, dir_fd=dir_fd)
        raise
    finally:
        os.close(fd)
    return tmp


def _write_files(dir_fd: int, outdir: Path, files: Sequence[_File], replace: bool) -> None:
    """Write ``files`` into the directory: all of them, or none.

    Every file is first staged (`_stage`), then put in place: hard-linked to its
    name, which fails if any entry, even a dangling symbolic link, has it; or,
    with ``replace``, renamed over the old entry, which replaces the entry
    itself, never what it points to. Until every file is in place the old
    entries are kept under hidden names, so a failure or an interruption
    (Ctrl-C) puts back what was there; only a hard kill in the last steps can
    leave new and old files side by side, each of them complete.

    Raises
    ------
    CertsError
        A file could not be written, or appeared under a name meanwhile.
    """
    hidden: list[str] = []  # our temporary names: none is left behind
    placed: list[tuple[str, str | None]] = []  # (name, hidden copy of the old entry or None)
    done = False
    try:
        staged = []
        for f in files:
            staged.append((f.name, _stage(dir_fd, f)))
            hidden.append(staged[-1][1])
        for name, tmp in staged:
            old: str | None = None
            if replace:
                old = _temp_name()
                try:
                    os.link(name, old, src_dir_fd=dir_fd, dst_dir_fd=dir_fd, follow_symlinks=False)
                    hidden.append(old)
                except FileNotFoundError:
                    old = None
                os.replace(tmp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
            else:
                try:
                    os.link(tmp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
                except FileExistsError:
                    raise CertsError(f"{outdir / name} appeared while writing") from None
            placed.append((name, old))
        os.fsync(dir_fd)  # the new names survive a crash too
        done = True
    except OSError as exc:
        raise CertsError(f"cannot write into {outdir}: {exc.strerror or exc}") from None
    finally:
        if not done:
            for name, old in reversed(placed):
                with contextlib.suppress(OSError):
                    if old is None:
                        os.unlink(name, dir_fd=dir_fd)
                    else:
                        os.replace(old, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
        for tmp in hidden:
            with contextlib.suppress(OSError):
                os.unlink(tmp, dir_fd=dir_fd)


def _load_ca(dir_fd: int, outdir: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """The CA certificate and key in the directory, once they are known to belong together.

    Raises
    ------
    CertsError
        Either is missing, unreadable or a symbolic link; the key is encrypted,
        not ECDSA, or not the certificate's; the certificate is not a CA's or
        has expired.
    """
    cert_path, key_path = outdir / CA_CERT_FILE, outdir / CA_KEY_FILE
    cert_bytes = _read(dir_fd, outdir, CA_CERT_FILE)
    key_bytes = _read(dir_fd, outdir, CA_KEY_FILE)
    try:
        cert = x509.load_pem_x509_certificate(cert_bytes)
    except ValueError:
        raise CertsError(f"{cert_path} is not a PEM certificate") from None
    try:
        key = serialization.load_pem_private_key(key_bytes, password=None)
    except TypeError:
        raise CertsError(f"{key_path} is encrypted: tp-certs reads unencrypted keys") from None
    except (ValueError, UnsupportedAlgorithm):
        raise CertsError(f"{key_path} is not a PEM private key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertsError(f"{key_path} is not an ECDSA key")
    if _spki(key.public_key()) != _spki(cert.public_key()):
        raise CertsError(f"{key_path} does not match {cert_path}")
    try:
        is_ca = cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        is_ca = False
    if not is_ca:
        raise CertsError(f"{cert_path} is not a CA certificate")
    expiry = cert.not_valid_after_utc
    if expiry <= datetime.datetime.now(datetime.UTC):
        raise CertsError(f"{cert_path} expired on {expiry:%Y-%m-%d}")
    return cert, key


def _settings(value: Any) -> Any:
    """A Zenoh config as JSON with the unset (null) entries left out."""
    if isinstance(value, dict):
        return {k: _settings(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_settings(v) for v in value]
    return value


def _changed(default: Any, conf: Any) -> Any:
    """The parts of ``conf`` that differ from ``default`` (both JSON values), or None."""
    if isinstance(default, dict) and isinstance(conf, dict):
        out = {}
        for k, v in conf.items():
            d = _changed(default.get(k), v)
            if d is not None:
                out[k] = d
        return out or None
    return None if conf == default else conf


def identity_zenoh_config(template: Path, tls_keys: Sequence[str], files: Sequence[Path]) -> str:
    """The json5 text of ``template`` with its TLS file paths set to ``files``.

    Only the settings that differ from Zenoh's defaults are written, so the file
    stays as short as the example it comes from. ``files`` are made absolute but
    not resolved: a symbolic link among them is not followed.

    Raises
    ------
    CertsError
        The template is not a valid Zenoh config.
    """
    import zenoh  # here: tp-router's TLS front issues certificates without it

    try:
        conf = zenoh.Config.from_file(str(template))
    except zenoh.ZError as exc:
        raise CertsError(f"{template}: {str(exc).strip().splitlines()[0]}") from None
    for key, path in zip(tls_keys, files, strict=True):
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(path.absolute())))
    default = json.loads(str(zenoh.Config()))
    settings = _changed(_settings(default), _settings(json.loads(str(conf)))) or {}
    settings.pop("id", None)  # every Config draws a random Zenoh id: never pin one
    header = (
        f"// Zenoh config generated by tp-certs from {template.name}: "
        "edit that example, not this file.\n"
    )
    return header + json.dumps(settings, indent=2) + "\n"


def _identity_names(names: Sequence[str]) -> list[str]:
    """The file names of the identities ``names``: certificate, key, config of each."""
    out: list[str] = []
    for name in names:
        ident = identity_files(Path(), name)
        out += [ident.cert.name, ident.key.name, ident.zenoh_config.name]
    return out


def _identity_contents(
    absdir: Path,
    name: str,
    hosts: Sequence[str],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    days: int,
) -> list[_File]:
    """The certificate, key and Zenoh config of identity ``name`` in ``absdir`` (absolute)."""
    ident = identity_files(absdir, name)
    cert, key = issue(name, (*DEFAULT_HOSTS, *hosts), ca_cert, ca_key, days)
    if name == ROUTER_IDENTITY:
        template, tls_keys = example_config_path(ROUTER_TEMPLATE), ROUTER_TLS_KEYS
    else:
        template, tls_keys = example_config_path(CLIENT_TEMPLATE), CLIENT_TLS_KEYS
    text = identity_zenoh_config(template, tls_keys, (absdir / CA_CERT_FILE, ident.cert, ident.key))
    return [
        _File(ident.cert.name, cert_pem(cert), PUBLIC_MODE),
        _File(ident.key.name, key_pem(key), KEY_MODE),
        _File(ident.zenoh_config.name, text.encode(), PUBLIC_MODE),
    ]


def generate(
    outdir: Path,
    hosts: Sequence[str] = (),
    names: Sequence[str] = IDENTITIES,
    days: int = DEFAULT_VALIDITY_DAYS,
    force: bool = False,
) -> list[Path]:
    """Write a new CA, and a certificate, key and Zenoh config for each of ``names``.

    Parameters
    ----------
    outdir
        Output directory (created if missing); see `_open_outdir` for what it
        must be.
    hosts
        Extra DNS names or IP addresses every certificate is valid for.
    names
        Identities (certificate common names) to issue; see `check_name`.
    days
        Validity of the CA and of every certificate (days).
    force
        Replace existing files; otherwise any existing one is an error and
        nothing is written.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    CertsError
        A file exists (without ``force``), an entry is a symbolic link, a name or
        ``days`` is not usable, ``outdir`` is not safe, or a file cannot be
        written.
    """
    unique = _check_request(names, days)
    dir_fd = _open_outdir(outdir, create=True)
    try:
        _check_entries(
            dir_fd, outdir, [CA_CERT_FILE, CA_KEY_FILE, *_identity_names(unique)], force, _HINT_FULL
        )
        absdir = outdir.resolve()  # outdir itself is no link; only its parents resolve
        ca_cert, ca_key = make_ca(days)
        files = [
            _File(CA_CERT_FILE, cert_pem(ca_cert), PUBLIC_MODE),
            _File(CA_KEY_FILE, key_pem(ca_key), KEY_MODE),
        ]
        for name in unique:
            files += _identity_contents(absdir, name, hosts, ca_cert, ca_key, days)
        _write_files(dir_fd, outdir, files, replace=force)
    finally:
        os.close(dir_fd)
    return [outdir / f.name for f in files]


def add(
    outdir: Path,
    names: Sequence[str],
    hosts: Sequence[str] = (),
    days: int = DEFAULT_VALIDITY_DAYS,
    force: bool = False,
) -> list[Path]:
    """Issue a certificate, key and Zenoh config for each of ``names`` from the CA in ``outdir``.

    The CA (``ca.pem``, ``ca-key.pem``) is only read; no other file changes.

    Parameters
    ----------
    outdir
        Directory holding the CA, made by `generate`; the new files go there.
    names
        Identities (certificate common names) to issue; see `check_name`.
    hosts
        Extra DNS names or IP addresses the new certificates are valid for.
    days
        Validity of the new certificates (days), at most up to the CA's expiry.
    force
        Replace these identities' files if they exist; otherwise an existing
        one is an error and nothing is written.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    CertsError
        No name is given, a name or ``days`` is not usable, the CA is missing,
        mismatched or expired, an identity's file exists (without ``force``) or
        is a symbolic link, ``outdir`` is not safe, or a file cannot be written.
    """
    unique = _check_request(names, days)
    if not unique:
        raise CertsError("add: name at least one identity")
    dir_fd = _open_outdir(outdir, create=False)
    try:
        ca_cert, ca_key = _load_ca(dir_fd, outdir)
        _check_entries(dir_fd, outdir, _identity_names(unique), force, _HINT_ADD)
        absdir = outdir.resolve()
        files: list[_File] = []
        for name in unique:
            files += _identity_contents(absdir, name, hosts, ca_cert, ca_key, days)
        _write_files(dir_fd, outdir, files, replace=force)
    finally:
        os.close(dir_fd)
    return [outdir / f.name for f in files]


def _add_issue_args(parser: argparse.ArgumentParser, force_help: str) -> None:
    """The flags both forms share: ``--host``, ``--days``, ``--force``."""
    parser.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="extra DNS name or IP address the certificates are valid for (repeatable); "
        "localhost and 127.0.0.1 always are",
    )
    parser.add_argument("--days", type=int, default=DEFAULT_VALIDITY_DAYS, help="validity (days)")
    parser.add_argument("--force", action="store_true", help=force_help)


def _full_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tp-certs",
        description="Generate a development CA and a certificate, key and Zenoh config "
        "for the router, remote, channel and operator.",
        epilog="tp-certs add OUTDIR NAME... issues more identities from the CA already "
        "in OUTDIR (see tp-certs add --help); for an OUTDIR named 'add', write ./add.",
    )
    parser.add_argument("outdir", metavar="OUTDIR", type=Path, help="output directory")
    parser.add_argument(
        "--name",
        action="append",
        default=[],
        metavar="IDENTITY",
        help="issue a certificate for one more identity (repeatable), e.g. a second "
        "operator station; the router's ACL must name it before it may do anything",
    )
    _add_issue_args(parser, "overwrite existing files (a new CA: reissue every host's files)")
    return parser


def _add_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tp-certs add",
        description="Issue a certificate, key and Zenoh config for each NAME from the CA "
        "in OUTDIR (ca.pem, ca-key.pem), changing no other file.",
    )
    parser.add_argument("outdir", metavar="OUTDIR", type=Path, help="directory with the CA")
    parser.add_argument(
        "names",
        metavar="NAME",
        nargs="+",
        help="identity (certificate common name) to issue; the router's ACL must name it "
        "before it may do anything",
    )
    _add_issue_args(parser, "replace these identities' files (only theirs)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``tp-certs``: ``tp-certs OUTDIR ...`` or ``tp-certs add OUTDIR NAME...``."""
    # Here: tp-router's TLS front issues certificates without the run's config.
    from tp_common.cli import EXIT_USAGE

    args_in = list(sys.argv[1:] if argv is None else argv)
    try:
        # "add" is dispatched by hand: an argparse subcommand would make the
        # original ``tp-certs OUTDIR`` form parse OUTDIR as a command name.
        if args_in[:1] == ["add"]:
            args = _add_parser().parse_intermixed_args(args_in[1:])
            written = add(
                args.outdir, args.names, hosts=args.host, days=args.days, force=args.force
            )
        else:
            args = _full_parser().parse_args(args_in)
            written = generate(
                args.outdir,
                hosts=args.host,
                names=(*IDENTITIES, *args.name),
                days=args.days,
                force=args.force,
            )
    except CertsError as exc:
        print(f"tp-certs: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"tp-certs: wrote {len(written)} files into {args.outdir}")
    for path in written:
        print(f"  {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
