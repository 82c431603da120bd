"""The queue between Zenoh's callbacks (and the commit threads) and the ingest's writer thread.

Live samples do not come through here: the writer thread drains them from the subscriber's FIFO channel
(services/ingest/service.py). This queue carries what arrives by callback — resend replies, finished
queries, liveliness changes — and the commit threads' outcomes.

Buffering choice: callbacks only enqueue. Data items (resend replies) count their payload bytes against
`max_bytes`; when the writer thread falls that far behind, the enqueuing callback waits, which holds
Zenoh's delivery thread for this session and pushes back through the router to the masters (nothing is
dropped; the masters' spools absorb the wait). Control items are tiny and never wait. After `close()`
nothing waits and new items are dropped: the service is stopping, and whatever was not written stays in
the masters' spools because it was never acknowledged.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any


class Inbox:
    def __init__(self, max_bytes: int) -> None:
        self._max_bytes = max_bytes
        self._items: collections.deque[tuple[Any, int]] = collections.deque()
        self._bytes = 0
        self._closed = False
        self._cond = threading.Condition()
        self.waits = 0  # how many puts had to wait for room (backpressure events)
        self.dropped = 0  # items refused after close()

    def put(self, item: Any, size: int) -> bool:
        """Enqueue a data item of `size` bytes, waiting while the inbox is full; False once closed."""
        with self._cond:
            if self._bytes + size > self._max_bytes and self._items and not self._closed:
                self.waits += 1
                while self._bytes + size > self._max_bytes and self._items and not self._closed:
                    self._cond.wait(0.5)
            if self._closed:
                self.dropped += 1
                return False
            self._items.append((item, size))
            self._bytes += size
            self._cond.notify_all()
            return True

    def put_control(self, item: Any) -> bool:
        """Enqueue a small control item; never waits."""
        with self._cond:
            if self._closed:
                self.dropped += 1
                return False
            self._items.append((item, 0))
            self._cond.notify_all()
            return True

    def get(self, timeout_s: float) -> Any | None:
        """The next item, or None after `timeout_s` (or once closed and empty)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._items:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    return None
                self._cond.wait(remaining)
            item, size = self._items.popleft()
            self._bytes -= size
            self._cond.notify_all()
            return item

    def drain(self) -> list[Any]:
        """Every queued item, oldest first, without waiting."""
        with self._cond:
            if not self._items:
                return []
            items = [item for item, _ in self._items]
            self._items.clear()
            self._bytes = 0
            self._cond.notify_all()
            return items

    def wait(self, timeout_s: float) -> None:
        """Return when an item is queued (or at once if one is), after `timeout_s`, or once closed."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout_s)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def queued_bytes(self) -> int:
        with self._cond:
            return self._bytes

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
