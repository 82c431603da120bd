"""The foot pedal: input_event records from a fake evdev device, and the episodes its presses make."""

from __future__ import annotations

import queue
import threading
import time

import pytest

from m2r.v1 import events_pb2
from services.master.rigs.hardware import HardwareRig
from services.master.rigs.hardware.keycodes import EV_KEY, KEY_CODES
from services.master.rigs.hardware.pedal import INPUT_EVENT, KEY_REPEAT, PedalSource, encode_event, key_press
from services.master.rigs.hardware.settings import PedalSettings
from services.master.rigs.hardware.source import DeviceError
from services.master.settings import MasterSettings
from tests.master.hardware.fakes import PtyDevice, collect

A, B, C, D = (KEY_CODES[k] for k in ("KEY_A", "KEY_B", "KEY_C", "KEY_D"))
Subtask = events_pb2.Subtask


def test_the_input_event_record() -> None:
    assert INPUT_EVENT.size == 24
    record = encode_event(EV_KEY, B, 1, sec=5, usec=7)
    assert INPUT_EVENT.unpack(record) == (5, 7, EV_KEY, B, 1)
    assert len(key_press(B)) == 4 * 24


def test_presses_come_out_in_order_without_releases_repeats_or_bounces() -> None:
    pedal = PtyDevice()
    inbox: queue.Queue = queue.Queue()
    source = PedalSource(pedal.path, inbox, debounce_s=0.05)
    source.open()
    source.start()
    try:
        pedal.write(key_press(A))
        time.sleep(0.1)
        held = (
            encode_event(EV_KEY, B, 1) + encode_event(EV_KEY, B, KEY_REPEAT) * 3 + encode_event(EV_KEY, B, 0)
        )
        pedal.write(held[:30])  # a record split across reads
        time.sleep(0.02)
        pedal.write(held[30:] + encode_event(4, 4, 0x7001E))  # and an MSC_SCAN, ignored
        time.sleep(0.1)
        pedal.write(key_press(C) + key_press(C))  # a bounce: the second press 0 ms later
        time.sleep(0.1)
        pedal.write(key_press(B))
        presses = collect(inbox, 5, timeout_s=0.3)
    finally:
        source.stop()
        source.join()
        pedal.close()
    assert [p.code for p in presses] == [A, B, C, B]
    assert source.stats["bounces"] == 1
    stamps = [p.capture_mono_ns for p in presses]
    assert stamps == sorted(stamps)


def test_a_missing_pedal_is_named() -> None:
    with pytest.raises(DeviceError, match="pedal: /dev/input/nope does not exist"):
        PedalSource("/dev/input/nope", queue.Queue()).open()


def pedal_only(pedal: PtyDevice, **keys: str) -> HardwareRig:
    s = MasterSettings(rig="hardware")
    hw = s.hardware
    hw.encoders.enabled = hw.force_torque.enabled = hw.gaze.enabled = hw.camera.enabled = False
    hw.pedal = PedalSettings(device=pedal.path, debounce_s=0.0, **keys)
    hw.merge_window_s = 0.01
    return HardwareRig(s)


def press_later(pedal: PtyDevice, codes: list[int], gap_s: float = 0.03) -> threading.Thread:
    def run() -> None:
        for code in codes:
            time.sleep(gap_s)
            pedal.write(key_press(code))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def boundaries(samples) -> list[int]:
    return [s.data.subtask.subtask for s in samples if s.stream == "events"]


@pytest.mark.parametrize(
    ("keys", "presses", "success"),
    [
        ({}, [B, C, A, B, D, B, B, C], True),  # idle presses other than start are ignored; extra nexts too
        ({"fail_key": "KEY_D"}, [A, B, B, D], False),
        ({"start_key": "KEY_A", "next_key": "KEY_A", "end_key": "KEY_A"}, [A, A, A, A], True),  # one pedal
    ],
)
def test_presses_make_an_episode_with_its_subtasks_in_order(keys, presses, success) -> None:
    pedal = PtyDevice()
    rig = pedal_only(pedal, **keys)
    assert rig.rates_hz == {}
    rig.connect()
    try:
        operator = press_later(pedal, presses)
        episode = next(rig.episodes())
        samples = list(episode)
        operator.join()
    finally:
        rig.disconnect()
        pedal.close()
    assert boundaries(samples) == [
        Subtask.SUBTASK_GRASP_BOTTLE,
        Subtask.SUBTASK_GRASP_CAP,
        Subtask.SUBTASK_ROTATE,
    ]
    assert samples[0].capture_mono_ns == episode.start_mono_ns
    stamps = [s.capture_mono_ns for s in samples]
    assert stamps == sorted(stamps) and len(set(stamps)) == 3
    assert all(s.capture_wall_ns for s in samples)
    assert episode.task_success is success and episode.ended_by == ("end" if success else "fail")


def test_stop_ends_the_wait_for_the_pedal() -> None:
    pedal = PtyDevice()
    rig = pedal_only(pedal)
    try:
        for _ in range(2):  # and a rig connects again after a disconnect
            rig.connect()
            threading.Timer(0.1, rig.stop).start()
            assert list(rig.episodes()) == []
            rig.disconnect()
    finally:
        rig.disconnect()
        pedal.close()
