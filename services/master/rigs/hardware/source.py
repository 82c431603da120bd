"""What every device source shares: its reader thread, capture stamps, counters and loud-but-bounded logs.

A source owns one device. `open()` (in the caller's thread, at connect) raises DeviceError naming the
device; from then on the source's own thread reads it, stamps every message the moment its bytes arrive
and puts it on the rig's queue. A device that vanishes or fails is closed, reported and reopened every
`reopen_s` until it is back; bytes that do not parse are counted by reason and skipped. Nothing a device
does can stop the reader thread or the agent.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from services.common.errors import M2RError

log = logging.getLogger("m2r.master.hardware")

POLL_S = 0.1  # longest a reader blocks before it looks at its stop flag
THREAD_PREFIX = "m2r-hw-"


class DeviceError(M2RError):
    """A device is missing, cannot be opened or is not the device it should be; the message names it."""


class ProtocolError(M2RError):
    """Bytes from a device that are not a valid message; `reason` names the counter it goes to."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


@dataclass(eq=False)
class ArmHalf:
    """One arm's reading of a two-arm stream (joints, wrench), joined with the other arm's by the merge.

    `tick` pairs readings the device took together (the encoder board's tick counter); None: pair by time.
    """

    stream: str
    arm: str  # "left" | "right"
    tick: int | None
    capture_mono_ns: int
    capture_wall_ns: int
    message: object  # joints_pb2.ArmJoints | wrench_pb2.ArmWrench
    consumed: bool = False


@dataclass(frozen=True)
class PedalPress:
    code: int
    capture_mono_ns: int
    capture_wall_ns: int


def now_stamp() -> tuple[int, int]:
    """(monotonic, wall) ns, read together: the capture stamp of bytes that just arrived."""
    return time.monotonic_ns(), time.time_ns()


class ArrivalStamper:
    """Stamps of the messages in one read of a byte stream, strictly increasing.

    A read can return several messages. Each is stamped when its last byte arrived, estimated as the read
    time less the wire time of the bytes that followed it (10 bits a byte at 8N1); a stamp that would not
    exceed the previous one (USB and pseudo-terminals deliver faster than the baud rate) is 1 ns after it.
    """

    def __init__(self, baud: int | None = None) -> None:
        self.byte_ns = 10 * 1e9 / baud if baud else 0.0
        self.last_mono_ns = 0

    def stamp(self, read_mono_ns: int, read_wall_ns: int, bytes_after: int) -> tuple[int, int]:
        mono = max(read_mono_ns - int(bytes_after * self.byte_ns), self.last_mono_ns + 1)
        self.last_mono_ns = mono
        return mono, read_wall_ns - (read_mono_ns - mono)


class CounterClock:
    """Capture stamps of a device that samples at a fixed rate and numbers its samples.

    A read is late by whatever the scheduler, the GIL, USB or the driver cost (an FTDI adapter holds
    bytes up to 16 ms), never early. So the promptest arrivals of the last `window_s` pin the device's
    clock to ours, and every sample is stamped from its counter: stamp_k = k·period + min over the window
    of (arrival_j − j·period). A stamp never lies after its arrival nor more than `max_lag_s` before it,
    and stamps strictly increase (one counter value, such as the two arms' lines of one encoder tick, has
    one stamp). A counter that goes back restarts the clock. After `check_s` the device's rate is
    measured; one more than `tolerance` off its nominal rate is reported through `on_wrong_rate` and
    stamped at arrival from then on (a wrong period would skew every stamp).
    """

    def __init__(
        self,
        rate_hz: float,
        modulo: int,
        window_s: float = 0.5,
        max_lag_s: float = 0.1,
        check_s: float = 5.0,
        tolerance: float = 0.01,
        on_wrong_rate: Callable[[float], None] | None = None,
    ) -> None:
        self.rate_hz = rate_hz
        self.period_ns = 1e9 / rate_hz
        self.modulo = modulo
        self.window_ns = int(window_s * 1e9)
        self.max_lag_ns = int(max_lag_s * 1e9)
        self.check_ns = int(check_s * 1e9)
        self.tolerance = tolerance
        self.on_wrong_rate = on_wrong_rate
        self.last = (-1, 0, 0)  # (ticks, mono, wall) of the last stamp
        self.restart()

    def restart(self) -> None:
        self.counter: int | None = None
        self.ticks = 0
        self.minima: deque[tuple[int, int]] = deque()  # (arrival, offset), offsets increasing
        self.first_arrival_ns: int | None = None
        self.measured_hz: float | None = None
        self.use_counter = True
        self.last = (-1, *self.last[1:])

    def stamp(self, counter: int, arrival_mono_ns: int, arrival_wall_ns: int) -> tuple[int, int]:
        if self.counter is not None:
            step = (counter - self.counter) % self.modulo
            if step > self.modulo // 2:
                self.restart()
            else:
                self.ticks += step
        self.counter = counter
        if self.first_arrival_ns is None:
            self.first_arrival_ns = arrival_mono_ns
        elif self.measured_hz is None and arrival_mono_ns - self.first_arrival_ns >= self.check_ns:
            self._check_rate(arrival_mono_ns)
        mono = self._from_counter(arrival_mono_ns) if self.use_counter else arrival_mono_ns
        last_ticks, last_mono, last_wall = self.last
        if self.ticks == last_ticks:
            return last_mono, last_wall
        mono = max(mono, last_mono + 1)
        self.last = (self.ticks, mono, arrival_wall_ns - (arrival_mono_ns - mono))
        return self.last[1:]

    def _from_counter(self, arrival_mono_ns: int) -> int:
        t_ns = int(self.ticks * self.period_ns)
        offset = arrival_mono_ns - t_ns
        minima = self.minima
        while minima and minima[-1][1] >= offset:
            minima.pop()
        minima.append((arrival_mono_ns, offset))
        while minima[0][0] < arrival_mono_ns - self.window_ns:
            minima.popleft()
        return min(max(t_ns + minima[0][1], arrival_mono_ns - self.max_lag_ns), arrival_mono_ns)

    def _check_rate(self, arrival_mono_ns: int) -> None:
        self.measured_hz = self.ticks * 1e9 / (arrival_mono_ns - self.first_arrival_ns)
        if abs(self.measured_hz / self.rate_hz - 1.0) > self.tolerance:
            self.use_counter = False
            if self.on_wrong_rate is not None:
                self.on_wrong_rate(self.measured_hz)


class Throttle:
    """At most one log line per key every `every_s` (the first one at once), with the count in between."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.every_ns = int(every_s * 1e9)
        self._last: dict[str, int] = {}
        self._suppressed: Counter[str] = Counter()

    def __call__(self, key: str, level: int, message: str, *args: object) -> None:
        now = time.monotonic_ns()
        last = self._last.get(key)
        if last is not None and now - last < self.every_ns:
            self._suppressed[key] += 1
            return
        self._last[key] = now
        n = self._suppressed.pop(key, 0)
        if n:
            message += f" (and {n} more like it since the last report)"
        log.log(level, message, *args)


@dataclass
class Health:
    """Silence detection: a device that sends nothing valid for `silence_s` is reported once per outage."""

    silence_s: float
    last_good_ns: int = field(default_factory=time.monotonic_ns)
    silent: bool = False


class Source:
    """A device read by its own thread. Subclasses implement `_open`, `_close` and `_read`."""

    kind = "device"  # "encoders", "force_torque", ...; names the thread and every message about it

    def __init__(
        self, device: str, out: queue.Queue, *, reopen_s: float = 1.0, silence_s: float = 1.0
    ) -> None:
        self.device = device
        self.out = out
        self.reopen_s = reopen_s
        self.stats: Counter[str] = Counter()
        self.throttle = Throttle()
        self.health = Health(silence_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.is_open = False

    @property
    def label(self) -> str:
        return f"{self.kind} on {self.device}"

    # -- what a subclass provides --------------------------------------------------------------------------
    def _open(self) -> None:
        """Open the device; DeviceError naming it when it is missing or wrong."""
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def _read(self, timeout_s: float) -> None:
        """Wait up to timeout_s for bytes, parse them, `emit` each message; OSError when the device fails."""
        raise NotImplementedError

    # -- life cycle ---------------------------------------------------------------------------------------
    def open(self) -> None:
        self._open()
        self.is_open = True
        self.health.last_good_ns = time.monotonic_ns()

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            try:
                self._close()
            except OSError as e:
                log.warning("%s: closing failed: %s", self.label, e)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=THREAD_PREFIX + self.kind, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout_s: float = 5.0) -> bool:
        """Wait for the reader thread (which closes the device); False if it did not stop in time."""
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("%s: reader thread did not stop within %.1f s", self.label, timeout_s)
                return False
        self.close()
        return True

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if not self.is_open and not self._reopen():
                    continue
                try:
                    self._read(POLL_S)
                except OSError as e:
                    self.stats["device_errors"] += 1
                    log.error("%s: %s; closing it, retrying every %.1f s", self.label, e, self.reopen_s)
                    self.close()
                except Exception:  # a bug in a parser must not end the station's recording
                    self.stats["reader_crashes"] += 1
                    log.exception("%s: reader failed; reopening the device", self.label)
                    self.close()
                self._check_silence()
        finally:
            self.close()

    def _reopen(self) -> bool:
        if self._stop.wait(self.reopen_s):
            return False
        try:
            self.open()
        except DeviceError as e:
            self.throttle("reopen", logging.ERROR, "%s: still unavailable: %s", self.label, e)
            return False
        self.stats["reopened"] += 1
        log.warning("%s: reopened", self.label)
        return True

    # -- helpers for subclasses ---------------------------------------------------------------------------
    def emit(self, item: object) -> None:
        """Hand one stamped message to the rig; a full queue drops it, counted and logged."""
        self.stats["messages"] += 1
        h = self.health
        h.last_good_ns = time.monotonic_ns()
        if h.silent:
            h.silent = False
            log.warning("%s: receiving valid data again", self.label)
        try:
            self.out.put_nowait(item)
        except queue.Full:
            self.stats["dropped_queue_full"] += 1
            self.throttle(
                "full",
                logging.ERROR,
                "%s: DROPPING DATA: the agent is %d samples behind",
                self.label,
                self.out.qsize(),
            )

    def bad(self, error: ProtocolError, raw: bytes | str = b"") -> None:
        """Count one unparseable message by reason and report it (throttled), naming the device."""
        self.stats[error.reason] += 1
        shown = raw[:80] if isinstance(raw, bytes | str) else raw
        self.throttle(
            error.reason,
            logging.WARNING,
            "%s: %s (%s, %d so far): %r",
            self.label,
            error,
            error.reason,
            self.stats[error.reason],
            shown,
        )

    def _check_silence(self) -> None:
        h = self.health
        if self.is_open and not h.silent and time.monotonic_ns() - h.last_good_ns > h.silence_s * 1e9:
            h.silent = True
            self.stats["silences"] += 1
            bad = sum(n for k, n in self.stats.items() if k.startswith("bad_") or k == "garbage")
            log.warning(
                "%s: no valid data for %.1f s (%d bad messages so far): is it connected, powered, at the "
                "right rate and speaking the documented protocol?",
                self.label,
                h.silence_s,
                bad,
            )
