"""Gaze datagrams from the HMD on UDP loopback: the documented format, crop coordinates, bad datagrams."""

from __future__ import annotations

import math
import queue
import struct

import pytest

from services.master.rigs.hardware.gaze_udp import DATAGRAM_BYTES, GazeSource, encode_datagram, parse_datagram
from services.master.rigs.hardware.settings import CameraSettings
from services.master.rigs.hardware.source import DeviceError
from tests.conftest import wait_until
from tests.master.hardware.fakes import FakeHMD, collect


def test_the_documented_datagram() -> None:
    d = encode_datagram(7, (700.25, 500.5), (800.75, 430.0), True, 0.5)
    assert len(d) == DATAGRAM_BYTES == 32
    assert d[:4] == b"M2RG" and d[4] == 1 and d[5] == 1 and d[6:8] == b"\0\0"
    assert struct.unpack("<I5f", d[8:]) == (7, 700.25, 500.5, 800.75, 430.0, 0.5)
    assert parse_datagram(d) == (7, (700.25, 500.5), (800.75, 430.0), True, 0.5)


@pytest.fixture
def gaze():
    inbox: queue.Queue = queue.Queue()
    source = GazeSource("127.0.0.1", 0, CameraSettings(), inbox)
    source.open()
    source.start()
    hmd = FakeHMD(source.address[1])
    yield source, inbox, hmd
    hmd.close()
    source.stop()
    source.join()


def test_gaze_moves_into_each_eyes_global_view_exactly(gaze) -> None:
    _source, inbox, hmd = gaze
    # Crop corners: left [678, 428] − 128 = (550, 300); right [756, 428] − 128 = (628, 300).
    hmd.send(encode_datagram(0, (700.25, 500.5), (800.75, 430.0), True, 0.75))
    hmd.send(encode_datagram(1, (550.0, 300.0), (883.5, 555.5), True, 1.0))
    hmd.send(encode_datagram(2, (math.nan, math.nan), (math.nan, math.nan), False, 0.0))  # a blink
    samples = collect(inbox, 3)
    assert [s.stream for s in samples] == ["gaze"] * 3
    g0, g1, g2 = (s.data for s in samples)
    assert (g0.left_px.x_px, g0.left_px.y_px, g0.right_px.x_px, g0.right_px.y_px) == (
        150.25,
        200.5,
        172.75,
        130.0,
    )
    assert g0.valid and g0.confidence == 0.75
    assert (g1.left_px.x_px, g1.left_px.y_px, g1.right_px.x_px, g1.right_px.y_px) == (0.0, 0.0, 255.5, 255.5)
    assert not g2.valid and not g2.HasField("left_px")
    stamps = [s.capture_mono_ns for s in samples]
    assert stamps == sorted(stamps) and all(s.capture_wall_ns > 0 for s in samples)


def test_with_full_frames_gaze_stays_in_frame_pixels() -> None:
    inbox: queue.Queue = queue.Queue()
    source = GazeSource("127.0.0.1", 0, CameraSettings(full_frames=True), inbox)
    source.open()
    source.start()
    hmd = FakeHMD(source.address[1])
    try:
        hmd.send(encode_datagram(0, (700.25, 500.5), (800.75, 430.0), True, 0.75))
        (sample,) = collect(inbox, 1)
    finally:
        hmd.close()
        source.stop()
        source.join()
    assert (sample.data.left_px.x_px, sample.data.right_px.y_px) == (700.25, 430.0)


def test_malformed_datagrams_are_counted_by_reason_and_good_ones_still_pass(gaze) -> None:
    source, inbox, hmd = gaze
    good = encode_datagram(0, (600.0, 400.0), (700.0, 400.0), True, 0.9)
    hmd.send(b"hello")
    hmd.send(b"XXXX" + good[4:])
    hmd.send(good[:4] + b"\x02" + good[5:])
    hmd.send(encode_datagram(1, (600.0, 400.0), (700.0, 400.0), True, 1.5))
    hmd.send(encode_datagram(2, (math.inf, 400.0), (700.0, 400.0), True, 0.5))
    hmd.send(good + b"\0")
    hmd.send(encode_datagram(3, (600.0, 400.0), (700.0, 400.0), True, 0.9))
    hmd.send(encode_datagram(9, (600.0, 400.0), (700.0, 400.0), True, 0.9))  # 4..8 lost on the way
    samples = collect(inbox, 2)
    assert [s.data.left_px.x_px for s in samples] == [50.0, 50.0]
    assert wait_until(lambda: source.stats["bad_size"] == 2)
    assert source.stats["bad_magic"] == 1 and source.stats["bad_version"] == 1
    assert source.stats["bad_values"] == 2
    assert source.stats["lost"] == 5 and source.stats["messages"] == 2


def test_a_port_in_use_is_named(gaze) -> None:
    source, _, _ = gaze
    with pytest.raises(DeviceError, match=f"gaze: UDP port {source.address[1]} on 127.0.0.1 is in use"):
        GazeSource("127.0.0.1", source.address[1], CameraSettings(), queue.Queue()).open()
