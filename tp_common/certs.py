"""``tp-certs``: a development certificate authority and one identity per process.

Writes into ``OUTDIR``:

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

Keys are ECDSA P-256 in PKCS#8 PEM, written with mode 0600. Nothing is
overwritten unless ``--force`` is given. This is a development CA: no
revocation, no intermediate, the CA key lies next to the certificates (see
``docs/security.md``).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tp_common.cli import EXIT_USAGE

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
#: The shipped example Zenoh configs (in package ``tp_config``) the per-identity ones start from.
ROUTER_TEMPLATE = "router-tls.json5"
CLIENT_TEMPLATE = "client-tls.json5"
#: Zenoh config keys of the certificate files: (CA, own certificate, own key).
ROUTER_TLS_KEYS = ("root_ca_certificate", "listen_certificate", "listen_private_key")
CLIENT_TLS_KEYS = ("root_ca_certificate", "connect_certificate", "connect_private_key")


class CertsError(RuntimeError):
    """The certificates could not be written; ``str()`` is one clear line."""


@dataclass(frozen=True)
class Identity:
    """The files of one identity in the output directory."""

    name: str
    cert: Path
    key: Path
    zenoh_config: Path


def identity_files(outdir: Path, name: str) -> Identity:
    """Where the certificate, key and Zenoh config of identity ``name`` go in ``outdir``."""
    return Identity(
        name=name,
        cert=outdir / f"{name}.pem",
        key=outdir / f"{name}-key.pem",
        zenoh_config=outdir / f"{name}.json5",
    )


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


def _make_ca(days: int) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(CA_NAME))
        .issuer_name(_name(CA_NAME))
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


def _issue(
    common_name: str,
    hosts: Sequence[str],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    days: int,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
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


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` with permission bits ``mode``, also when it existed."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)  # os.open's mode applies only to a new file (and the umask)
        os.write(fd, data)
    finally:
        os.close(fd)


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
    stays as short as the example it comes from.

    Raises
    ------
    CertsError
        The template is not a valid Zenoh config.
    """
    try:
        conf = zenoh.Config.from_file(str(template))
    except zenoh.ZError as exc:
        raise CertsError(f"{template}: {str(exc).strip().splitlines()[0]}") from None
    for key, path in zip(tls_keys, files, strict=True):
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(path.resolve())))
    default = json.loads(str(zenoh.Config()))
    settings = _changed(_settings(default), _settings(json.loads(str(conf)))) or {}
    settings.pop("id", None)  # every Config draws a random Zenoh id: never pin one
    header = (
        f"// Zenoh config generated by tp-certs from {template.name}: "
        "edit that example, not this file.\n"
    )
    return header + json.dumps(settings, indent=2) + "\n"


def generate(
    outdir: Path,
    hosts: Sequence[str] = (),
    names: Sequence[str] = IDENTITIES,
    days: int = DEFAULT_VALIDITY_DAYS,
    force: bool = False,
) -> list[Path]:
    """Write the CA, and a certificate, key and Zenoh config for each of ``names``.

    Parameters
    ----------
    outdir
        Output directory (created if missing).
    hosts
        Extra DNS names or IP addresses every certificate is valid for.
    names
        Identities (certificate common names) to issue.
    days
        Validity of every certificate (days).
    force
        Overwrite existing files; otherwise any existing one is an error and
        nothing is written.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    CertsError
        A file exists (without ``force``), a name is not usable, or a file
        cannot be written.
    """
    if days <= 0:
        raise CertsError(f"--days {days}: must be positive")
    for name in names:
        if not name or "/" in name or name.startswith("."):
            raise CertsError(f"identity {name!r}: must be a plain file name")
        if name == "ca":
            raise CertsError("identity 'ca' is the certificate authority's file name")
    ca_cert_path, ca_key_path = outdir / "ca.pem", outdir / "ca-key.pem"
    idents = [identity_files(outdir, n) for n in dict.fromkeys(names)]
    targets = [ca_cert_path, ca_key_path]
    for ident in idents:
        targets += [ident.cert, ident.key, ident.zenoh_config]
    if not force:
        existing = [p for p in targets if p.exists()]
        if existing:
            raise CertsError(f"{existing[0]} exists (use --force to overwrite every file)")
    all_hosts = (*DEFAULT_HOSTS, *hosts)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        ca_cert, ca_key = _make_ca(days)
        _write(ca_key_path, _key_pem(ca_key), 0o600)
        _write(ca_cert_path, _cert_pem(ca_cert), 0o644)
        for ident in idents:
            cert, key = _issue(ident.name, all_hosts, ca_cert, ca_key, days)
            _write(ident.key, _key_pem(key), 0o600)
            _write(ident.cert, _cert_pem(cert), 0o644)
            if ident.name == ROUTER_IDENTITY:
                template, tls_keys = example_config_path(ROUTER_TEMPLATE), ROUTER_TLS_KEYS
            else:
                template, tls_keys = example_config_path(CLIENT_TEMPLATE), CLIENT_TLS_KEYS
            text = identity_zenoh_config(template, tls_keys, (ca_cert_path, ident.cert, ident.key))
            _write(ident.zenoh_config, text.encode(), 0o644)
    except OSError as exc:
        raise CertsError(f"cannot write into {outdir}: {exc.strerror or exc}") from None
    return targets


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``tp-certs``."""
    parser = argparse.ArgumentParser(
        prog="tp-certs",
        description="Generate a development CA and a certificate, key and Zenoh config "
        "for the router, remote, channel and operator.",
    )
    parser.add_argument("outdir", metavar="OUTDIR", type=Path, help="output directory")
    parser.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="extra DNS name or IP address the certificates are valid for (repeatable); "
        "localhost and 127.0.0.1 always are",
    )
    parser.add_argument(
        "--name",
        action="append",
        default=[],
        metavar="IDENTITY",
        help="issue a certificate for one more identity (repeatable), e.g. a second "
        "operator station; the router's ACL must name it before it may do anything",
    )
    parser.add_argument("--days", type=int, default=DEFAULT_VALIDITY_DAYS, help="validity (days)")
    parser.add_argument("--force", action="store_true", help="overwrite existing files")
    args = parser.parse_args(argv)
    try:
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
