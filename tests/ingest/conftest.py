"""Fixtures of the ingest tests: an M2R_HOME per test and an in-process ingest on the `router` fixture."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.common.config import CommonConfig, ServiceConfig, ZenohSettings
from services.ingest.catalog import Catalog, EpisodeRecord
from services.ingest.service import IngestService
from services.ingest.settings import IngestSettings
from tests.conftest import wait_until

FLEET = "test"
# Small enough that a test episode spans several chunks, and quick timing rules.
FAST = {"chunk_bytes": 4096, "resend_retry_s": 0.2, "status_period_s": 0.2, "abandon_after_s": 30.0}


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path = tmp_path / "m2r-home"
    path.mkdir()
    monkeypatch.setenv("M2R_HOME", str(path))
    return path


def ingest_config(endpoint: str, **settings) -> ServiceConfig[IngestSettings]:
    return ServiceConfig(
        CommonConfig(fleet=FLEET, zenoh=ZenohSettings(connect=[endpoint])),
        IngestSettings(**{**FAST, **settings}),
    )


@contextlib.contextmanager
def running_ingest(endpoint: str, home: Path, **settings) -> Iterator[IngestService]:
    with IngestService(ingest_config(endpoint, **settings), home=home) as service:
        yield service


def wait_committed(home: Path, uids, timeout_s: float = 20.0) -> dict[str, EpisodeRecord]:
    """Wait until every uid has a catalog row; return the rows."""
    found: dict[str, EpisodeRecord] = {}

    def done() -> bool:
        if not (home / "catalog.sqlite").exists():
            return False
        with Catalog.open_readonly(home) as catalog:
            for uid in uids:
                if uid not in found and (record := catalog.get(uid)) is not None:
                    found[uid] = record
        return len(found) == len(set(uids))

    assert wait_until(done, timeout_s, interval_s=0.05), f"not committed: {set(uids) - set(found)}"
    return found


def replace_settings(cfg: ServiceConfig[IngestSettings], **changes) -> ServiceConfig[IngestSettings]:
    return ServiceConfig(cfg.common, dataclasses.replace(cfg.service, **changes))
