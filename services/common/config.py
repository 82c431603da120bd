"""TOML configuration validated into typed dataclasses.

One file may configure several services: top-level `fleet`, `[zenoh]`, and one section per service
(`[router]`, `[master]`, ...). A command validates the common part and its own section completely; any
unknown key anywhere is an error that names it. Range and choice limits live on the dataclass fields:

    rate_hz: float = field(default=100.0, metadata=limits(min=0.1, max=10_000))
"""

from __future__ import annotations

import dataclasses
import importlib
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from services.common.errors import ConfigError

T = TypeVar("T")

# Every section a config file may hold, and the dataclass ("module:Class") that validates it. Any command
# given a file validates all of it, so a typo in [master] is caught even by `m2r router --config`.
SECTIONS: dict[str, str | None] = {
    "router": "services.router.settings:RouterSettings",
    "master": "services.master.settings:MasterSettings",
    "ingest": "services.ingest.settings:IngestSettings",
    "dashboard": "services.dashboard.settings:DashboardSettings",
    "trainer": "trainer.settings:TrainerSettings",
    "robot": "services.robot.settings:RobotSettings",
    "calibrate": None,
}


def limits(*, min: float | None = None, max: float | None = None, choices: tuple | None = None) -> dict:
    """Field metadata checked by the loader: numeric bounds (inclusive) or allowed values."""
    return {"min": min, "max": max, "choices": choices}


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {path} is not valid TOML: {e}") from None
    except OSError as e:  # a directory, no permission, an I/O error
        raise ConfigError(f"cannot read config file {path}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {path} is not UTF-8 text (byte {e.start}: {e.reason})") from None


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str = "") -> T:
    """Build dataclass `cls` from `data`, checking keys, types and limits; errors name the dotted key."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'config'}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            raise ConfigError(
                f"unknown key {_dotted(where, key)!r}; known keys here: {', '.join(sorted(fields)) or 'none'}"
            )
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], _dotted(where, name), f.metadata)
    return cls(**kwargs)


def _dotted(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _convert(hint: Any, value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return from_mapping(hint, value, key)
    if origin in (types.UnionType, typing.Union):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None and len(options) < len(typing.get_args(hint)):
            return None
        return _convert(options[0], value, key, meta)
    if origin is typing.Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{key} = {value!r}: must be one of {', '.join(map(repr, allowed))}")
        return value
    if origin in (list, tuple):
        (item,) = typing.get_args(hint)[:1]
        if not isinstance(value, list):
            raise ConfigError(f"{key} = {value!r}: expected a list")
        items = [_convert(item, v, f"{key}[{i}]", {}) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        _, item = typing.get_args(hint)
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} = {value!r}: expected a table")
        return {k: _convert(item, v, f"{key}.{k}", meta) for k, v in value.items()}
    return _check_scalar(hint, value, key, meta)


def _check_scalar(hint: Any, value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    # TOML's bool is an int in Python: reject it where a number is expected, and vice versa.
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    elif hint is Path:
        ok = isinstance(value, str)
        value = Path(value) if ok else value
    else:
        raise ConfigError(f"{key}: unsupported field type {hint!r}")
    if not ok:
        raise ConfigError(f"{key} = {value!r}: expected {hint.__name__}, got {type(value).__name__}")
    lo, hi, choices = meta.get("min"), meta.get("max"), meta.get("choices")
    if lo is not None and value < lo:
        raise ConfigError(f"{key} = {value!r}: must be >= {lo}")
    if hi is not None and value > hi:
        raise ConfigError(f"{key} = {value!r}: must be <= {hi}")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key} = {value!r}: must be one of {', '.join(map(repr, choices))}")
    return value


@dataclasses.dataclass
class ZenohSettings:
    """How a service joins the fleet's Zenoh network (see services/common/session.py)."""

    mode: typing.Literal["client", "peer", "router"] = "client"
    # Routers to connect to; a client with none configured uses the local default router.
    connect: list[str] = dataclasses.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = dataclasses.field(default_factory=list)
    # Off by default: scouting finds every peer on the LAN, which a lab network does not want.
    multicast_scouting: bool = False
    # Same-host shared memory bypasses the size limit and the network path; off unless asked.
    shared_memory: bool = False
    # Largest message the transport accepts, bytes (one stereo pair at 720p is ~250 KiB).
    max_message_bytes: int = dataclasses.field(default=4 << 20, metadata=limits(min=1024, max=1 << 30))
    # How long a client waits for a router when it opens its session, s (-1: forever).
    connect_timeout_s: float = dataclasses.field(default=10.0, metadata=limits(min=-1.0))
    # Optional Zenoh json5 file (TLS, access control) that the settings above are applied on top of.
    config_file: str = ""


@dataclasses.dataclass
class CommonConfig:
    """The top level of every config file."""

    fleet: str = "default"
    zenoh: ZenohSettings = dataclasses.field(default_factory=ZenohSettings)


@dataclasses.dataclass
class ServiceConfig(typing.Generic[T]):
    common: CommonConfig
    service: T


def section_schema(section: str) -> type | None:
    target = SECTIONS[section]
    if target is None:
        return None
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def load_service_config(path: Path | None, section: str, cls: type[T]) -> ServiceConfig[T]:
    """Read `path` (None: all defaults) and validate all of it; return the common part and `[section]`."""
    data = read_toml(path) if path is not None else {}
    common = {k: v for k, v in data.items() if k not in SECTIONS}
    try:
        for name in SECTIONS.keys() & data.keys():
            schema = section_schema(name)
            if schema is None and data[name]:
                raise ConfigError(f"section [{name}] has no settings yet; remove {sorted(data[name])}")
            if schema is not None and schema is not cls:
                from_mapping(schema, data[name], name)
        return ServiceConfig(
            from_mapping(CommonConfig, common), from_mapping(cls, data.get(section, {}), section)
        )
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
