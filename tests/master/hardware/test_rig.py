"""The whole hardware rig against fake devices: one pedal-made episode, every stream, capture order."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import simplejpeg

from m2r.v1 import events_pb2
from services.common import wire
from services.common.config import from_mapping
from services.common.errors import ConfigError
from services.master.recorder import EpisodeRecorder
from services.master.rigs.hardware import HardwareRig
from services.master.rigs.hardware.encoders import encode_line
from services.master.rigs.hardware.force_torque import encode_frame
from services.master.rigs.hardware.gaze_udp import encode_datagram
from services.master.rigs.hardware.keycodes import KEY_CODES
from services.master.rigs.hardware.pedal import key_press
from services.master.rigs.hardware.source import THREAD_PREFIX, DeviceError
from services.master.settings import MasterSettings
from services.master.spool import Spool
from tests.conftest import free_port
from tests.master.hardware.fakes import FakeCapture, FakeHMD, PtyDevice, side_by_side_frame

Subtask = events_pb2.Subtask


def hw_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith(THREAD_PREFIX)]


class Station:
    """Fake devices of a whole station, each streaming at its rate from its own thread."""

    def __init__(self) -> None:
        self.board, self.ft_left, self.ft_right, self.pedal = (
            PtyDevice(),
            PtyDevice(),
            PtyDevice(),
            PtyDevice(),
        )
        self.gaze_port = free_port()
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []

    def settings(self) -> MasterSettings:
        s = MasterSettings(rig="hardware")
        s.rates_hz.stereo = 10.0
        hw = s.hardware
        hw.bottle = "C"
        hw.encoders.port = self.board.path
        hw.force_torque.ports = [self.ft_left.path, self.ft_right.path]
        hw.gaze.port = self.gaze_port
        hw.pedal.device = self.pedal.path
        hw.merge_window_s = 0.25  # these 2 cores are shared: tolerate readers starved for a while
        return s

    def _every(self, period_s: float, tick) -> None:
        def run() -> None:
            due = time.monotonic()
            for i in itertools.count():
                if self.stop.is_set():
                    return
                tick(i)
                due += period_s
                time.sleep(max(0.0, due - time.monotonic()))

        t = threading.Thread(target=run, name="fake-station", daemon=True)
        t.start()
        self.threads.append(t)

    def start(self) -> None:
        hmd = FakeHMD(self.gaze_port)
        self._every(
            0.01,
            lambda i: self.board.write(
                encode_line("left", i, [i / 1000, -1.2, 1.4, -1.7, -1.57, 0.0], 0.04)
                + encode_line("right", i, [-i / 1000, -1.9, -1.4, -1.4, 1.57, 0.0], 0.02)
            ),
        )

        def ft(i: int) -> None:
            self.ft_left.write(encode_frame("left", i, (1000 * i, 0, -2_000_000, 0, 0, 5000)))
            self.ft_right.write(encode_frame("right", i, (-1000 * i, 0, 3_000_000, 0, 0, -5000)))

        self._every(0.002, ft)
        self._every(
            1 / 120,
            lambda i: hmd.send(encode_datagram(i, (678.0, 428.0), (756.0 + i % 10, 428.0), True, 0.9)),
        )
        self.hmd = hmd

    def operate(self, codes: list[int], gap_s: float) -> None:
        def run() -> None:
            for code in codes:
                time.sleep(gap_s)
                self.pedal.write(key_press(code))

        t = threading.Thread(target=run, name="fake-operator", daemon=True)
        t.start()
        self.threads.append(t)

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join()
        self.hmd.close()
        for dev in (self.board, self.ft_left, self.ft_right, self.pedal):
            dev.close()


@pytest.fixture(scope="module")
def recorded():
    """One episode recorded from a whole fake station: (rig, episode, samples, threads after disconnect)."""
    before = set(threading.enumerate())
    station = Station()
    cameras: list[FakeCapture] = []

    def camera(device):
        cameras.append(FakeCapture(side_by_side_frame(), fps=30.0))
        return cameras[-1]

    rig = HardwareRig(station.settings(), capture_factory=camera)
    rig.connect()
    try:
        station.start()
        a, b, c = (KEY_CODES[k] for k in ("KEY_A", "KEY_B", "KEY_C"))
        station.operate([a, b, b, c], gap_s=0.35)
        episode = next(rig.episodes())
        samples = list(episode)
        stats = rig.stats()
    finally:
        rig.disconnect()
        station.close()
    left = [t for t in threading.enumerate() if t not in before]
    return rig, episode, samples, stats, left, cameras


def test_one_episode_carries_every_stream_in_capture_order(recorded) -> None:
    rig, episode, samples, stats, _, _ = recorded
    streams = {s.stream for s in samples}
    assert streams == {"joints", "wrench", "gaze", "stereo", "events"}
    stamps = [s.capture_mono_ns for s in samples]
    assert stamps == sorted(stamps)
    assert stamps[0] == episode.start_mono_ns
    assert all(s.capture_wall_ns is not None for s in samples)
    events = [s.data.subtask.subtask for s in samples if s.stream == "events"]
    assert events == [Subtask.SUBTASK_GRASP_BOTTLE, Subtask.SUBTASK_GRASP_CAP, Subtask.SUBTASK_ROTATE]
    assert episode.task_success and episode.info.bottle == "C"
    duration_s = (stamps[-1] - stamps[0]) / 1e9
    assert 0.8 < duration_s < 2.0  # three gaps of 0.35 s
    n = {s: sum(1 for x in samples if x.stream == s) for s in streams}
    assert n["joints"] > 0.6 * 100 * duration_s and n["wrench"] > 0.6 * 500 * duration_s
    assert n["gaze"] > 0.6 * 120 * duration_s and 0.6 * 10 * duration_s < n["stereo"] <= 10 * duration_s + 2
    assert rig.rates_hz == {"joints": 100.0, "wrench": 500.0, "gaze": 120.0, "stereo": 10.0}
    merge = stats["merge"]
    assert merge.get("joints_joined", 0) >= 0.9 * n["joints"]
    assert merge.get("wrench_joined", 0) >= 0.7 * n["wrench"]
    for name, counters in stats.items():
        assert not {k: v for k, v in counters.items() if k.startswith("bad_") or k == "garbage"}, name


def test_samples_carry_what_the_devices_sent(recorded) -> None:
    _, _, samples, _, _, _ = recorded
    tick_offsets = []
    for s in samples:
        if s.stream == "joints" and s.data.HasField("left") and s.data.HasField("right"):
            tick = round(s.data.left.encoder_rad[0] * 1000)
            assert list(s.data.left.encoder_rad) == [tick / 1000, -1.2, 1.4, -1.7, -1.57, 0.0]
            assert s.data.right.encoder_rad[0] == -tick / 1000 and s.data.right.gripper_m == 0.02
        if s.stream == "wrench" and s.data.HasField("left") and s.data.HasField("right"):
            assert (s.data.left.force_n.z, s.data.right.force_n.z) == (-2.0, 3.0)
            tick_offsets.append(round((s.data.left.force_n.x + s.data.right.force_n.x) * 1000))
        if s.stream == "gaze":
            assert (s.data.left_px.x_px, s.data.left_px.y_px) == (128.0, 128.0)
            assert 128.0 <= s.data.right_px.x_px < 138.0
        if s.stream == "stereo":
            assert s.data.left_rgb[128, 128].tolist() == [250, 20, 10]
    # The fake sensors send the same frame index together and the two are joined by capture time: on a
    # quiet machine all pairs are the same index; a reader starved for longer than the merge window
    # (these cores are shared) can make a sensor's clock lag, and its frames join a neighbour.
    assert tick_offsets.count(0) >= 0.5 * len(tick_offsets)


def test_disconnect_stops_every_thread_and_closes_every_device(recorded) -> None:
    rig, _, _, _, left, cameras = recorded
    assert left == [] and hw_threads() == []
    assert rig.sources == []
    assert len(cameras) == 1 and cameras[0].released


def test_the_agents_recorder_takes_the_samples(recorded, tmp_path: Path) -> None:
    rig, episode, samples, _, _, _ = recorded
    published: list[tuple[str, bytes]] = []
    recorder = EpisodeRecorder("st-hw", Spool(tmp_path, 1 << 28), lambda s, p: published.append((s, p)))
    recorder.start(episode.info, rig.name, rig.rates_hz, episode.start_mono_ns)
    for sample in samples:
        recorder.record(sample)
    recorder.end(samples[-1].capture_mono_ns, episode.task_success)
    decoded = [(s, wire.decode(wire.STREAM_MESSAGES[s], p)) for s, p in published]
    joints = next(m for s, m in decoded if s == "joints" and m.HasField("right"))
    assert joints.right.fk_tip.HasField("position_m")
    stereo = next(m for s, m in decoded if s == "stereo")
    image = simplejpeg.decode_jpeg(stereo.left.jpeg)
    assert image.shape == (256, 256, 3) and stereo.left.crop_centre_px.x_px == 678.0
    assert np.abs(image[128, 128].astype(int) - [250, 20, 10]).max() < 60  # through JPEG
    wall = [m.header.capture_wall_ns for s, m in decoded if s != "events"]
    assert wall == [s.capture_wall_ns for s in samples if s.stream != "events"]  # stamped at capture


def test_connect_names_every_missing_device_and_leaves_nothing_open() -> None:
    s = MasterSettings(rig="hardware")
    s.hardware.gaze.port = free_port()
    rig = HardwareRig(s, capture_factory=lambda device: FakeCapture(None))
    with pytest.raises(DeviceError) as e:
        rig.connect()
    message = str(e.value)
    for device in ("/dev/ttyACM0", "/dev/ttyUSB0", "/dev/ttyUSB1", "camera 0", "usb-PCsensor_FootSwitch"):
        assert device in message
    assert hw_threads() == [] and rig.sources == []
    with pytest.raises(DeviceError, match="not connected"):
        next(rig.episodes())


def test_hardware_settings_load_from_the_master_section() -> None:
    s = from_mapping(
        MasterSettings,
        {
            "rig": "hardware",
            "hardware": {
                "bottle": "B",
                "encoders": {"port": "/dev/ttyACM3", "baud": 460800},
                "force_torque": {"ports": ["/dev/ttyUSB4"]},
                "camera": {"left_crop_centre_px": [640, 360], "full_frames": True},
                "pedal": {"next_key": "KEY_PAGEDOWN", "fail_key": "49"},
            },
        },
        "master",
    )
    hw = s.hardware
    assert hw.encoders.baud == 460800 and hw.force_torque.ports == ["/dev/ttyUSB4"]
    assert hw.camera.left_crop_centre_px == (640.0, 360.0) and hw.camera.crop_origin_px("left") == (512, 232)
    assert hw.pedal.codes() == {"start": 30, "next": 109, "end": 46, "fail": 49}
    bad = [
        ({"pedal": {"end_key": "KEY_NOPE"}}, "master.hardware.pedal.end_key: unknown key 'KEY_NOPE'"),
        ({"encoders": {"baud": 12345}}, "master.hardware.encoders.baud = 12345: must be one of"),
        ({"camera": {"right_crop_centre_px": [1200, 428]}}, "leaves the 1280×720 eye"),
        ({"camera": {"right_crop_centre_px": [756.5, 428]}}, "whole pixel"),
        ({"force_torque": {"ports": []}}, "one or two serial ports"),
        ({"gaze": {"prot": 1}}, "unknown key 'master.hardware.gaze.prot'"),
    ]
    for table, message in bad:
        with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
            from_mapping(MasterSettings, {"hardware": table}, "master")
