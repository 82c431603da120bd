"""What the writer thread receives from the network side, and what it needs of the network."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


class Transport(Protocol):
    """What the ingestor needs from the network (services/ingest/service.py implements it on Zenoh)."""

    def request_resend(
        self, station: str, episode_uid: str, stream: str, request: bytes, query_id: int
    ) -> None:
        """Send a ResendRequest; replies come back as `Reply` items, then one `QueryDone`."""

    def publish_ack(self, station: str, ack: bytes) -> None: ...

    def declare_key(self, key: str) -> None:
        """A demo-stream key samples keep arriving on (one that passed parse_stream_key): declared to the
        network so each sample on it is delivered by the key's id instead of being matched anew."""

    def is_connected(self) -> bool:
        """Whether the ingest's session reaches a router now (no abandoning while it does not)."""


@dataclass(frozen=True)
class Live:
    """A sample received on a demo-stream key."""

    key: str
    encoding: str
    payload: bytes


@dataclass(frozen=True)
class Reply:
    """One reply to a resend query (or its error)."""

    station: str
    episode_uid: str
    stream: str
    query_id: int
    encoding: str = ""
    payload: bytes = b""
    error: str = ""  # a ReplyError's text; payload is then empty


@dataclass(frozen=True)
class QueryDone:
    """A resend query is finished: every reply it will get has been enqueued before this."""

    station: str
    episode_uid: str
    stream: str
    query_id: int


@dataclass(frozen=True)
class Alive:
    """A station's master liveliness token appeared (True) or went away (False)."""

    station: str
    alive: bool
