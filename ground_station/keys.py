"""``python -m ground_station keys CONFIG --out DIR``: a mission's security bundle.

Generates, with the ``cryptography`` package, everything a field trial needs to
run Zenoh over mutual TLS with access control, and MAVLink 2 signing:

- a mission CA (EC P-256): ``ca.pem`` (public) and ``ca.key`` (secret, 0600);
- one certificate + private key per identity (:data:`sprayswarm.security.ROLES`):
  ``ground-station`` (the router; SANs ``IP:127.0.0.1``, ``DNS:localhost`` and the
  hosts of ``run.router_listen``), ``uav-<id>`` per vehicle, ``sim-bridge`` and
  ``monitor``. The common name is the identity; the router's ACL matches on it;
- a 32-byte MAVLink 2 signing key per vehicle (``mavlink-uav<id>.key``, 64 hex
  characters, 0600);
- ``acl.json`` / ``acl.json5``: the Zenoh ``access_control`` object
  (:func:`sprayswarm.security.build_acl`);
- ``security.toml``: the manifest :func:`sprayswarm.security.load_bundle` reads.

Existing bundles are never overwritten unless ``force=True`` (``--force``).
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import logging
import os
import re
import secrets
import sys
from pathlib import Path
from typing import Callable, Iterable, Sequence

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from sprayswarm import security
from sprayswarm.zenoh_conf import WILDCARD_HOSTS, endpoint_host

__all__ = [
    "KeysError",
    "GeneratedBundle",
    "router_hosts",
    "generate_bundle",
    "secrets_summary",
    "cmd_keys",
    "add_parser",
]

log = logging.getLogger(__name__)

SECRET_MODE = 0o600
PUBLIC_MODE = 0o644
DEFAULT_VALID_DAYS = 365


class KeysError(ValueError):
    """The bundle cannot be generated (existing files, bad host, ...). One-line message."""


def check_identity(bundle: "security.Bundle", who: str | int) -> None:
    """Raise :class:`~sprayswarm.security.SecurityError` unless identity ``who`` of ``bundle`` has a
    certificate signed by the bundle's CA and the private key of that certificate. A pair copied
    from another bundle (another CA) failed only when its session was refused, as "Unable to
    connect", naming no file."""
    f = bundle.identity(who)
    try:
        ca = x509.load_pem_x509_certificate(Path(bundle.ca_cert).read_bytes())
        cert = x509.load_pem_x509_certificate(Path(f.certificate).read_bytes())
        key = serialization.load_pem_private_key(Path(f.private_key).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as e:
        raise security.SecurityError(f"identity {f.name!r}: cannot read its certificate or key: {e}") from None
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise security.SecurityError(f"{f.certificate}: not signed by this bundle's CA ({bundle.ca_cert}); expected "
                                     "the certificates `keys` made with it") from None
    def spki(public_key) -> bytes:
        return public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)

    if spki(key.public_key()) != spki(cert.public_key()):
        raise security.SecurityError(f"{f.private_key}: not the private key of {f.certificate}")


class GeneratedBundle:
    """What :func:`generate_bundle` wrote: ``out`` directory, ``files`` (all paths written)
    and the parsed :class:`sprayswarm.security.Bundle`."""

    def __init__(self, out: Path, files: list[Path], bundle: security.Bundle):
        self.out = out
        self.files = files
        self.bundle = bundle


def router_hosts(endpoints: Iterable[str]) -> list[str]:
    """Host part of each ``PROTO/HOST:PORT`` endpoint (``[v6]`` unbracketed), in order,
    without duplicates; wildcard binds (``0.0.0.0``, ``[::]``) cannot be a SAN and are skipped."""
    out: list[str] = []
    for ep in endpoints:
        host = endpoint_host(str(ep))
        if host in WILDCARD_HOSTS or not host:
            if host:
                log.warning("router endpoint %s binds every interface; add its real address with --host", ep)
            continue
        host = host.strip("[]")
        if host not in out:
            out.append(host)
    return out


def _san_entries(hosts: Iterable[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    seen: set[str] = set()
    for h in hosts:
        if h in seen:
            continue
        seen.add(h)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9](?:[A-Za-z0-9.-]{0,251}[A-Za-z0-9])?", h):
                raise KeysError(f"host {h!r}: expected an IP address or DNS name for the router certificate") from None
            names.append(x509.DNSName(h))
    return names


def _name(cn: str, mission: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "sprayswarm"),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, f"mission {mission}"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _base_cert(subject: x509.Name, issuer: x509.Name, key: ec.EllipticCurvePrivateKey, now: _dt.datetime,
               days: int, *, ca: bool) -> x509.CertificateBuilder:
    """What the CA and every leaf share: names, key, validity (5 min back-dated), the CA flag
    and the key usage that goes with it (certificate signing for the CA, signatures for a leaf),
    and the subject key identifier."""
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(now + _dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=not ca, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=ca, crl_sign=ca,
                encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )


def _make_ca(mission: str, now: _dt.datetime, days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"sprayswarm {mission} CA", mission)
    return key, _base_cert(name, name, key, now, days, ca=True).sign(key, hashes.SHA256())


def _make_leaf(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    cn: str,
    mission: str,
    sans: list[x509.GeneralName],
    server: bool,
    now: _dt.datetime,
    days: int,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    ekus = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
    builder = (
        _base_cert(_name(cn, mission), ca_cert.subject, key, now, days, ca=False)
        .add_extension(x509.ExtendedKeyUsage(ekus), critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
    )
    return key, builder.sign(ca_key, hashes.SHA256())


def _write(path: Path, data: bytes, mode: int) -> Path:
    """Create ``path`` with ``mode`` from the start (never world-readable, even briefly)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
    finally:
        os.close(fd)
    return path


def _toml_str(s: str) -> str:
    return json.dumps(s)  # a JSON string literal is a valid TOML basic string


def _manifest(mission: str, vehicle_ids: Sequence[int], hosts: Sequence[str], generated: str) -> str:
    lines = [
        "# sprayswarm security bundle manifest (python -m ground_station keys).",
        "# Paths are relative to this file. Files marked secret are mode 0600: give each",
        "# machine only its own identity's files plus ca.pem.",
        f"format = {security.MANIFEST_FORMAT}",
        f"mission = {_toml_str(mission)}",
        f"generated_utc = {_toml_str(generated)}",
        f"vehicle_ids = [{', '.join(str(v) for v in vehicle_ids)}]",
        f"router_hosts = [{', '.join(_toml_str(h) for h in hosts)}]",
        "",
        "[ca]",
        f"certificate = {_toml_str(security.CA_CERT)}",
        f"private_key = {_toml_str(security.CA_KEY)}   # secret: only on the offline/ground machine that signs",
        "",
        "[acl]",
        f"json = {_toml_str(security.ACL_JSON)}",
        f"json5 = {_toml_str(security.ACL_JSON5)}",
    ]
    for ident in security.identities(vehicle_ids):
        lines += [
            "",
            f"[identities.{_toml_str(ident.name)}]",
            f"role = {_toml_str(ident.role)}",
            f"common_name = {_toml_str(ident.name)}",
            f"certificate = {_toml_str(ident.name + '.pem')}",
            f"private_key = {_toml_str(ident.name + '.key')}   # secret",
        ]
        if ident.vehicle_id is not None:
            lines += [
                f"vehicle_id = {ident.vehicle_id}",
                f"signing_key = {_toml_str(security.signing_key_name(ident.vehicle_id))}   # secret",
            ]
    return "\n".join(lines) + "\n"


def _planned_files(vehicle_ids: Sequence[int]) -> list[str]:
    names = [security.CA_CERT, security.CA_KEY, security.ACL_JSON, security.ACL_JSON5, security.MANIFEST]
    for ident in security.identities(vehicle_ids):
        names += [ident.name + ".pem", ident.name + ".key"]
        if ident.vehicle_id is not None:
            names.append(security.signing_key_name(ident.vehicle_id))
    return names


def generate_bundle(
    mission,
    out: str | Path,
    *,
    force: bool = False,
    extra_hosts: Sequence[str] = (),
    valid_days: int = DEFAULT_VALID_DAYS,
    now: Callable[[], _dt.datetime] = lambda: _dt.datetime.now(_dt.timezone.utc),
    token_bytes: Callable[[int], bytes] = secrets.token_bytes,
) -> GeneratedBundle:
    """Write the security bundle of ``mission`` (a :class:`sprayswarm.config.Mission`) to ``out``.

    ``extra_hosts`` are added to the router certificate's SANs (IPs or DNS names, e.g. the
    ground station's field-network address). Raises :class:`KeysError` if any bundle file
    already exists and ``force`` is false.
    """
    if isinstance(valid_days, bool) or not isinstance(valid_days, int) or valid_days < 1:
        raise KeysError(f"valid_days: expected an int >= 1, got {valid_days!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise KeysError(f"--out {out}: exists and is not a directory")
    vids = list(mission.vehicle_ids)
    planned = _planned_files(vids)
    existing = [n for n in planned if (out / n).exists()]
    if existing and not force:
        raise KeysError(
            f"{out}: already holds a security bundle ({existing[0]}, ...); refusing to overwrite, use --force"
        )
    t = now()
    last = _dt.datetime(9999, 12, 31, 23, 59, 59, tzinfo=_dt.timezone.utc)  # X.509's latest time (RFC 5280)
    if valid_days > (last - t).days:
        raise KeysError(f"--days: expected at most {(last - t).days} (certificates end by 9999-12-31), "
                        f"got {valid_days}")
    hosts = ["127.0.0.1", "localhost"] + router_hosts(mission.run.router_listen) + list(extra_hosts)
    hosts = list(dict.fromkeys(hosts))
    router_sans = _san_entries(hosts)  # (a bad --host fails here, before the bundle's folder exists)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)

    written: list[Path] = []
    ca_key, ca_cert = _make_ca(mission.name, t, valid_days)
    written.append(_write(out / security.CA_CERT, _cert_pem(ca_cert), PUBLIC_MODE))
    written.append(_write(out / security.CA_KEY, _key_pem(ca_key), SECRET_MODE))
    for ident in security.identities(vids):
        server = ident.role == "ground_station"
        sans = router_sans if server else [x509.DNSName(ident.name)]
        key, cert = _make_leaf(ca_key, ca_cert, ident.name, mission.name, sans, server, t, valid_days)
        written.append(_write(out / f"{ident.name}.pem", _cert_pem(cert), PUBLIC_MODE))
        written.append(_write(out / f"{ident.name}.key", _key_pem(key), SECRET_MODE))
        if ident.vehicle_id is not None:
            sk = token_bytes(32)
            if len(sk) != 32:
                raise KeysError(f"token_bytes: expected 32 bytes, got {len(sk)}")
            written.append(
                _write(out / security.signing_key_name(ident.vehicle_id), (sk.hex() + "\n").encode(), SECRET_MODE)
            )
    acl = security.build_acl(mission.name, vids, [v.id for v in mission.vehicles if v.connection == "mock"])
    text = json.dumps(acl, indent=2) + "\n"
    written.append(_write(out / security.ACL_JSON, text.encode(), PUBLIC_MODE))
    header = f"// Zenoh access_control for mission {mission.name!r}: default deny, one subject per certificate CN.\n"
    written.append(_write(out / security.ACL_JSON5, (header + text).encode(), PUBLIC_MODE))
    generated = t.astimezone(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    written.append(_write(out / security.MANIFEST, _manifest(mission.name, vids, hosts, generated).encode(), PUBLIC_MODE))
    log.info("security bundle for %s written to %s (%d files)", mission.name, out, len(written))
    return GeneratedBundle(out, written, security.load_bundle(out))


def secrets_summary(bundle: security.Bundle) -> str:
    """Operator-facing text: which files are secret and who gets what."""
    d = bundle.directory
    lines = [
        f"security bundle for mission {bundle.mission!r} in {d}",
        "KEEP SECRET (mode 0600, never commit, never send over the mission network):",
        f"  {bundle.ca_key.name}  mission CA key: whoever holds it can mint any identity; keep it off the vehicles",
    ]
    for ident in bundle.identity_list:
        lines.append(f"  {ident.private_key.name}  TLS key of {ident.name}")
        if ident.signing_key is not None:
            lines.append(f"  {ident.signing_key.name}  MAVLink 2 signing key of vehicle {ident.vehicle_id} (autopilot + its agent)")
    lines += [
        f"PUBLIC (may be shared): {bundle.ca_cert.name}, the *.pem certificates, "
        f"{security.ACL_JSON}, {security.ACL_JSON5}, {security.MANIFEST}",
        f"Give each vehicle only: ca.pem, {security.MANIFEST}, uav-<id>.pem, uav-<id>.key, mavlink-uav<id>.key.",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI


def cmd_keys(args) -> int:
    """Handler of ``python -m ground_station keys``: prints a summary, returns 0; bad input
    raises :class:`sprayswarm.config.ConfigError` or exits 2 with one line."""
    from sprayswarm.config import load_mission

    mission = load_mission(args.config, getattr(args, "set", None))
    try:
        res = generate_bundle(
            mission,
            args.out,
            force=bool(getattr(args, "force", False)),
            extra_hosts=list(getattr(args, "host", None) or []),
            valid_days=int(getattr(args, "days", DEFAULT_VALID_DAYS)),
        )
    except KeysError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(secrets_summary(res.bundle))
    return 0


def add_parser(subparsers) -> None:
    """Register the ``keys`` sub-command on an ``argparse`` sub-parsers object."""
    from .argtypes import out_path

    k = subparsers.add_parser("keys", help="generate the mission's CA, mTLS certificates, Zenoh ACL and MAVLink signing keys")
    k.add_argument("config", type=Path)
    k.add_argument("--out", type=out_path, required=True, help="bundle directory (created, mode 0700)")
    k.add_argument("--force", action="store_true", help="overwrite an existing bundle (rotates every key)")
    k.add_argument("--host", action="append", metavar="HOST",
                   help="extra IP/DNS name for the router certificate (repeatable)")
    k.add_argument("--days", type=int, default=DEFAULT_VALID_DAYS, help="certificate validity, days")
    k.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override a config field")
    k.set_defaults(func=cmd_keys)
