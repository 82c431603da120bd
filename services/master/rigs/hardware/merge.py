"""All sources' messages, one queue in, capture order out; each arm's half of a two-arm stream joined.

Reader threads put their messages on the queue as they read them, so two sources can put theirs out of
capture order. The merge holds every message for `window` after its capture and lets them go oldest
first. A message that arrives later than that still goes (at once: it is real data), counted as late.

Joints and wrench come one arm at a time (the encoder board's lines, one F/T sensor per arm) and go out as
one two-arm message, stamped with the earlier half's capture time: the encoder lines of one board tick are
joined by their tick counter; each F/T frame is joined with the other arm's frame closest after it, if
that lies within half a sample period. A half without a partner goes out alone (the other arm's field
unset) and is counted, so that nothing read is lost.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import queue
import threading
import time
from collections import Counter, deque

from m2r.v1 import joints_pb2, wrench_pb2
from services.master.rig import Sample
from services.master.rigs.hardware.source import ArmHalf, Throttle

OTHER_ARM = {"left": "right", "right": "left"}
MESSAGES = {"joints": joints_pb2.JointState, "wrench": wrench_pb2.Wrench}
WAIT_S = 0.1  # longest `next` blocks before it looks at the stop flag


class Merger:
    def __init__(
        self, inbox: queue.Queue, window_s: float, pair_window_s: dict[str, float], stop: threading.Event
    ) -> None:
        self.inbox = inbox
        self.window_ns = int(window_s * 1e9)
        self.pair_window_ns = {s: int(w * 1e9) for s, w in pair_window_s.items()}
        self.stop = stop
        self.heap: list[tuple[int, int, object]] = []
        self.order = itertools.count()
        self.halves: dict[tuple[str, str], deque[ArmHalf]] = {
            (s, arm): deque() for s in MESSAGES for arm in OTHER_ARM
        }
        self.released_ns = 0
        self.stats: Counter[str] = Counter()
        self.throttle = Throttle()

    def _push(self, item) -> None:
        heapq.heappush(self.heap, (item.capture_mono_ns, next(self.order), item))
        if isinstance(item, ArmHalf):
            self.halves[item.stream, item.arm].append(item)

    def next(self):
        """The oldest message once it has waited out the window (Sample or PedalPress); None: stopped."""
        while not self.stop.is_set():
            while True:
                try:
                    self._push(self.inbox.get_nowait())
                except queue.Empty:
                    break
            wait_s = WAIT_S
            if self.heap:
                due_ns = self.heap[0][0] + self.window_ns - time.monotonic_ns()
                if due_ns <= 0:
                    item = self._release()
                    if item is not None:
                        return item
                    continue
                wait_s = min(wait_s, due_ns / 1e9)
            with contextlib.suppress(queue.Empty):
                self._push(self.inbox.get(timeout=wait_s))
        return None

    def _release(self):
        mono, _, item = heapq.heappop(self.heap)
        if mono < self.released_ns:
            self.stats["late"] += 1
            self.throttle(
                "late",
                logging.WARNING,
                "a %s sample arrived %.0f ms after capture, past the merge window: delivered out of order",
                getattr(item, "stream", "pedal"),
                (time.monotonic_ns() - mono) / 1e6,
            )
        self.released_ns = max(self.released_ns, mono)
        if isinstance(item, ArmHalf):
            return self._join(item)
        return item

    def _join(self, half: ArmHalf) -> Sample | None:
        if half.consumed:
            return None  # it went out with its partner already
        own = self.halves[half.stream, half.arm]
        if own and own[0] is half:
            own.popleft()
        else:
            own.remove(half)
        others = self.halves[half.stream, OTHER_ARM[half.arm]]
        while others and others[0].consumed:
            others.popleft()
        partner = None
        if others:
            candidate = others[0]
            near = abs(candidate.capture_mono_ns - half.capture_mono_ns) <= self.pair_window_ns[half.stream]
            if half.tick is not None:  # the board's tick says which lines belong together
                near = candidate.tick == half.tick and abs(
                    candidate.capture_mono_ns - half.capture_mono_ns
                ) <= (2 * self.window_ns)
            if near:
                partner = candidate
                partner.consumed = True
                others.popleft()
        message = MESSAGES[half.stream]()
        getattr(message, half.arm).CopyFrom(half.message)
        if partner is not None:
            getattr(message, partner.arm).CopyFrom(partner.message)
            self.stats[f"{half.stream}_joined"] += 1
        else:
            self.stats[f"{half.stream}_one_arm"] += 1
        return Sample(half.stream, half.capture_mono_ns, half.capture_wall_ns, message)
