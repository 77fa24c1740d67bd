"""A mission's security bundle: mTLS files, the Zenoh ACL and MAVLink 2 signing keys.

The bundle is a directory written by ``python -m ground_station keys`` (see
``ground_station.keys``) and described by its manifest ``security.toml``. This
module is shared by the ground station (router), the agents and sim_bridge:

- :func:`load_bundle` reads and checks the manifest (every listed file exists;
  private keys are not group/world readable);
- :meth:`Bundle.router_tls` / :meth:`Bundle.client_tls` give the
  :class:`~sprayswarm.zenoh_conf.TlsFiles` for ``zenoh_conf.router_config`` /
  ``client_config``; :func:`tls_endpoints` turns ``tcp/HOST:PORT`` into ``tls/HOST:PORT``;
- :meth:`Bundle.acl` gives the ``access_control`` object for the router;
- :meth:`Bundle.signing_key_file` gives vehicle *i*'s MAVLink signing key file.

ACL model (:func:`build_acl`, Zenoh 1.x ``access_control``; the router enforces it on
every link, matching subjects by the client certificate's common name):

- ``default_permission = "deny"``;
- ``ground-station`` (a client carrying the router's certificate) may do anything under
  ``sprayswarm/<mission>/**``; the router's own session is not a link and is not filtered;
- ``uav-<i>`` may put/delete/declare liveliness tokens on ``.../uav/<i>/**`` and put on
  nothing else (its events go on ``.../uav/<i>/event``), and may read (subscribe, query,
  liveliness) the whole mission;
- ``sim-bridge`` may put on ``.../uav/<m>/truth`` and ``.../uav/<m>/mock_ready``, and declare a
  liveliness token on ``.../uav/<m>/mock`` (one a mock it serves), for each *mock* vehicle
  ``m`` of the mission only (so a leaked bridge key, which every host that runs mocks holds,
  cannot speak for a real vehicle), and read the mission;
- ``monitor`` may only read.

So nobody but the ground station can put on ``sensor/**``, ``clock``, ``command`` or
serve ``config``.
"""

from __future__ import annotations

import json
import logging
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from . import keys
from .zenoh_conf import TlsFiles, validate_endpoint

__all__ = [
    "SecurityError",
    "ROLES",
    "MANIFEST",
    "MANIFEST_FORMAT",
    "CA_CERT",
    "CA_KEY",
    "ACL_JSON",
    "ACL_JSON5",
    "Identity",
    "IdentityFiles",
    "Bundle",
    "identities",
    "vehicle_identity",
    "signing_key_name",
    "build_acl",
    "load_bundle",
    "tls_endpoints",
]

log = logging.getLogger(__name__)

MANIFEST = "security.toml"
MANIFEST_FORMAT = 1
CA_CERT = "ca.pem"
CA_KEY = "ca.key"
ACL_JSON = "acl.json"
ACL_JSON5 = "acl.json5"
GROUND_STATION = "ground-station"
SIM_BRIDGE = "sim-bridge"
MONITOR = "monitor"
ROLES = ("ground_station", "vehicle", "sim_bridge", "monitor")

_READ_INGRESS = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_READ_EGRESS = ["put", "delete", "reply", "liveliness_token", "declare_subscriber", "declare_queryable"]
_ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
]


class SecurityError(ValueError):
    """A security bundle is missing, malformed, unsafe or lacks what was asked. One line."""


@dataclass(frozen=True)
class Identity:
    """One mTLS identity: ``name`` is both the certificate CN and the ACL subject id."""

    name: str
    role: str
    vehicle_id: int | None = None


@dataclass(frozen=True)
class IdentityFiles:
    """An identity's files in a loaded bundle (absolute paths)."""

    name: str
    role: str
    certificate: Path
    private_key: Path
    vehicle_id: int | None = None
    signing_key: Path | None = None


def vehicle_identity(vehicle_id: int) -> str:
    """``uav-<vehicle_id>``: the CN of vehicle ``vehicle_id``'s certificate."""
    keys.uav_state("m", vehicle_id)  # validates 1..65535 with a one-line ValueError
    return f"uav-{vehicle_id}"


def signing_key_name(vehicle_id: int) -> str:
    """``mavlink-uav<vehicle_id>.key``: file name of the vehicle's MAVLink 2 signing key."""
    vehicle_identity(vehicle_id)
    return f"mavlink-uav{vehicle_id}.key"


def identities(vehicle_ids: Iterable[int]) -> list[Identity]:
    """Every identity of a mission with these vehicles, in a fixed order."""
    vids = list(vehicle_ids)
    if len(set(vids)) != len(vids):
        raise SecurityError(f"vehicle_ids: expected unique ids, got {vids}")
    out = [Identity(GROUND_STATION, "ground_station")]
    out += [Identity(vehicle_identity(v), "vehicle", v) for v in vids]
    out += [Identity(SIM_BRIDGE, "sim_bridge"), Identity(MONITOR, "monitor")]
    return out


def build_acl(mission: str, vehicle_ids: Sequence[int], mock_ids: Sequence[int] | None = None) -> dict[str, Any]:
    """The Zenoh 1.x ``access_control`` object of the module docstring (pure; JSON-ready).
    ``mock_ids``: the vehicles a ``sim_bridge`` may speak for (default: every one)."""
    p = keys.mission_prefix(mission)
    everything = [f"{p}/**"]
    mocks = list(vehicle_ids if mock_ids is None else mock_ids)
    if not set(mocks) <= set(vehicle_ids):
        raise SecurityError(f"mock_ids: {sorted(set(mocks) - set(vehicle_ids))} are not vehicles of the mission")
    rules: list[dict[str, Any]] = [
        {"id": "ground-station-all", "messages": list(_ALL_MESSAGES), "flows": ["ingress", "egress"],
         "permission": "allow", "key_exprs": everything},
        {"id": "read-ingress", "messages": list(_READ_INGRESS), "flows": ["ingress"],
         "permission": "allow", "key_exprs": everything},
        {"id": "read-egress", "messages": list(_READ_EGRESS), "flows": ["egress"],
         "permission": "allow", "key_exprs": everything},
    ]
    bridge_rules = []
    if mocks:  # (a rule needs a key expression: a mission of real vehicles gives the bridge none)
        rules += [
            {"id": "sim-bridge-write", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": [k for v in mocks for k in (keys.uav_truth(mission, v), keys.mock_ready(mission, v))]},
            {"id": "sim-bridge-alive", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": [keys.uav_mock(mission, v) for v in mocks]},
        ]
        bridge_rules = ["sim-bridge-write", "sim-bridge-alive"]
    subjects: list[dict[str, Any]] = [{"id": GROUND_STATION, "cert_common_names": [GROUND_STATION]}]
    policies: list[dict[str, Any]] = [
        {"id": "ground-station", "rules": ["ground-station-all"], "subjects": [GROUND_STATION]}
    ]
    for v in vehicle_ids:
        name = vehicle_identity(v)
        rules.append(
            {"id": f"{name}-write", "messages": ["put", "delete", "liveliness_token"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": [keys.uav_prefix(mission, v)]}
        )
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": ["read-ingress", "read-egress", f"{name}-write"], "subjects": [name]})
    subjects += [{"id": SIM_BRIDGE, "cert_common_names": [SIM_BRIDGE]},
                 {"id": MONITOR, "cert_common_names": [MONITOR]}]
    policies += [
        {"id": SIM_BRIDGE, "rules": ["read-ingress", "read-egress", *bridge_rules], "subjects": [SIM_BRIDGE]},
        {"id": MONITOR, "rules": ["read-ingress", "read-egress"], "subjects": [MONITOR]},
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def tls_endpoints(endpoints: Iterable[str]) -> list[str]:
    """``tcp/HOST:PORT`` (or already ``tls/...``) -> ``tls/HOST:PORT``; other protocols are refused."""
    out = []
    for ep in endpoints:
        validate_endpoint(ep)
        proto, _, rest = ep.partition("/")
        if proto not in ("tcp", "tls"):
            raise SecurityError(f"endpoint {ep!r}: expected tcp/ or tls/ to secure with TLS, got {proto}/")
        out.append(f"tls/{rest}")
    return out


def _private_ok(path: Path) -> None:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise SecurityError(f"{path}: private key is mode {mode:04o}, expected 0600 (chmod 600 {path})")


class Bundle:
    """A loaded security bundle (see :func:`load_bundle`). ``identity_list`` holds the
    identities whose files are present (a vehicle's copy may hold only its own)."""

    def __init__(self, directory: Path, mission: str, vehicle_ids: list[int], ca_cert: Path,
                 ca_key: Path, acl_file: Path | None, ids: dict[str, IdentityFiles]):
        self.directory = directory
        self.mission = mission
        self.vehicle_ids = vehicle_ids
        self.ca_cert = ca_cert
        self.ca_key = ca_key
        self.acl_file = acl_file
        self._ids = ids

    @property
    def identity_list(self) -> list[IdentityFiles]:
        return list(self._ids.values())

    def identity(self, name: str | int) -> IdentityFiles:
        """Files of identity ``name`` (``"uav-2"``, ``"sim-bridge"``, ... or a vehicle id)."""
        key = vehicle_identity(name) if isinstance(name, int) and not isinstance(name, bool) else name
        try:
            return self._ids[key]
        except KeyError:
            raise SecurityError(
                f"identity {key!r}: not in the bundle at {self.directory} (have {sorted(self._ids)})"
            ) from None

    def router_tls(self) -> TlsFiles:
        """TLS files for the router (ground station): its certificate, mTLS required."""
        gs = self.identity(GROUND_STATION)
        return TlsFiles(self.ca_cert, gs.certificate, gs.private_key, enable_mtls=True)

    def client_tls(self, identity: str | int) -> TlsFiles:
        """TLS files for a client session of ``identity`` (a name or a vehicle id)."""
        f = self.identity(identity)
        return TlsFiles(self.ca_cert, f.certificate, f.private_key, enable_mtls=True)

    def acl(self, mission: str) -> dict[str, Any]:
        """The router's ``access_control`` object (read from ``acl.json``) for ``mission``."""
        if mission != self.mission:
            raise SecurityError(f"mission: the bundle at {self.directory} is for {self.mission!r}, got {mission!r}")
        if self.acl_file is None or not self.acl_file.is_file():
            raise SecurityError(f"{self.directory}: no {ACL_JSON} in this bundle (only the router needs it)")
        try:
            acl = json.loads(self.acl_file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise SecurityError(f"{self.acl_file}: cannot read the ACL: {e}") from None
        if not isinstance(acl, dict) or acl.get("default_permission") != "deny" or acl.get("enabled") is not True:
            raise SecurityError(f"{self.acl_file}: expected an enabled access_control object with default deny")
        prefix = keys.mission_prefix(mission) + "/"
        for rule in acl.get("rules", []):
            for ke in rule.get("key_exprs", []):
                if not str(ke).startswith(prefix):
                    raise SecurityError(f"{self.acl_file}: rule {rule.get('id')!r} key {ke!r} is outside {prefix}**")
        return acl

    def signing_key_file(self, vehicle_id: int) -> Path:
        """Vehicle ``vehicle_id``'s MAVLink 2 signing key file (for ``vehicles[i].signing_key_file``)."""
        f = self.identity(vehicle_id)
        if f.signing_key is None:
            raise SecurityError(f"vehicle {vehicle_id}: the bundle has no signing key for it")
        return f.signing_key

    def __repr__(self) -> str:
        return f"Bundle({str(self.directory)!r}, mission={self.mission!r}, identities={sorted(self._ids)})"


def _path(base: Path, table: Mapping[str, Any], field: str, where: str) -> Path:
    v = table.get(field)
    if not isinstance(v, str) or not v:
        raise SecurityError(f"{base / MANIFEST}: {where}.{field}: expected a file name string, got {v!r}")
    p = Path(v)
    if p.is_absolute() or ".." in p.parts:
        raise SecurityError(f"{base / MANIFEST}: {where}.{field}: expected a path inside the bundle, got {v!r}")
    return (base / p).resolve()


def load_bundle(directory: str | Path, *, require_all: bool = False) -> Bundle:
    """Read the bundle manifest in ``directory``.

    Identities whose certificate and key are both absent are skipped (a vehicle's copy holds
    only its own); one with only half its pair, or any private key readable by group/others,
    raises :class:`SecurityError`. ``require_all`` insists every listed identity is present.
    """
    base = Path(directory).resolve()
    mf = base / MANIFEST
    try:
        data = tomllib.loads(mf.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SecurityError(f"{mf}: no security manifest (generate one with `python -m ground_station keys`)") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SecurityError(f"{mf}: cannot read the manifest: {e}") from None
    if data.get("format") != MANIFEST_FORMAT:
        raise SecurityError(f"{mf}: format: expected {MANIFEST_FORMAT}, got {data.get('format')!r}")
    mission = data.get("mission")
    try:
        keys.validate_chunk(mission, "mission")
    except ValueError as e:
        raise SecurityError(f"{mf}: {e}") from None
    vids = data.get("vehicle_ids")
    if not isinstance(vids, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in vids):
        raise SecurityError(f"{mf}: vehicle_ids: expected a list of ints, got {vids!r}")
    ca = data.get("ca")
    if not isinstance(ca, dict):
        raise SecurityError(f"{mf}: [ca]: missing table")
    ca_cert = _path(base, ca, "certificate", "ca")
    ca_key = _path(base, ca, "private_key", "ca")
    if not ca_cert.is_file():
        raise SecurityError(f"{ca_cert}: the mission CA certificate is missing")
    if ca_key.exists():
        _private_ok(ca_key)
    acl_table = data.get("acl") or {}
    acl_file = _path(base, acl_table, "json", "acl") if "json" in acl_table else None
    table = data.get("identities")
    if not isinstance(table, dict) or not table:
        raise SecurityError(f"{mf}: [identities]: expected at least one identity")
    ids: dict[str, IdentityFiles] = {}
    for name, entry in table.items():
        where = f"identities.{name}"
        if not isinstance(entry, dict):
            raise SecurityError(f"{mf}: {where}: expected a table")
        role = entry.get("role")
        if role not in ROLES:
            raise SecurityError(f"{mf}: {where}.role: expected one of {list(ROLES)}, got {role!r}")
        if entry.get("common_name", name) != name:
            raise SecurityError(f"{mf}: {where}.common_name: expected {name!r}, got {entry.get('common_name')!r}")
        cert = _path(base, entry, "certificate", where)
        key = _path(base, entry, "private_key", where)
        if not cert.exists() and not key.exists():
            if require_all:
                raise SecurityError(f"{cert}: certificate of {name} is missing")
            continue
        for p, what in ((cert, "certificate"), (key, "private key")):
            if not p.is_file():
                raise SecurityError(f"{p}: {what} of {name} is missing")
        _private_ok(key)
        vid = entry.get("vehicle_id")
        sk = None
        if role == "vehicle":
            if not isinstance(vid, int) or isinstance(vid, bool) or name != vehicle_identity(vid):
                raise SecurityError(f"{mf}: {where}.vehicle_id: expected the id in {name!r}, got {vid!r}")
            if "signing_key" in entry:
                sk = _path(base, entry, "signing_key", where)
                if not sk.is_file():
                    raise SecurityError(f"{sk}: signing key of vehicle {vid} is missing")
                _private_ok(sk)
        ids[name] = IdentityFiles(name, role, cert, key, vid if role == "vehicle" else None, sk)
    return Bundle(base, mission, list(vids), ca_cert, ca_key, acl_file, ids)
