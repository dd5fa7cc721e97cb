"""The clock every process reads time and sleeps through, real or scaled.

A scaled clock runs `scale` times faster than the wall clock from a shared epoch, so the plant, the ground
station and the agents of one HIL run agree on mission time while running faster than real time. Every process
of a run gets the same `--time-scale` and `--epoch-ns` (or the MECA_TIME_SCALE / MECA_EPOCH_NS environment
variables); timestamps on the wire (`t_ns`) are clock times, so they stay consistent across processes.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int:
        """Current time [ns] on this clock (wall-clock based: comparable across processes of one run)."""

    def sleep(self, seconds: float) -> None:
        """Sleep `seconds` of clock time."""

    def wait(self, event: threading.Event, seconds: float) -> bool:
        """Wait up to `seconds` of clock time for `event`; True if it was set."""

    @property
    def scale(self) -> float:
        """Clock seconds per wall second (1.0 for real time)."""


class RealClock:
    """Wall-clock time (time.time_ns), real-time sleeps."""

    scale = 1.0

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(max(0.0, seconds))


class ScaledClock:
    """Clock time = epoch + scale * (wall time - epoch): `scale` > 1 runs faster than real time."""

    def __init__(self, scale: float, epoch_ns: int | None = None) -> None:
        if not (scale > 0 and scale < 1e4):
            raise ValueError(f"time scale must be in (0, 1e4), got {scale}")
        self._scale = float(scale)
        self.epoch_ns = int(epoch_ns if epoch_ns is not None else time.time_ns())

    @property
    def scale(self) -> float:
        return self._scale

    def now_ns(self) -> int:
        return self.epoch_ns + int((time.time_ns() - self.epoch_ns) * self._scale)

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self._scale)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(max(0.0, seconds / self._scale))


def clock_from_env(scale: float | None = None, epoch_ns: int | None = None) -> Clock:
    """The run's clock: explicit arguments win over MECA_TIME_SCALE / MECA_EPOCH_NS; real time by default."""
    from onboard.errors import ConfigError

    if scale is None:
        text = os.environ.get("MECA_TIME_SCALE", "1")
        try:
            scale = float(text)
        except ValueError:
            raise ConfigError(f"MECA_TIME_SCALE: expected a number in (0, 1e4), got {text!r}") from None
    if epoch_ns is None and os.environ.get("MECA_EPOCH_NS"):
        try:
            epoch_ns = int(os.environ["MECA_EPOCH_NS"])
        except ValueError:
            raise ConfigError(
                f"MECA_EPOCH_NS: expected an integer [ns], got {os.environ['MECA_EPOCH_NS']!r}"
            ) from None
    if scale == 1.0:
        return RealClock()
    if not 0.0 < scale < 1e4:  # also refuses nan
        raise ConfigError(f"time scale: expected a number in (0, 1e4), got {scale!r}")
    return ScaledClock(scale, epoch_ns)
