"""The ingest's threads' priority (`[ingest] nice`): the writer, commit and shard I/O threads are raised,
Zenoh's are not, and a refusal is survived."""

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


def thread_ids() -> set[int]:
    return {int(t) for t in os.listdir("/proc/self/task")}


def zenoh_threads() -> list[int]:
    """Zenoh's runtime threads (named rx-0, tx-0, app-0, net-0, ...; one runtime per process)."""
    names = {t: Path(f"/proc/self/task/{t}/comm").read_text().strip() for t in thread_ids()}
    return [t for t, name in names.items() if name.split("-")[0] in {"rx", "tx", "app", "net", "acc"}]


def test_the_ingest_threads_take_nice_and_zenoh_threads_do_not(router, tmp_path: Path) -> None:
    own = nice_of(threading.get_native_id())
    target = min(own + 3, 19)  # a higher nice value needs no privilege
    before = thread_ids()
    with running_ingest(router.endpoint, tmp_path, nice=target) as ingest:
        writer = ingest._thread.native_id
        assert ingest.nice == target == nice_of(writer)
        # The I/O pool is per process: a test before this one may have started it at another priority.
        io = [t for t in io_thread_native_ids() if t not in before]
        commit = ingest._ingestor.commit_thread_native_ids
        assert commit and all(nice_of(t) == target for t in commit + io), [nice_of(t) for t in commit + io]
        zenoh = zenoh_threads()
        assert zenoh and all(nice_of(t) == own for t in zenoh)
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
        running_ingest(router.endpoint, tmp_path, nice=own - 5) as ingest,
    ):
        assert ingest.nice == own == nice_of(ingest._thread.native_id)
        assert ingest.status().ingest_id  # it runs
    said = [r.getMessage() for r in caplog.records]
    assert any("[ingest] nice" in m and "not permitted" in m for m in said), said


@pytest.mark.usefixtures("refused")
def test_the_default_priority_refused_is_an_info_line_not_a_warning(
    router, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, "m2r.ingest"), running_ingest(router.endpoint, tmp_path) as ingest:
        assert ingest.nice == nice_of(ingest._thread.native_id)
    said = [r for r in caplog.records if "[ingest] nice" in r.getMessage()]
    assert said and all(r.levelno == logging.INFO for r in said)
