"""The retraining service outlives a pass that fails outside the trainer's own errors: a full disk while
a checkpoint or a version is written, a torch RuntimeError (out of memory). The attempt is recorded as
failed, as an M2RError's is, and the watch loop goes on."""

from __future__ import annotations

import errno
import json
import logging
import threading
from pathlib import Path

import pytest

from services.common.config import CommonConfig, ServiceConfig
from services.common.errors import ConfigError
from trainer import service as service_mod
from trainer.service import TrainerService
from trainer.settings import TrainerSettings

POLICY = "bottle-cap"
UIDS = ["ep-0001", "ep-0002"]


def service(home: Path, **settings) -> TrainerService:
    s = TrainerSettings(profile="smoke", subtasks=["GraspBottle"], min_new_episodes=1, **settings)
    svc = TrainerService(ServiceConfig(CommonConfig(fleet="trainer-test"), s), home=home)
    svc.new_episodes = lambda: (list(UIDS), list(UIDS), "")  # no catalog needed: two new episodes
    return svc


@pytest.mark.parametrize(
    ("error", "named"),
    [
        (OSError(errno.ENOSPC, "No space left on device"), "No space left on device"),
        (RuntimeError("CUDA out of memory"), "CUDA out of memory"),
        (ConfigError("a bad profile"), "a bad profile"),
    ],
)
def test_a_pass_that_raises_is_recorded_as_failed(
    home: Path, monkeypatch: pytest.MonkeyPatch, caplog, error: Exception, named: str
) -> None:
    def fail(_request):
        raise error

    monkeypatch.setattr(service_mod, "run_training", fail)
    with caplog.at_level(logging.ERROR, logger="m2r.trainer.service"):
        result = service(home).run_pass()
    assert result.outcome == "failed" and named in result.reason and result.new_episodes == 2
    state = json.loads((home / "trainer" / f"{POLICY}.json").read_text())
    assert state["last_attempt"]["outcome"] == "failed" and state["last_attempt"]["uids"] == UIDS
    assert any(named in r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR)


def test_the_watch_loop_keeps_watching_after_a_pass_fails(
    home: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = service(home, poll_s=0.05)
    stop = threading.Event()
    errors = [OSError(errno.ENOSPC, "No space left on device"), RuntimeError("out of memory")]
    passes: list[str] = []

    def train(_request):
        passes.append("train")
        if len(passes) == 2:
            stop.set()
        raise errors[len(passes) - 1]

    monkeypatch.setattr(service_mod, "run_training", train)
    svc.watch(stop)
    assert passes == ["train", "train"] and svc.passes == 2


def test_the_watch_loop_keeps_watching_when_recording_an_attempt_fails(
    home: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Even the state file cannot be written (the disk is full): logged, and the next pass comes."""
    svc = service(home, poll_s=0.05)
    stop = threading.Event()

    def out_of_memory(_request):
        raise RuntimeError("out of memory")

    def full(*_a) -> None:
        if svc.passes == 2:
            stop.set()
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(service_mod, "run_training", out_of_memory)
    monkeypatch.setattr(svc, "_write_state", full)
    svc.watch(stop)
    assert svc.passes == 2
