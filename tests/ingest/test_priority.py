"""The writer thread's priority (`[ingest] writer_nice`): only it is raised, and a refusal is survived."""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

import pytest

from services.ingest import service as service_module
from services.ingest.shard_writer import io_thread_native_ids
from tests.ingest.conftest import running_ingest


def nice_of(tid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, tid)


def test_only_the_writer_thread_takes_writer_nice(router, tmp_path: Path) -> None:
    own = nice_of(threading.get_native_id())
    target = min(own + 3, 19)  # a higher nice value needs no privilege
    with running_ingest(router.endpoint, tmp_path, writer_nice=target) as ingest:
        writer = ingest._thread.native_id
        assert ingest.writer_nice == target == nice_of(writer)
        helpers = ingest._ingestor.commit_thread_native_ids + io_thread_native_ids()
        assert helpers and all(nice_of(t) == own for t in helpers), [nice_of(t) for t in helpers]
    assert nice_of(threading.get_native_id()) == own


@pytest.fixture
def refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """setpriority refused, as for a user without CAP_SYS_NICE."""

    def refuse(*_args) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(service_module.os, "setpriority", refuse)


@pytest.mark.usefixtures("refused")
def test_a_refused_priority_leaves_the_ingest_running_and_says_why(
    router, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    own = nice_of(threading.get_native_id())
    with (
        caplog.at_level(logging.WARNING, "m2r.ingest"),
        running_ingest(router.endpoint, tmp_path, writer_nice=own - 5) as ingest,
    ):
        assert ingest.writer_nice == own == nice_of(ingest._thread.native_id)
        assert ingest.status().ingest_id  # it runs
    assert any("writer_nice" in r.getMessage() and "not permitted" in r.getMessage() for r in caplog.records)


@pytest.mark.usefixtures("refused")
def test_the_default_priority_refused_is_an_info_line_not_a_warning(
    router, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, "m2r.ingest"), running_ingest(router.endpoint, tmp_path) as ingest:
        assert ingest.writer_nice == nice_of(ingest._thread.native_id)
    said = [r for r in caplog.records if "writer_nice" in r.getMessage()]
    assert said and all(r.levelno == logging.INFO for r in said)
