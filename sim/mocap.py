"""The simulated motion capture system: `MocapEmulator` turns the plant's true positions into the raw frames a
real system would publish. One `RawMocapFrame` (poses by rigid-body name, as a real system sends: positions
and, when given, headings) per capture, with Gaussian position noise per axis (sigma `noise_mm`; headings
are exact), independent frame dropout (`dropout_pct` percent of frames, their seq numbers skipped, as a lost
frame looks downstream), a publication delay (`latency_ms`, frames keep their capture t_ns and their order),
and fault windows: one body occluded (absent from the frames) for an interval, dropout bursts, extra latency
and a noise change. It needs no pymunk and no zenoh: `sim.plant_node` feeds it the plant's state and
publishes what it queues; tests and the plant bench call it in-process.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from onboard import protocol
from onboard.errors import ConfigError
from onboard.messages import RawBody, RawMocapFrame

__all__ = ["MocapEmulator", "MocapParams"]


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


@dataclass(frozen=True)
class MocapParams:
    """The simulated mocap system: frame rate [Hz], position noise sigma per axis [mm], publication delay [ms],
    percent of frames dropped (independently)."""

    rate_hz: float = 100.0
    noise_mm: float = 0.0
    latency_ms: float = 0.0
    dropout_pct: float = 0.0

    def __post_init__(self) -> None:
        _check(1.0 <= self.rate_hz <= 2000.0, f"mocap rate_hz must be in [1, 2000], got {self.rate_hz}")
        _check(0.0 <= self.noise_mm <= 1000.0, f"noise_mm must be in [0, 1000], got {self.noise_mm}")
        _check(0.0 <= self.latency_ms <= 10_000.0, f"latency_ms must be in [0, 10000], got {self.latency_ms}")
        _check(0.0 <= self.dropout_pct <= 100.0, f"dropout_pct must be in [0, 100], got {self.dropout_pct}")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


class MocapEmulator:
    """Turns true positions into the raw mocap frames a real system would publish, with faults.

    names: mocap body names, in the order of the positions given to `capture`. Times are clock ns.
    """

    def __init__(self, names: Sequence[str], params: MocapParams | None = None, seed: int = 0) -> None:
        self.names = tuple(names)
        self.params = params or MocapParams()
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6D6F636170]))  # "mocap"
        self._name_index = {name: i for i, name in enumerate(self.names)}
        self._queue: collections.deque[tuple[int, bytes]] = collections.deque()
        self._last_due_ns = 0
        self.seq = 0
        self._occlusions: list[tuple[int, int, int]] = []  # (body index, start ns, end ns)
        self._bursts: list[tuple[int, int, float]] = []  # (start ns, end ns, percent)
        self._extra_latency: tuple[float, int | None] = (0.0, None)  # (ms, until ns or None)
        self._noise: tuple[float, int | None] | None = None  # (mm, until ns or None) replacing params
        self.captured = 0
        self.dropped = 0
        self.occluded_samples = 0
        self.published = 0
        self.skipped = 0

    # --- Faults ---

    def occlude(self, name: str, start_ns: int, end_ns: int) -> None:
        """Leave body `name` out of frames captured in [start_ns, end_ns). KeyError for an unknown name."""
        if name not in self._name_index:
            raise KeyError(f"no mocap body {name!r} (bodies: {', '.join(self.names)})")
        self._occlusions.append((self._name_index[name], int(start_ns), int(end_ns)))

    def dropout_burst(self, start_ns: int, end_ns: int, pct: float = 100.0) -> None:
        """Drop `pct` percent of the frames captured in [start_ns, end_ns) (100: all of them)."""
        self._bursts.append((int(start_ns), int(end_ns), float(pct)))

    def set_extra_latency(self, ms: float, until_ns: int | None = None) -> None:
        """Add `ms` to the publication delay of frames captured before until_ns (None: until changed)."""
        self._extra_latency = (float(ms), until_ns)

    def set_noise(self, mm: float, until_ns: int | None = None) -> None:
        """Use noise sigma `mm` instead of the configured one for frames captured before until_ns."""
        self._noise = (float(mm), until_ns)

    def _expire(self, t_ns: int) -> None:
        self._occlusions = [o for o in self._occlusions if o[2] > t_ns]
        self._bursts = [b for b in self._bursts if b[1] > t_ns]
        ms, until = self._extra_latency
        if until is not None and t_ns >= until:
            self._extra_latency = (0.0, None)
        if self._noise is not None and self._noise[1] is not None and t_ns >= self._noise[1]:
            self._noise = None

    def latency_ms(self, t_ns: int) -> float:
        """Publication delay [ms] of a frame captured at t_ns."""
        ms, until = self._extra_latency
        return self.params.latency_ms + (ms if until is None or t_ns < until else 0.0)

    def noise_mm(self, t_ns: int) -> float:
        if self._noise is not None and (self._noise[1] is None or t_ns < self._noise[1]):
            return self._noise[0]
        return self.params.noise_mm

    def occluded(self, t_ns: int) -> set[str]:
        """Names of the bodies occluded at t_ns."""
        return {self.names[i] for i, a, b in self._occlusions if a <= t_ns < b}

    # --- Frames ---

    def capture(
        self, t_ns: int, positions_m: np.ndarray, yaw_rad: np.ndarray | None = None
    ) -> RawMocapFrame | None:
        """One capture at clock time t_ns of the true positions (M, 2) [m] and, optionally, headings (M,)
        [rad, in [-pi, pi]; published without noise]; queues its frame for publication after the latency and
        returns it, or returns None when the frame is dropped. Without headings the bodies' yaw is None."""
        t_ns = int(t_ns)
        self._expire(t_ns)
        seq = self.seq
        self.seq += 1
        self.captured += 1
        # Random draws in a fixed order whatever the faults, so a seed gives the same noise with or without them.
        u = self._rng.random()
        noise = self._rng.standard_normal((len(self.names), 2))
        pct = max([self.params.dropout_pct] + [b[2] for b in self._bursts if b[0] <= t_ns < b[1]])
        if u * 100.0 < pct:
            self.dropped += 1
            return None
        pos = np.asarray(positions_m, dtype=np.float64) + noise * (self.noise_mm(t_ns) * 1e-3)
        hidden = {i for i, a, b in self._occlusions if a <= t_ns < b}
        self.occluded_samples += len(hidden)
        xy = pos.tolist()
        yaw = [None] * len(self.names) if yaw_rad is None else np.asarray(yaw_rad, dtype=np.float64).tolist()
        bodies = tuple(
            RawBody(name, tuple(xy[i]), yaw[i]) for i, name in enumerate(self.names) if i not in hidden
        )
        frame = RawMocapFrame(seq, t_ns, bodies)
        due = max(t_ns + round(self.latency_ms(t_ns) * 1e6), self._last_due_ns)  # keep the order
        self._last_due_ns = due
        self._queue.append((due, protocol.encode(frame)))
        return frame

    def skip(self, n: int) -> None:
        """Count n captures that never happened (the plant fell behind): their seq numbers are skipped, as
        frames a real system lost."""
        self.seq += int(n)
        self.skipped += int(n)

    def next_due_ns(self) -> int | None:
        """When the oldest queued frame is due [clock ns], None when none is queued."""
        return self._queue[0][0] if self._queue else None

    def pop_due(self, now_ns: int) -> list[bytes]:
        """The encoded frames due for publication at now_ns, oldest first."""
        out = []
        q = self._queue
        while q and q[0][0] <= now_ns:
            out.append(q.popleft()[1])
        self.published += len(out)
        return out

    def stats(self) -> dict[str, int]:
        return {
            "captured": self.captured,
            "dropped": self.dropped,
            "published": self.published,
            "queued": len(self._queue),
            "occluded_samples": self.occluded_samples,
            "skipped": self.skipped,
        }
