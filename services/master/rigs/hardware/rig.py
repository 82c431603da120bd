"""`HardwareRig`: a real master station — encoders, two F/T sensors, gaze, stereo camera and foot pedal.

Each device has its own reader thread (services/master/rigs/hardware/<source>.py) that stamps what it
reads at capture; all feed one queue, which the merge empties in capture order. The pedal makes the
episodes (keys in [master.hardware.pedal]):

    idle       start key  → an episode starts, and with it GraspBottle
    recording  next key   → GraspCap begins, then Rotate
               end key    → the episode ends, a success (a single-pedal station: the next key after Rotate)
               fail key   → the episode ends, a failure

Between episodes the devices keep being read (their buffers stay fresh, the stamps honest) and their
samples are dropped. Every sample of an episode lies between its start and end presses.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter
from collections.abc import Iterator

from m2r.v1 import events_pb2
from services.common.task import SUBTASKS as TASK_SUBTASKS
from services.common.task import WIRE_NAMES
from services.master.rig import EpisodeInfo, Sample
from services.master.rigs.hardware.encoders import EncoderSource
from services.master.rigs.hardware.force_torque import ForceTorqueSource
from services.master.rigs.hardware.gaze_udp import GazeSource
from services.master.rigs.hardware.keycodes import key_name
from services.master.rigs.hardware.merge import Merger
from services.master.rigs.hardware.pedal import PedalSource
from services.master.rigs.hardware.source import DeviceError, PedalPress, Source
from services.master.rigs.hardware.stereo_uvc import StereoSource, VideoCaptureFactory, opencv_capture
from services.master.settings import MasterSettings

log = logging.getLogger("m2r.master.hardware")

Subtask = events_pb2.Subtask
SUBTASKS = tuple(Subtask.Value(WIRE_NAMES[s]) for s in TASK_SUBTASKS)  # in the task's order


def boundary(subtask: int, press: PedalPress) -> Sample:
    event = events_pb2.EpisodeEvent(subtask=events_pb2.SubtaskBoundary(subtask=subtask))
    return Sample("events", press.capture_mono_ns, press.capture_wall_ns, event)


class HardwareEpisode:
    """One episode, from the start press to the end press; iterate it once, as it is recorded."""

    def __init__(self, rig: HardwareRig, info: EpisodeInfo, start: PedalPress) -> None:
        self.rig = rig
        self.info = info
        self.start = start
        self.start_mono_ns = start.capture_mono_ns
        self.task_success = False
        self.ended_by = ""  # "end", "fail" or "stopped" once iteration has finished
        self.counts: Counter[str] = Counter()
        self._iterated = False

    def __iter__(self) -> Iterator[Sample]:
        if self._iterated:
            raise DeviceError("a hardware episode is recorded live: it can be iterated only once")
        self._iterated = True
        keys = self.rig.keys
        yield boundary(SUBTASKS[0], self.start)
        begun = 1
        before = self.rig.stats()
        while True:
            item = self.rig.merger.next()
            if item is None:
                self.ended_by = "stopped"
                break
            if isinstance(item, PedalPress):
                code = item.code
                if code == keys["next"] and begun < len(SUBTASKS):
                    log.info("pedal: %s begins", Subtask.Name(SUBTASKS[begun]))
                    yield boundary(SUBTASKS[begun], item)
                    begun += 1
                elif code in (keys["end"], keys["fail"]):
                    self.ended_by = "end" if code == keys["end"] else "fail"
                    self.task_success = self.ended_by == "end"
                    break
                else:
                    log.info("pedal: %s means nothing now (%d of 3 subtasks begun)", key_name(code), begun)
                continue
            if item.capture_mono_ns < self.start_mono_ns:
                continue  # captured before the start press: a late sample of the idle time
            self.counts[item.stream] += 1
            yield item
        log.info(
            "hardware episode ended (%s): %s; device trouble during it: %s",
            self.ended_by,
            dict(self.counts),
            _delta(before, self.rig.stats()) or "none",
        )


def _delta(before: dict[str, dict[str, int]], after: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    quiet = {"messages", "joints_joined", "wrench_joined", "idle_discarded"}
    out = {}
    for name, counters in after.items():
        grew = {k: n - before.get(name, {}).get(k, 0) for k, n in counters.items() if k not in quiet}
        grew = {k: n for k, n in grew.items() if n}
        if grew:
            out[name] = grew
    return out


class HardwareRig:
    name = "hardware"

    def __init__(
        self, settings: MasterSettings, *, capture_factory: VideoCaptureFactory = opencv_capture
    ) -> None:
        self.settings = settings
        self.hw = settings.hardware
        self.keys = self.hw.pedal.codes()
        self.capture_factory = capture_factory
        self.sources: list[Source] = []
        self.merger: Merger | None = None
        self.idle_discarded = 0
        self._stop = threading.Event()

    @property
    def rates_hz(self) -> dict[str, float]:
        r, hw = self.settings.rates_hz, self.hw
        enabled = {
            "joints": (hw.encoders.enabled, r.joints),
            "wrench": (hw.force_torque.enabled, r.wrench),
            "gaze": (hw.gaze.enabled, r.gaze),
            "stereo": (hw.camera.enabled, r.stereo),
        }
        return {stream: rate for stream, (on, rate) in enabled.items() if on}

    def _make_sources(self, inbox: queue.Queue) -> list[Source]:
        hw, r = self.hw, self.settings.rates_hz
        kw = {"reopen_s": hw.reopen_s, "silence_s": hw.silence_s}
        pedal = hw.pedal
        sources: list[Source] = [
            PedalSource(pedal.device, inbox, grab=pedal.grab, debounce_s=pedal.debounce_s, **kw)
        ]
        if hw.encoders.enabled:
            sources.append(EncoderSource(hw.encoders.port, hw.encoders.baud, inbox, r.joints, **kw))
        ft = hw.force_torque
        if ft.enabled:
            for port in ft.ports:
                source = ForceTorqueSource(
                    port, ft.baud, inbox, ft.counts_per_n, ft.counts_per_nm, r.wrench, **kw
                )
                sources.append(source)
        if hw.gaze.enabled:
            sources.append(GazeSource(hw.gaze.host, hw.gaze.port, hw.camera, inbox, **kw))
        if hw.camera.enabled:
            sources.append(
                StereoSource(hw.camera, r.stereo, inbox, capture_factory=self.capture_factory, **kw)
            )
        return sources

    def connect(self) -> None:
        """Open every device (DeviceError naming each one that is missing or wrong), then start reading."""
        if self.sources:
            raise DeviceError("the hardware rig is connected already")
        inbox: queue.Queue = queue.Queue(maxsize=self.hw.queue_max)
        sources = self._make_sources(inbox)
        problems = []
        for source in sources:
            try:
                source.open()
            except DeviceError as e:
                problems.append(str(e))
        if problems:
            for source in sources:
                source.close()
            raise DeviceError("the hardware rig cannot start: " + "; ".join(problems))
        self._stop.clear()
        r = self.settings.rates_hz
        pair_window_s = {"joints": 0.5 / r.joints, "wrench": 0.5 / r.wrench}
        self.merger = Merger(inbox, self.hw.merge_window_s, pair_window_s, self._stop)
        self.sources = sources
        for source in sources:
            source.start()
        log.info("hardware rig connected: %s", ", ".join(s.label for s in sources))

    def episodes(self) -> Iterator[HardwareEpisode]:
        """Each episode the pedal starts, until stop() or disconnect()."""
        if self.merger is None:
            raise DeviceError("the hardware rig is not connected")
        log.info("hardware rig ready: press %s to start an episode", key_name(self.keys["start"]))
        while True:
            item = self.merger.next()
            if item is None:
                return
            if not isinstance(item, PedalPress):
                self.idle_discarded += 1
                continue
            if item.code != self.keys["start"]:
                log.info("pedal: %s while no episode is recording: ignored", key_name(item.code))
                continue
            info = EpisodeInfo(task=self.hw.task, bottle=self.hw.bottle, seed=0)
            log.info("pedal: episode started (bottle %s); GraspBottle begins", info.bottle)
            yield HardwareEpisode(self, info, item)

    def stop(self) -> None:
        """Make episodes() and a running episode return (safe from any thread, e.g. a signal handler)."""
        self._stop.set()

    def disconnect(self) -> None:
        """Stop every reader thread and close every device."""
        self._stop.set()
        for source in self.sources:
            source.stop()
        stuck = [s.label for s in self.sources if not s.join()]
        if self.sources:
            log.info("hardware rig disconnected; counters: %s", self.stats())
        self.sources = []
        if stuck:  # a driver call that never returns; nothing more can be done from here
            log.error("hardware rig: reader thread(s) still running after disconnect: %s", ", ".join(stuck))

    def stats(self) -> dict[str, dict[str, int]]:
        """Every source's counters (messages, garbage by reason, losses, reopens) and the merge's."""
        out = {s.label: dict(s.stats) for s in self.sources}
        if self.merger is not None:
            out["merge"] = {**self.merger.stats, "idle_discarded": self.idle_discarded}
        return out

    def __enter__(self) -> HardwareRig:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
