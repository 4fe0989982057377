"""`conga certs` and `conga deploy` on disk: the CA and roles' certificates (names, SANs, key
modes), the written configs (Zenoh accepts them; a router opens with the generated access
control), the units and the README, and the errors a person gets."""

from __future__ import annotations

import ipaddress
import json
import os
import stat
import subprocess
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.cli import main as conga
from services.common.zenoh_config import free_ports
from services.deploy.certs import write_private

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "example.toml"
ROLES = {"router", "coordinator", "teleop", "localisation", "observer",
         "agent-tb1", "agent-tb2", "agent-tb3", "agent-tb4"}  # fmt: skip


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _cn(cert: x509.Certificate) -> str:
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def _json5(path: Path) -> dict[str, Any]:
    text = "".join(ln for ln in path.read_text().splitlines() if not ln.startswith("//"))
    return json.loads(text)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    assert conga(["certs", str(d), "--site", str(EXAMPLE)]) == 0
    return d


def test_one_certificate_per_role_named_by_its_role(certs: Path) -> None:
    ca = _cert(certs / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    for role in ROLES:
        cert = _cert(certs / f"{role}.pem")
        assert _cn(cert) == role
        cert.verify_directly_issued_by(ca)
        assert cert.public_key().curve.name == "secp256r1"  # type: ignore[union-attr]
        assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in usage
    assert {p.stem for p in certs.glob("*.pem")} == ROLES | {"ca"}


def test_the_router_certificate_names_its_host(certs: Path) -> None:
    san = _cert(certs / "router.pem").extensions.get_extension_for_class(
        x509.SubjectAlternativeName
    )
    ips = san.value.get_values_for_type(x509.IPAddress)
    assert set(ips) == {ipaddress.ip_address("10.0.0.1"), ipaddress.ip_address("127.0.0.1")}
    assert san.value.get_values_for_type(x509.DNSName) == ["localhost"]
    usage = _cert(certs / "router.pem").extensions.get_extension_for_class(x509.ExtendedKeyUsage)
    assert ExtendedKeyUsageOID.SERVER_AUTH in usage.value


def test_keys_are_0600(certs: Path) -> None:
    for key in certs.glob("*.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    assert len(list(certs.glob("*.key"))) == len(ROLES) + 1


def test_secrets_are_created_0600_whatever_the_umask_or_an_old_file(tmp_path: Path) -> None:
    old = tmp_path / "x.key"
    old.write_text("old")
    old.chmod(0o644)
    previous = os.umask(0)
    try:
        write_private(old, b"secret")
        write_private(tmp_path / "y.key", b"secret")
    finally:
        os.umask(previous)
    for p in (old, tmp_path / "y.key"):
        assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_bytes() == b"secret"


def test_an_existing_ca_is_kept_unless_forced(
    certs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = tmp_path / "c"
    assert conga(["certs", str(d), "--site", str(EXAMPLE)]) == 0
    before = (d / "ca.pem").read_bytes()
    assert conga(["certs", str(d), "--site", str(EXAMPLE)]) == 2
    assert "already has a CA" in capsys.readouterr().err
    assert (d / "ca.pem").read_bytes() == before
    assert conga(["certs", str(d), "--site", str(EXAMPLE), "--reuse-ca"]) == 0
    assert (d / "ca.pem").read_bytes() == before
    _cert(d / "agent-tb1.pem").verify_directly_issued_by(_cert(d / "ca.pem"))
    assert conga(["certs", str(d), "--site", str(EXAMPLE), "--force"]) == 0
    assert (d / "ca.pem").read_bytes() != before


def test_deploy_writes_every_host_its_files(certs: Path, tmp_path: Path) -> None:
    out = tmp_path / "site"
    assert conga(["deploy", str(EXAMPLE), "--out", str(out), "--certs", str(certs)]) == 0
    assert {p.stem for p in out.glob("*.json5")} == ROLES
    for p in out.glob("*.json5"):
        zenoh.Config.from_file(str(p))  # Zenoh's own parser takes every file
    router = _json5(out / "router.json5")
    assert router["listen"]["endpoints"] == ["tls/10.0.0.1:7447"]
    assert router["access_control"]["default_permission"] == "deny"
    agent = _json5(out / "agent-tb1.json5")
    assert agent["mode"] == "client" and agent["connect"]["endpoints"] == ["tls/10.0.0.1:7447"]
    tls = agent["transport"]["link"]["tls"]
    assert tls["connect_private_key"] == str((certs / "agent-tb1.key").resolve())
    assert all(Path(v).is_absolute() for k, v in tls.items() if isinstance(v, str))
    assert (out / "systemd" / "conga-agent@.service").exists()
    assert (out / "scenario.toml").read_text() == EXAMPLE.read_text()
    readme = (out / "README.md").read_text()
    for host, unit in [("base", "conga-router.service"), ("mocap", "conga-localisation.service"),
                       ("tb4-pi", "conga-agent@tb4.service")]:  # fmt: skip
        assert f"## {host} " in readme and f"sudo systemctl enable --now {unit}" in readme
    assert "not on the fleet router" in readme and "WARNING" not in readme


def test_deploy_refuses_a_secured_site_without_certificates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["deploy", str(EXAMPLE), "--out", str(tmp_path / "o"), "--certs", str(tmp_path)]
    assert conga(args) == 2
    assert "run `conga certs" in capsys.readouterr().err


def test_an_insecure_site_is_plain_tcp_and_says_so(tmp_path: Path) -> None:
    site = tmp_path / "open.toml"
    site.write_text(EXAMPLE.read_text().replace("secure = true", "secure = false"))
    out = tmp_path / "site"
    assert conga(["deploy", str(site), "--out", str(out), "--certs", str(tmp_path / "none")]) == 0
    router = _json5(out / "router.json5")
    assert router["listen"]["endpoints"] == ["tcp/10.0.0.1:7447"]
    assert "access_control" not in router
    assert router["transport"] == {"shared_memory": {"enabled": False}}  # no TLS, no link block
    assert _json5(out / "teleop.json5")["connect"]["endpoints"] == ["tcp/10.0.0.1:7447"]
    assert (out / "README.md").read_text().splitlines()[2].startswith("> **WARNING")


def test_a_router_opens_with_the_generated_access_control(certs: Path, tmp_path: Path) -> None:
    """Zenoh validates the access control when the router opens (it fails closed)."""
    (port,) = free_ports(1)
    site = tmp_path / "lo.toml"
    site.write_text(
        EXAMPLE.read_text()
        .replace('address = "10.0.0.1"', 'address = "127.0.0.1"')
        .replace("router_port = 7447", f"router_port = {port}")
    )
    certs_lo, out = tmp_path / "certs", tmp_path / "site"
    assert conga(["certs", str(certs_lo), "--site", str(site)]) == 0
    assert conga(["deploy", str(site), "--out", str(out), "--certs", str(certs_lo)]) == 0
    with zenoh.open(zenoh.Config.from_file(str(out / "router.json5"))) as router:
        assert str(router.zid())
        cfg = zenoh.Config.from_file(str(out / "observer.json5"))
        cfg.insert_json5("connect/timeout_ms", "5000")
        with zenoh.open(cfg) as observer:
            assert [str(z) for z in observer.info.routers_zid()] == [str(router.zid())]


def test_the_hosts_tcp_tuning_is_what_sysctl_applies(certs: Path, tmp_path: Path) -> None:
    """The written sysctl.d file, applied by the real ``sysctl`` in a namespace of its own (a
    host with this kernel), sets the retransmission floor; the README tells every host."""
    out = tmp_path / "site"
    assert conga(["deploy", str(EXAMPLE), "--out", str(out), "--certs", str(certs)]) == 0
    conf = out / "sysctl" / "99-robot-conga.conf"
    ns = f"conga-sysctl-{os.getpid()}"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        key = "net.ipv4.tcp_rto_min_us"
        read = ["ip", "netns", "exec", ns, "sysctl", "-n", key]
        assert subprocess.run(read, capture_output=True, text=True, check=True).stdout == "200000\n"
        subprocess.run(["ip", "netns", "exec", ns, "sysctl", "-q", "-p", str(conf)], check=True)
        assert subprocess.run(read, capture_output=True, text=True, check=True).stdout == "20000\n"
    finally:
        subprocess.run(["ip", "netns", "delete", ns], check=True)
    readme = (out / "README.md").read_text()
    assert readme.count(f"`{out.resolve()}/sysctl/99-robot-conga.conf` into `/etc/sysctl.d/`") == 6
