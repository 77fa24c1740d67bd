"""Mission configuration: TOML loading, layering, overrides and validation (the schema is
:mod:`sprayswarm.config_schema`, whose models are importable from here too).

A mission file is TOML. Every field has a description; where the paper has a
symbol for it, the description starts with that symbol. Layering: defaults (this
schema), then the mission file, then CLI overrides (``--set section.field=value``).

:func:`load_mission` raises :class:`ConfigError` whose message is one line naming
the file, the field and what was expected; entry points print it and exit 2.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from .config_schema import (  # noqa: F401 - the schema's models, importable from here as before
    MAX_VEHICLE_ID,
    ConfigError,
    Control,
    Domain,
    Geo,
    LinkFaults,
    Mission,
    Plume,
    Run,
    Sensors,
    Source,
    Spray,
    Topology,
    Vehicle,
    VehicleModel,
    _FieldError,
)

__all__ = [
    "ConfigError",
    "Mission",
    "load_mission",
    "config_files",
    "load_mission_text",
    "apply_overrides",
    "mission_to_toml",
]


def _format_validation_error(src: str, err: ValidationError) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
    msg = first["msg"]
    ctx = first.get("ctx") or {}
    inner = ctx.get("error")
    if isinstance(inner, _FieldError):
        loc = inner.field
        msg = inner.problem
    elif first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "required field is missing"
    msg = msg.removeprefix("Value error, ")
    extra = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    got = first.get("input")
    got_s = ""
    if first["type"] not in ("missing", "extra_forbidden") and not isinstance(got, (dict, list)):
        got_s = f", got {got!r}"
    return f"{src}: {loc}: {msg}{got_s}{extra}"


def load_mission_text(text: str, source: str = "<string>", overrides: list[str] | None = None) -> Mission:
    """Parse and validate a mission from TOML text. ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: invalid TOML: {e}") from None
    if overrides:
        data = apply_overrides(data, overrides, source)
    try:
        return Mission.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_validation_error(source, e)) from None


def load_mission(path: str | Path, overrides: list[str] | None = None) -> Mission:
    """Load a mission TOML file; raises :class:`ConfigError` with a one-line message."""
    p = Path(path)
    data = _read_layered(p, seen=())
    if overrides:
        data = apply_overrides(data, overrides, str(p))
    try:
        return Mission.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_validation_error(str(p), e)) from None


def _read_layered(p: Path, seen: tuple[Path, ...], files: list[Path] | None = None) -> dict[str, Any]:
    """Read ``p``; a top-level ``extends = "other.toml"`` (relative to ``p``) is loaded first
    and ``p``'s tables are merged over it, key by key. Arrays of tables replace. ``files``
    collects every file read, ``p`` first, resolved."""
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, expected a TOML file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: cannot read: {e}") from None
    if files is not None:
        files.append(p.resolve())
    if p.suffix == ".json":  # a resolved mission (written by `run` as mission.json)
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{p}: invalid JSON: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: expected a JSON object")
        return data
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {e}") from None
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{p}: extends: expected a file name string")
    bp = (p.parent / base).resolve()
    if bp in seen:
        raise ConfigError(f"{p}: extends: circular reference to {bp}")
    if not bp.exists():  # named here: the missing base alone would not say which file wants it
        raise ConfigError(f"{p}: extends: {bp}: file not found")
    return _merge(_read_layered(bp, seen + (p.resolve(),), files), data)


def config_files(path: str | Path) -> list[Path]:
    """``path`` and every file it ``extends``, in that order, resolved: the files a mission is
    read from, which a command that writes configs must not overwrite. Raises
    :class:`ConfigError` as :func:`load_mission` does."""
    files: list[Path] = []
    _read_layered(Path(path), (), files)
    return files


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = _deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = _deepcopy(v)
    return out


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str = "<cli>") -> dict[str, Any]:
    """Apply ``section.field=value`` overrides (value parsed as TOML, else a string)."""
    data = _deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected section.field=value")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if isinstance(node, list):
                raise ConfigError(f"--set {item}: {part} is an array; expected a table (an array is set whole: "
                                  f"{part}=[...])")
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item}: {part} is not a table")
        node[parts[-1]] = value
    return data


def _deepcopy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _deepcopy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deepcopy(v) for v in d]
    return d


def _drop_none(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _drop_none(v) for k, v in o.items() if v is not None}
    if isinstance(o, list):
        return [_drop_none(v) for v in o]
    return o


def mission_to_toml(m: Mission) -> str:
    """The fully resolved mission as TOML (no ``extends``), e.g. to serve it to agents.

    ``load_mission_text(mission_to_toml(m)) == m``. ``None`` fields are omitted (they mean
    the default); infinities are TOML ``inf``."""
    import tomli_w

    return tomli_w.dumps(_drop_none(m.model_dump(mode="python")))


def mission_sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def json_schema() -> dict[str, Any]:
    """The JSON schema of a mission file (exported to ``config/schema.json``)."""
    return Mission.model_json_schema()
