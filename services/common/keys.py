"""The one place that builds and parses m2r's Zenoh keys. The key space is documented in proto/KEYS.md.

m2r/<fleet>/master/<station>/<stream>                  demo streams (joints, wrench, gaze, stereo, events)
m2r/<fleet>/master/<station>/spool/<episode>/<stream>  the master's spool, a queryable for resends
m2r/<fleet>/ingest/ack/<station>                       acknowledgements of committed episodes
m2r/<fleet>/models/<policy>/announce                   model version announcements
m2r/<fleet>/models/<policy>/<version>/<file>           model files, a queryable
m2r/<fleet>/models/<policy>/alias/<alias>              alias changes (promote, rollback), also a queryable
m2r/<fleet>/robot/<robot>/status                       robot status
m2r/<fleet>/alive/<role>/<id>                          liveliness tokens
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from services.common.errors import M2RError

ROOT = "m2r"

# Stream names on the wire, in the order of the m2r.v1.Stream enum values 1..5.
STREAMS: tuple[str, ...] = ("joints", "wrench", "gaze", "stereo", "events")
ROLES: tuple[str, ...] = ("router", "master", "ingest", "trainer", "robot", "dashboard")

# One key chunk: no '/', and none of Zenoh's wildcard or verbatim characters (* $ # ?).
_CHUNK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


class KeySpaceError(M2RError):
    """A name that cannot be a key chunk, or a key outside the m2r key space."""


def check_name(what: str, value: str) -> str:
    """Return `value` if it can be one key chunk, else raise naming `what`."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise KeySpaceError(
            f"{what} {value!r} is not a valid name: use 1-64 letters, digits, '_', '.', '-', "
            "starting with a letter or digit"
        )
    return value


def check_stream(stream: str) -> str:
    if stream not in STREAMS:
        raise KeySpaceError(f"unknown stream {stream!r}: expected one of {', '.join(STREAMS)}")
    return stream


@dataclass(frozen=True)
class FleetKeys:
    """Key builders for one fleet; every service builds its keys through one of these."""

    fleet: str = "default"

    def __post_init__(self) -> None:
        check_name("fleet", self.fleet)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.fleet}"

    # -- master streams -------------------------------------------------------------------------------
    def master_stream(self, station: str, stream: str) -> str:
        return f"{self.prefix}/master/{check_name('station', station)}/{check_stream(stream)}"

    def all_master_streams(self) -> str:
        """Every demo stream of every station (one chunk each, so the spool is not matched)."""
        return f"{self.prefix}/master/*/*"

    def parse_master_stream(self, key: str) -> tuple[str, str]:
        """(station, stream) of a demo-stream key; raises for anything else, unknown streams included."""
        parts = key.split("/")
        if len(parts) != 5 or parts[0] != ROOT or parts[1] != self.fleet or parts[2] != "master":
            raise KeySpaceError(f"key {key!r} is not a demo stream of fleet {self.fleet!r}")
        return check_name("station", parts[3]), check_stream(parts[4])

    def spool(self, station: str, episode_uid: str, stream: str) -> str:
        return (
            f"{self.prefix}/master/{check_name('station', station)}/spool/"
            f"{check_name('episode', episode_uid)}/{check_stream(stream)}"
        )

    def spool_queryable(self, station: str) -> str:
        return f"{self.prefix}/master/{check_name('station', station)}/spool/**"

    # -- ingest -----------------------------------------------------------------------------------------
    def ack(self, station: str) -> str:
        return f"{self.prefix}/ingest/ack/{check_name('station', station)}"

    def ingest_status(self) -> str:
        return f"{self.prefix}/ingest/status"

    # -- models -----------------------------------------------------------------------------------------
    def model_announce(self, policy: str) -> str:
        return f"{self.prefix}/models/{check_name('policy', policy)}/announce"

    def model_file(self, policy: str, version: str, path: str) -> str:
        return f"{self.prefix}/models/{check_name('policy', policy)}/{check_name('version', version)}/{path}"

    def model_files(self, policy: str, version: str = "*") -> str:
        version = version if version == "*" else check_name("version", version)
        return f"{self.prefix}/models/{check_name('policy', policy)}/{version}/**"

    def model_alias(self, policy: str, alias: str) -> str:
        """Where a change of `alias` is put, and asked for. "alias" is never a version's name (v0001,
        v0002, ...), so no version's file queryable (declared per version) answers for it."""
        return f"{self.prefix}/models/{check_name('policy', policy)}/alias/{check_name('alias', alias)}"

    def model_aliases(self, policy: str) -> str:
        """Every alias of `policy`: the registry server's queryable."""
        return f"{self.prefix}/models/{check_name('policy', policy)}/alias/*"

    # -- robot and liveliness ---------------------------------------------------------------------------
    def robot_status(self, robot_id: str) -> str:
        return f"{self.prefix}/robot/{check_name('robot', robot_id)}/status"

    def alive(self, role: str, ident: str) -> str:
        if role not in ROLES:
            raise KeySpaceError(f"unknown role {role!r}: expected one of {', '.join(ROLES)}")
        return f"{self.prefix}/alive/{role}/{check_name('id', ident)}"

    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"
