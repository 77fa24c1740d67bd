"""Security bundle generation (ground_station.keys) and loading (sprayswarm.security)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from ground_station.keys import KeysError, generate_bundle, router_hosts
from sprayswarm import security
from sprayswarm.config import load_mission_text
from sprayswarm.signing import load_signing_key
from sprayswarm.zenoh_conf import client_config, router_config

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]

MISSION_TOML = """
name = "keystest"
[domain]
width_m = 2.0
height_m = 2.0
[run]
router_listen = ["tcp/127.0.0.1:7447", "tcp/10.20.30.40:7447", "tcp/gs.field.example:7448", "tcp/0.0.0.0:7449"]
[[vehicles]]
id = 1
start_east_m = 0.5
start_north_m = 0.5
[[vehicles]]
id = 7
start_east_m = 1.5
start_north_m = 0.5
"""


@pytest.fixture(scope="module")
def mission():
    return load_mission_text(MISSION_TOML)


@pytest.fixture(scope="module")
def bundle_dir(mission, tmp_path_factory):
    out = tmp_path_factory.mktemp("bundle") / "sec"
    generate_bundle(mission, out)
    return out


def load_cert(p: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(p.read_bytes())


def cn(cert: x509.Certificate) -> str:
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def test_every_file_exists_and_private_files_are_0600(bundle_dir):
    names = {p.name for p in bundle_dir.iterdir()}
    want = {"ca.pem", "ca.key", "acl.json", "acl.json5", "security.toml", "ground-station.pem", "ground-station.key",
            "uav-1.pem", "uav-1.key", "uav-7.pem", "uav-7.key", "sim-bridge.pem", "sim-bridge.key", "monitor.pem",
            "monitor.key", "mavlink-uav1.key", "mavlink-uav7.key"}
    assert names == want
    for name in names:
        mode = stat.S_IMODE((bundle_dir / name).stat().st_mode)
        if name.endswith(".key"):
            assert mode == 0o600, name
        else:
            assert mode & 0o077 != 0o077 and not mode & 0o022, name  # public, not writable by others
    assert stat.S_IMODE(bundle_dir.stat().st_mode) == 0o700


def test_certificates_chain_to_the_ca_with_the_right_names(bundle_dir):
    ca = load_cert(bundle_dir / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    ca_key = serialization.load_pem_private_key((bundle_dir / "ca.key").read_bytes(), None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey) and ca_key.curve.name == "secp256r1"
    assert ca_key.public_key().public_numbers() == ca.public_key().public_numbers()
    for ident in ("ground-station", "uav-1", "uav-7", "sim-bridge", "monitor"):
        cert = load_cert(bundle_dir / f"{ident}.pem")
        cert.verify_directly_issued_by(ca)  # raises if the signature or issuer is wrong
        assert cn(cert) == ident
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        key = serialization.load_pem_private_key((bundle_dir / f"{ident}.key").read_bytes(), None)
        assert key.public_key().public_numbers() == cert.public_key().public_numbers()
        ekus = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in ekus
        assert (ExtendedKeyUsageOID.SERVER_AUTH in ekus) == (ident == "ground-station")


def test_certificate_of_another_mission_ca_does_not_chain(mission, bundle_dir, tmp_path):
    generate_bundle(mission, tmp_path / "other")
    other_ca = load_cert(tmp_path / "other" / "ca.pem")
    with pytest.raises((ValueError, TypeError, InvalidSignature)):
        load_cert(bundle_dir / "uav-1.pem").verify_directly_issued_by(other_ca)


def test_router_certificate_sans_cover_loopback_and_router_endpoints(bundle_dir):
    import ipaddress

    san = load_cert(bundle_dir / "ground-station.pem").extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    ips = set(san.get_values_for_type(x509.IPAddress))
    dns = set(san.get_values_for_type(x509.DNSName))
    assert ips == {ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("10.20.30.40")}
    assert dns == {"localhost", "gs.field.example"}  # 0.0.0.0 (bind-all) is no SAN


def test_router_hosts_parses_endpoints():
    assert router_hosts(["tcp/127.0.0.1:1", "tls/[::1]:2", "tcp/[::]:3", "udp/a.b:4#x=1", "tcp/127.0.0.1:5"]) == [
        "127.0.0.1", "::1", "a.b"]


def test_signing_keys_are_32_random_bytes_per_vehicle(bundle_dir):
    k1 = load_signing_key(bundle_dir / "mavlink-uav1.key")
    k7 = load_signing_key(bundle_dir / "mavlink-uav7.key")
    assert len(k1) == len(k7) == 32 and k1 != k7 and len(set(k1)) > 8


def test_manifest_and_load_bundle(bundle_dir):
    man = tomllib.loads((bundle_dir / "security.toml").read_text())
    assert man["mission"] == "keystest" and man["vehicle_ids"] == [1, 7]
    assert man["identities"]["uav-7"]["signing_key"] == "mavlink-uav7.key"
    b = security.load_bundle(bundle_dir, require_all=True)
    assert {i.name for i in b.identity_list} == {"ground-station", "uav-1", "uav-7", "sim-bridge", "monitor"}
    assert b.signing_key_file(7) == (bundle_dir / "mavlink-uav7.key").resolve()
    t = b.client_tls(7)
    assert Path(t.certificate).name == "uav-7.pem" and t.enable_mtls
    assert Path(b.router_tls().certificate).name == "ground-station.pem"
    assert b.acl("keystest") == json.loads((bundle_dir / "acl.json").read_text())
    with pytest.raises(security.SecurityError, match="is for 'keystest'"):
        b.acl("other")
    with pytest.raises(security.SecurityError, match="uav-3"):
        b.client_tls(3)


def test_bundle_configs_are_accepted_by_zenoh(bundle_dir):
    """The ACL uses Zenoh 1.x field names: an unknown key would raise ZError here."""
    b = security.load_bundle(bundle_dir)
    ep = security.tls_endpoints(["tcp/127.0.0.1:7447"])
    assert ep == ["tls/127.0.0.1:7447"]
    router_config(ep, tls=b.router_tls(), acl=b.acl("keystest"))
    client_config(ep, tls=b.client_tls(1))
    bad = b.acl("keystest") | {"rules": [{**b.acl("keystest")["rules"][0], "messsages": ["put"]}]}
    with pytest.raises(ValueError, match="zenoh config"):
        router_config(["tcp/127.0.0.1:7447"], acl=bad)
    with pytest.raises(security.SecurityError, match="udp/"):
        security.tls_endpoints(["udp/127.0.0.1:1"])


def test_acl_grants_writes_only_on_own_prefix(mission):
    acl = security.build_acl("keystest", [1, 7])
    rules = {r["id"]: r for r in acl["rules"]}
    pol = {p["id"]: p for p in acl["policies"]}
    assert acl["default_permission"] == "deny"

    def writable(ident):
        return {ke for rid in pol[ident]["rules"] for ke in rules[rid]["key_exprs"]
                if "ingress" in rules[rid]["flows"] and "put" in rules[rid]["messages"]}

    assert writable("uav-7") == {"sprayswarm/keystest/uav/7/**"}  # its events go on uav/7/event
    assert writable("sim-bridge") == {f"sprayswarm/keystest/uav/{v}/{k}" for v in (1, 7) for k in ("truth", "mock_ready")}
    assert writable("monitor") == set()
    assert writable("ground-station") == {"sprayswarm/keystest/**"}
    for r in acl["rules"]:
        assert r["permission"] == "allow"


def test_the_bridge_may_speak_only_for_the_mock_vehicles():
    """A mission with a real vehicle 7: the sim-bridge key, which every host that runs mocks
    holds, may write no truth, Ready or mock token of vehicle 7; with no mocks, nothing at all."""
    from sprayswarm.zenoh_conf import router_config

    def bridge_keys(acl):
        rules = {r["id"]: r for r in acl["rules"]}
        (pol,) = [p for p in acl["policies"] if p["id"] == "sim-bridge"]
        return {ke for rid in pol["rules"] for ke in rules[rid]["key_exprs"] if "ingress" in rules[rid]["flows"]
                and set(rules[rid]["messages"]) & {"put", "liveliness_token"}}

    acl = security.build_acl("keystest", [1, 7], mock_ids=[1])
    assert bridge_keys(acl) == {"sprayswarm/keystest/uav/1/truth", "sprayswarm/keystest/uav/1/mock_ready",
                                "sprayswarm/keystest/uav/1/mock"}
    real_only = security.build_acl("keystest", [1, 7], mock_ids=[])
    assert bridge_keys(real_only) == set()
    for a in (acl, real_only):  # both are configurations Zenoh takes
        router_config(["tcp/127.0.0.1:7447"], acl=a)
    with pytest.raises(security.SecurityError, match="mock_ids"):
        security.build_acl("keystest", [1, 7], mock_ids=[9])


def test_regenerating_refuses_without_force(mission, tmp_path):
    out = tmp_path / "b"
    generate_bundle(mission, out)
    before = (out / "ca.pem").read_bytes()
    with pytest.raises(KeysError, match="refusing to overwrite, use --force"):
        generate_bundle(mission, out)
    assert (out / "ca.pem").read_bytes() == before
    generate_bundle(mission, out, force=True)
    assert (out / "ca.pem").read_bytes() != before  # rotated


def test_load_bundle_rejects_readable_private_key_and_partial_pairs(mission, tmp_path):
    out = tmp_path / "b"
    generate_bundle(mission, out)
    os.chmod(out / "uav-1.key", 0o644)
    with pytest.raises(security.SecurityError, match="expected 0600"):
        security.load_bundle(out)
    os.chmod(out / "uav-1.key", 0o600)
    # A vehicle's copy: only its own files plus ca.pem and the manifest.
    for p in out.iterdir():
        if p.name not in {"security.toml", "ca.pem", "uav-7.pem", "uav-7.key", "mavlink-uav7.key"}:
            p.unlink()
    b = security.load_bundle(out)
    assert [i.name for i in b.identity_list] == ["uav-7"]
    assert b.signing_key_file(7).is_file()
    with pytest.raises(security.SecurityError, match="no acl.json"):
        b.acl("keystest")
    (out / "uav-7.key").unlink()
    with pytest.raises(security.SecurityError, match="private key of uav-7 is missing"):
        security.load_bundle(out)


def test_cli_writes_bundle_and_prints_secrets(tmp_path):
    cfg = tmp_path / "m.toml"
    cfg.write_text(MISSION_TOML)
    out = tmp_path / "sec"
    cmd = [sys.executable, "-m", "ground_station", "keys", str(cfg), "--out", str(out), "--host", "192.168.1.5"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "KEEP SECRET" in r.stdout and "ca.key" in r.stdout and "mavlink-uav7.key" in r.stdout
    san = load_cert(out / "ground-station.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "192.168.1.5" in {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
    r2 = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r2.returncode == 2 and r2.stderr.count("\n") == 1 and "--force" in r2.stderr
    r3 = subprocess.run(cmd + ["--force"], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r3.returncode == 0, r3.stderr


def test_a_validity_past_the_year_9999_is_refused_before_the_bundle_exists(tmp_path):
    """X.509 times end at 9999-12-31: `--days 99999999` was an OverflowError traceback that
    left an empty bundle directory."""
    m = load_mission_text("[[vehicles]]\nid = 1\nstart_east_m = 0.3\nstart_north_m = 0.3\n")
    with pytest.raises(KeysError, match=r"--days: expected at most \d+ \(certificates end by 9999-12-31\), got 99999999"):
        generate_bundle(m, tmp_path / "k", valid_days=99999999)
    assert not (tmp_path / "k").exists()


def test_a_bad_host_is_refused_before_the_bundle_exists(tmp_path):
    m = load_mission_text("[[vehicles]]\nid = 1\nstart_east_m = 0.3\nstart_north_m = 0.3\n")
    for host in ("bad host!", ""):
        with pytest.raises(KeysError, match="expected an IP address or DNS name"):
            generate_bundle(m, tmp_path / "k", extra_hosts=[host])
        assert not (tmp_path / "k").exists()
