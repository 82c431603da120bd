"""IngestService start-up: whatever stops the writer thread from starting, start() returns and says why."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from services.common.config import CommonConfig, ServiceConfig, ZenohSettings
from services.common.errors import M2RError
from services.ingest.catalog import CATALOG_FILE, Catalog, CatalogError, EpisodeRecord, record_to_metadata
from services.ingest.counters import Counters
from services.ingest.ingestor import Ingestor
from services.ingest.service import IngestService
from services.ingest.settings import IngestSettings
from services.ingest.shard_writer import ShardWriter, final_path, partial_path

UID = "ab" * 16


class NoNetwork:
    def request_resend(self, *_args) -> None:
        pass

    def publish_ack(self, *_args) -> None:
        pass

    def declare_key(self, _key: str) -> None:
        pass

    def is_connected(self) -> bool:
        return True


def _config() -> ServiceConfig[IngestSettings]:
    # A peer with nothing to connect to opens at once: these tests never get past the writer's start.
    return ServiceConfig(
        CommonConfig(fleet="t", zenoh=ZenohSettings(mode="peer", connect=[])), IngestSettings()
    )


def _start_in_time(service: IngestService, timeout_s: float = 30.0) -> BaseException | None:
    """What service.start() raised (None if it returned); fails the test if it does not return in time."""
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            service.start()
        except BaseException as e:
            outcome.append(e)
        else:
            outcome.append(None)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert outcome, f"IngestService.start() did not return within {timeout_s} s"
    return outcome[0]


def _committed_shard(home: Path) -> EpisodeRecord:
    """One finished shard with its catalog row, as a commit leaves them."""
    shards = home / "shards"
    record = EpisodeRecord(
        UID, "st-1", "committed", messages=0, bytes=0, sha256="", path="", committed_wall_ns=10**18
    )
    writer = ShardWriter(partial_path(shards, "st-1", UID), chunk_bytes=4096)
    shard = writer.finish(record_to_metadata(record), final_path(shards, "st-1", UID))
    record.bytes, record.sha256 = shard.size_bytes, shard.sha256
    record.path = str(final_path(shards, "st-1", UID).relative_to(home))
    with Catalog.open(home) as catalog:
        catalog.insert(record)
        for i in range(300):  # enough rows for the table to span many pages
            catalog.insert(EpisodeRecord(f"{i:032x}", "st-2", "committed", 1, 1, "0" * 64, "x", i))
    return record


def _damage(path: Path) -> None:
    """Overwrite the start of every page past the first two: the schema reads, the rows do not."""
    data = bytearray(path.read_bytes())
    for offset in range(2 * 4096, len(data), 4096):
        data[offset : offset + 100] = b"\xff" * 100
    path.write_bytes(bytes(data))


def _ingestor(home: Path) -> Ingestor:
    return Ingestor(IngestSettings(chunk_bytes=4096), "t", home, NoNetwork(), Counters(), ingest_id="test")


def test_a_damaged_catalog_fails_the_start_naming_the_file_and_how_to_get_it_back(tmp_path: Path) -> None:
    _committed_shard(tmp_path)
    _damage(tmp_path / CATALOG_FILE)
    error = _start_in_time(IngestService(_config(), home=tmp_path))
    assert isinstance(error, M2RError), error
    message = str(error)
    assert str(tmp_path / CATALOG_FILE) in message and "malformed" in message
    assert "restore it from a backup" in message and "rebuilds the catalog" in message


def test_the_catalog_rebuilt_as_the_damage_message_says_has_the_rows_back(tmp_path: Path) -> None:
    original = _committed_shard(tmp_path)
    _damage(tmp_path / CATALOG_FILE)
    with pytest.raises(CatalogError, match="move it aside with its -wal and -shm files"):
        _ingestor(tmp_path).start()
    aside = tmp_path / "damaged"
    aside.mkdir()
    for path in tmp_path.glob(f"{CATALOG_FILE}*"):
        path.rename(aside / path.name)
    ingestor = _ingestor(tmp_path)
    ingestor.start()
    ingestor.shutdown()
    with Catalog.open_readonly(tmp_path) as catalog:
        rebuilt = catalog.get(UID)
    assert rebuilt is not None and rebuilt.sha256 == original.sha256 and rebuilt.path == original.path


def test_a_catalog_that_is_not_a_database_says_so(tmp_path: Path) -> None:
    (tmp_path / CATALOG_FILE).write_bytes(b"not a database at all" * 200)
    with pytest.raises(CatalogError, match="restore it from a backup") as info:
        Catalog.open(tmp_path)
    assert str(tmp_path / CATALOG_FILE) in str(info.value)


def test_any_error_in_the_writer_start_up_is_raised_from_start(tmp_path: Path, monkeypatch) -> None:
    def broken(_self) -> None:
        raise RuntimeError("a bug in the start-up")

    monkeypatch.setattr(Ingestor, "start", broken)
    error = _start_in_time(IngestService(_config(), home=tmp_path))
    assert isinstance(error, M2RError) and "a bug in the start-up" in str(error), error
    assert isinstance(error.__cause__, RuntimeError)
