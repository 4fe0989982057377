"""`conga certs DIR --site SITE.toml`: the site's certificate authority and one key and certificate
per role (ECDSA P-256, with the ``cryptography`` package).

Writes ``DIR/ca.pem`` and its key ``DIR/ca.key``, and per role of :func:`conga.acl.site_roles`
``DIR/<role>.pem`` and ``DIR/<role>.key``. A certificate's common name is its role (the access
control's subject); the router's names its host's address (an IP or a DNS name, as the site file
writes it) plus 127.0.0.1 and localhost, which clients check (``verify_name_on_connect``). Key
files are created 0600 (never readable by others, not even for a moment). An existing CA is kept
unless ``--force``: new certificates from a new CA lock out every host that has the old one.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from conga import acl
from conga.hostplan import role_hosts
from conga.scenario import Scenario, ScenarioError, load

CA_DAYS = 3650
LEAF_DAYS = 825
LOOPBACK_NAMES = ("127.0.0.1", "localhost")


class CertError(RuntimeError):
    """Certificates that cannot be written as asked (an existing CA, an unwritable directory)."""


@dataclass(frozen=True, kw_only=True)
class Authority:
    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate


def write_private(path: Path, data: bytes) -> None:
    """Write a secret: the file is created 0600 (O_EXCL after removing an old one, so an
    existing file's wider mode is never reused)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _usage(*, ca: bool) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=True, content_commitment=False, key_encipherment=False,
        data_encipherment=False, key_agreement=False, key_cert_sign=ca, crl_sign=ca,
        encipher_only=False, decipher_only=False,
    )  # fmt: skip


def new_authority(name: str, *, days: int = CA_DAYS) -> Authority:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(name))
        .issuer_name(_name(name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(ca=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Authority(key=key, cert=cert)


def subject_names(role: str, address: str | None) -> list[x509.GeneralName]:
    """The router's SANs: its host's address (IP or DNS name), 127.0.0.1 and localhost; any other
    role's: its role as a DNS name (clients are checked by common name, not by address)."""
    if role != acl.ROUTER:
        return [x509.DNSName(role)]
    names: list[x509.GeneralName] = []
    for value in (*((address,) if address else ()), *LOOPBACK_NAMES):
        try:
            entry: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(value))
        except ValueError:
            entry = x509.DNSName(value)
        if entry not in names:
            names.append(entry)
    return names


def issue(
    ca: Authority, role: str, *, address: str | None = None, days: int = LEAF_DAYS
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A key and a certificate (CN = ``role``) signed by ``ca``."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    usage = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if role == acl.ROUTER:
        usage.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(role))
        .issuer_name(ca.cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_usage(ca=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        .add_extension(x509.SubjectAlternativeName(subject_names(role, address)), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False
        )
        .sign(ca.key, hashes.SHA256())
    )
    return key, cert


def load_authority(directory: Path) -> Authority:
    key = serialization.load_pem_private_key((directory / "ca.key").read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertError(f"{directory / 'ca.key'}: not an ECDSA key")
    return Authority(
        key=key, cert=x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
    )


def write_role(directory: Path, ca: Authority, role: str, address: str | None = None) -> None:
    key, cert = issue(ca, role, address=address)
    write_private(directory / f"{role}.key", _key_pem(key))
    (directory / f"{role}.pem").write_bytes(_cert_pem(cert))


def make_site_certs(
    directory: Path, scenario: Scenario, *, force: bool = False, reuse_ca: bool = False
) -> list[str]:
    """The CA (new, or the existing one with ``reuse_ca``) and every role's key and certificate;
    returns the roles written."""
    hosts = role_hosts(scenario)
    directory.mkdir(parents=True, exist_ok=True)
    has_ca = (directory / "ca.pem").exists() or (directory / "ca.key").exists()
    if has_ca and reuse_ca:
        ca = load_authority(directory)
    elif has_ca and not force:
        raise CertError(
            f"{directory} already has a CA (ca.pem / ca.key); --force replaces it (every host then "
            "needs the new certificates), --reuse-ca issues new role certificates from it"
        )
    else:
        ca = new_authority(f"Robot Conga CA ({scenario.name})")
        write_private(directory / "ca.key", _key_pem(ca.key))
        (directory / "ca.pem").write_bytes(_cert_pem(ca.cert))
    roles = list(hosts)
    for role in roles:
        write_role(directory, ca, role, hosts[role].address if role == acl.ROUTER else None)
    return roles


def main(ns: argparse.Namespace) -> int:
    try:
        scenario = load(ns.site)
        roles = make_site_certs(ns.dir, scenario, force=ns.force, reuse_ca=ns.reuse_ca)
    except (ScenarioError, CertError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {ns.dir}/ca.pem (keep ca.key off the robots) and, per role, <role>.pem + .key:")
    print("  " + " ".join(roles))
    return 0
