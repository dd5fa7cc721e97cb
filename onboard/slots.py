"""The agent's hand-overs and its latency window, each testable without zenoh.

- `LatestSlot`: newest-only hand-over from a zenoh callback to the main loop (put replaces, take reads),
  counting the items replaced before anyone took them.
- `MocapSlot`: the mocap hand-over built on it: payloads kept undecoded with their receive time, and the
  frame the loop decoded and uses.
- `LatencyWindow`: the last N inference durations and their p50 / p99, for the status.
"""

from __future__ import annotations

import collections
import threading
from typing import Any

import numpy as np

from onboard.messages import MocapFrame


class LatestSlot:
    """Newest-only hand-over from a zenoh callback to the main loop: put() replaces, take() reads.

    `dropped` counts items replaced before anyone took them.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: Any = None
        self._fresh = False
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._lock:
            if self._fresh:
                self.dropped += 1
            self._item, self._fresh = item, True

    def take(self) -> tuple[Any, bool]:
        """(newest item or None, whether it is new since the last take)."""
        with self._lock:
            fresh, self._fresh = self._fresh, False
            return self._item, fresh

    def peek(self) -> Any:
        with self._lock:
            return self._item

    @property
    def has_new(self) -> bool:
        with self._lock:
            return self._fresh


class MocapSlot:
    """The mocap hand-over. The zenoh callback put()s each payload as it came, undecoded, with its receive
    time [clock ns], replacing the one before: a flood of frames costs a copy each, not a decoding. The main
    loop take()s the newest payload, decodes it and use()s the frame; peek() is (the frame in use, its receive
    time), None before the first. `dropped` counts payloads replaced before the loop took them."""

    def __init__(self) -> None:
        self._raw = LatestSlot()
        self._lock = threading.Lock()  # zenoh may run the callback on more than one thread
        self._received_ns: int | None = None  # receive time of the newest payload
        self._used: tuple[MocapFrame, int] | None = None

    @property
    def dropped(self) -> int:
        return self._raw.dropped

    def put(self, payload: bytes, recv_ns: int) -> int | None:
        """Keep payload as the newest; returns the previous payload's receive time (None for the first)."""
        with self._lock:
            previous, self._received_ns = self._received_ns, recv_ns
            self._raw.put((payload, recv_ns))
        return previous

    def take(self) -> tuple[bytes, int] | None:
        """(the newest payload, its receive time) when it is new since the last take, else None."""
        item, fresh = self._raw.take()
        return item if fresh else None

    @property
    def has_new(self) -> bool:
        return self._raw.has_new

    def use(self, frame: MocapFrame, recv_ns: int) -> None:
        self._used = (frame, recv_ns)

    def peek(self) -> tuple[MocapFrame, int] | None:
        return self._used


class LatencyWindow:
    """The last `size` durations [us] and their p50 / p99."""

    def __init__(self, size: int) -> None:
        self._values: collections.deque[float] = collections.deque(maxlen=size)

    def add(self, value_us: float) -> None:
        self._values.append(value_us)

    def percentiles(self) -> tuple[float | None, float | None]:
        if not self._values:
            return None, None
        p50, p99 = np.percentile(np.fromiter(self._values, dtype=np.float64), [50.0, 99.0])
        return float(p50), float(p99)

    def __len__(self) -> int:
        return len(self._values)
