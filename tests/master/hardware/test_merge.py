"""The merge: capture order out of out-of-order puts; each arm's half of joints and wrench joined."""

from __future__ import annotations

import queue
import threading
import time

from m2r.v1 import gaze_pb2, joints_pb2, wrench_pb2
from services.master.rig import Sample
from services.master.rigs.hardware.merge import Merger
from services.master.rigs.hardware.source import ArmHalf, PedalPress

MS = 1_000_000


def merger(items, window_s: float = 0.02) -> tuple[Merger, threading.Event]:
    inbox: queue.Queue = queue.Queue()
    for item in items:
        inbox.put(item)
    stop = threading.Event()
    return Merger(inbox, window_s, {"joints": 0.005, "wrench": 0.001}, stop), stop


def drain(m: Merger, stop: threading.Event, n: int) -> list:
    out = []
    while len(out) < n:
        out.append(m.next())
    stop.set()
    assert m.next() is None
    return out


def joints(arm: str, tick: int, t_ns: int) -> ArmHalf:
    return ArmHalf(
        "joints", arm, tick, t_ns, t_ns + 7, joints_pb2.ArmJoints(encoder_rad=[tick] * 6, gripper_m=0.01)
    )


def wrench(arm: str, t_ns: int, fz: float) -> ArmHalf:
    w = wrench_pb2.ArmWrench()
    w.force_n.z = fz
    return ArmHalf("wrench", arm, None, t_ns, t_ns + 7, w)


def test_everything_leaves_in_capture_order() -> None:
    t0 = time.monotonic_ns() - 1000 * MS
    items = [
        Sample("gaze", t0 + 5 * MS, 1, gaze_pb2.Gaze()),
        PedalPress(30, t0 + 1 * MS, 2),
        Sample("gaze", t0 + 3 * MS, 3, gaze_pb2.Gaze()),
        joints("left", 0, t0 + 4 * MS),
        Sample("stereo", t0 + 2 * MS, 4, gaze_pb2.Gaze()),
    ]
    m, stop = merger(items)
    out = drain(m, stop, 4)
    assert [o.capture_mono_ns - t0 for o in out] == [1 * MS, 2 * MS, 3 * MS, 4 * MS]
    assert isinstance(out[0], PedalPress) and out[3].stream == "joints"


def test_encoder_lines_are_joined_by_tick_and_wrench_frames_by_time() -> None:
    t0 = time.monotonic_ns() - 1000 * MS
    items = [
        joints("left", 10, t0),
        joints("right", 10, t0 + MS),  # the same tick: one JointState
        joints("left", 11, t0 + 10 * MS),
        joints("right", 12, t0 + 11 * MS),  # tick 11's right line was lost: both go alone
        wrench("right", t0 + 2 * MS + 300_000, 2.0),
        wrench("left", t0 + 2 * MS, 1.0),  # put later, captured earlier: it leads, the right one joins it
        wrench("left", t0 + 4 * MS, 3.0),
        wrench("right", t0 + 6 * MS, 4.0),  # 2 ms away: more than half a 500 Hz period
    ]
    m, stop = merger(items)
    out = drain(m, stop, 6)
    j = [o for o in out if o.stream == "joints"]
    w = [o for o in out if o.stream == "wrench"]
    assert [(o.data.HasField("left"), o.data.HasField("right")) for o in j] == [
        (True, True),
        (True, False),
        (False, True),
    ]
    assert list(j[0].data.right.encoder_rad) == [10] * 6 and j[0].capture_mono_ns == t0
    assert j[0].capture_wall_ns == t0 + 7  # the stamps of the earlier half
    assert [(o.data.left.force_n.z, o.data.right.force_n.z) for o in w] == [
        (1.0, 2.0),
        (3.0, 0.0),
        (0.0, 4.0),
    ]
    assert [o.capture_mono_ns - t0 for o in w] == [2 * MS, 4 * MS, 6 * MS]
    assert m.stats["joints_joined"] == 1 and m.stats["joints_one_arm"] == 2
    assert m.stats["wrench_joined"] == 1 and m.stats["wrench_one_arm"] == 2


def test_a_sample_later_than_the_window_is_delivered_and_counted() -> None:
    now = time.monotonic_ns()
    m, stop = merger([Sample("gaze", now - 500 * MS, 0, gaze_pb2.Gaze())], window_s=0.01)
    assert m.next().capture_mono_ns == now - 500 * MS
    m.inbox.put(Sample("gaze", now - 800 * MS, 0, gaze_pb2.Gaze()))
    assert m.next().capture_mono_ns == now - 800 * MS
    assert m.stats["late"] == 1
    stop.set()


def test_samples_wait_out_the_window() -> None:
    m, stop = merger([], window_s=0.05)
    t = time.monotonic_ns()
    m.inbox.put(Sample("gaze", t, 0, gaze_pb2.Gaze()))
    assert m.next().capture_mono_ns == t
    assert time.monotonic_ns() - t >= 50 * MS
    stop.set()
