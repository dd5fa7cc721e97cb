"""Mocap bridge: raw mocap (positions by rigid-body name) -> the fleet's MocapFrames, with velocities.

Data path (docs/architecture.md): a `MocapSource` yields `RawMocapFrame`s; `MocapBridge.process` maps body names to
fleet ids, filters each body's track and returns the `MocapFrame` that `run_bridge` publishes on
`keys.mocap(fleet)`, one per source frame (the source sets the rate, 100 Hz by default).

Per body, every frame:

- **Name map** (`body_specs`): a fleet robot's `body` -> its id, kind robot; a mission target's `body` -> its id,
  kind target. Names the map does not know are ignored and counted. Disabled robots are left out (no agent
  flies them). Obstacles come from the mission config, not from mocap: published every frame, kind obstacle,
  valid, velocity (0, 0).
- **Velocity**: a critically damped alpha-beta filter (the first-order fading-memory polynomial filter,
  Brookner, "Tracking and Kalman Filtering Made Easy", section 1.2.6). With dt [s] since the body's last
  accepted sample and theta = exp(-dt / tau):  predict p' = p + v dt;  r = z - p';  p = p' + (1 - theta^2) r;
  v = v + (1 - theta)^2 r / dt. tau (`velocity_tau_s`, default 20 ms) is a time constant, so the filter
  behaves alike at 50 or 360 Hz. Why this filter: it follows a constant velocity with no steady-state lag
  (exponential smoothing of finite differences lags by about tau), it keeps two numbers per axis, and it is
  critically damped (no velocity overshoot). Measured in tests/ground/test_bridge.py at 100 Hz with 1 mm
  position noise: velocity noise 17 mm/s against 140 mm/s for a raw finite difference. Its lag: after a
  step from 0 to 0.5 m/s the estimate is within 10% of the new velocity after 80 ms (4 tau, less than one
  policy period) and the position estimate trails by at most 2.3 mm meanwhile. A body's first sample starts the
  track with v = 0, its second sets v to the finite difference (the standard two-point start).
- **Jump gate**: a sample farther than `gate_factor * max_speed * dt + gate_margin_m` from the prediction
  (max_speed: the robot type's, or the mission's target speed) is rejected: the body is published with its
  last estimate and valid=False instead of a teleport (a marker swap or a reflection). When
  `relock_frames` consecutive rejected samples agree with each other, the track restarts there (the body
  really moved, e.g. it was carried), so a gate can never hold a body invalid forever.
- **Lost**: a body missing from the source for up to `lost_after_frames` frames coasts on its prediction
  (still valid); after that it is published valid=False with its last estimate, and its track restarts when
  it is seen again. A body never seen is not in the frame at all.
- **Yaw**: a body's heading [rad] is passed through from its last accepted sample (not filtered; a rejected
  or missing sample keeps the previous one), None when the source gives none. Agents do not need it.

Sources (registry SOURCES, picked with `meca ground --source`): `sim` (the sim plant's raw mocap over zenoh),
`replay` (mocap from an MCAP flight log), `mock` (static bodies from the config, for dry runs) and
`motioncapture` (libmotioncapture's Python bindings: Vicon, Qualisys, OptiTrack, VRPN, NOKOV, ...; imported
only when selected).
"""

from __future__ import annotations

import math
import os
import queue
import re
import socket
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from onboard import keys, protocol
from onboard.clock import Clock
from onboard.errors import ConfigError, MecaError
from onboard.protocol import MocapBody, MocapFrame, RawBody, RawMocapFrame, WireError

if TYPE_CHECKING:
    import zenoh

    from onboard.config import FleetConfig, MissionConfig

MOTIONCAPTURE_INSTALL = "pip install motioncapture"
RATE_MIN_SPAN_NS = 200_000_000  # the rate is measured over at least 0.2 s of frames
MIN_GATE_SPEED_MPS = 0.05  # static targets (target_max_speed_mps = 0) still get a small gate for noise


def bridge_source_id() -> str:
    """This process's id as a mocap source (MocapFrame.source): "bridge:<host>:<pid>", the host name's
    characters that an id cannot hold replaced by "-". Agents hold when two sources publish at once."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:64].lstrip("_.-") or "host"
    return f"bridge:{host}:{os.getpid()}"


class MotionCaptureMissing(MecaError):
    """The motioncapture source was selected but libmotioncapture's Python bindings are not installed."""


# --- Body map -----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BodySpec:
    """A tracked body: its fleet id and kind, and the speed bound [m/s] its jump gate assumes."""

    id: str
    kind: str  # "robot" or "target"
    max_speed_mps: float


def body_specs(fleet: FleetConfig, mission: MissionConfig) -> dict[str, BodySpec]:
    """Mocap body name -> BodySpec: the fleet's enabled robots and the mission's targets, in that order."""
    specs = {r.body: BodySpec(r.id, "robot", r.max_speed_mps) for r in fleet.enabled_robots}
    for t in mission.targets:
        specs[t.body] = BodySpec(t.id, "target", max(mission.target_max_speed_mps, MIN_GATE_SPEED_MPS))
    return specs


def obstacle_bodies(mission: MissionConfig) -> tuple[MocapBody, ...]:
    """The mission's static obstacles as mocap bodies (kind obstacle, valid, zero velocity)."""
    return tuple(MocapBody(o.id, "obstacle", o.position_m, (0.0, 0.0), True) for o in mission.obstacles)


# --- Filter, gate, lost -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BridgeParams:
    """How the bridge filters each body's track (see the module docstring)."""

    velocity_tau_s: float = 0.02  # time constant of the alpha-beta filter [s]
    gate_factor: float = 3.0  # allowed jump = gate_factor * max_speed * dt + gate_margin_m
    gate_margin_m: float = 0.02  # noise and estimate error allowance of the gate [m]
    lost_after_frames: int = 5  # frames a body may be missing and still coast as valid
    relock_frames: int = 10  # consistent rejected samples after which the track restarts there

    def __post_init__(self) -> None:
        if not self.velocity_tau_s > 0 or not self.gate_factor > 0 or self.gate_margin_m < 0:
            raise ConfigError(f"bridge parameters out of range: {self}")
        if self.lost_after_frames < 0 or self.relock_frames < 1:
            raise ConfigError(f"bridge frame counts out of range: {self}")


@dataclass
class _Track:
    """One body's filter state: position p [m], velocity v [m/s] at t_ns [ns] (the last accepted sample)."""

    px: float
    py: float
    t_ns: int
    yaw: float | None = None  # heading of the last accepted sample [rad]
    vx: float = 0.0
    vy: float = 0.0
    samples: int = 1
    missing: int = 0  # consecutive source frames without this body
    rejected: int = 0  # consecutive samples rejected by the gate
    candidate: tuple[float, float, int] | None = None  # the last rejected sample (x, y, t_ns)
    valid: bool = True


@dataclass
class BridgeStats:
    """Counters since start; gated / lost / relocked count events per body id (a sample rejected, a body
    lost, a track restarted at a new place). Read a copy: `MocapBridge.stats_snapshot()`."""

    frames_in: int = 0
    frames_out: int = 0
    out_of_order: int = 0
    unencodable: int = 0
    unknown_bodies: set[str] = field(default_factory=set)
    gated: dict[str, int] = field(default_factory=dict)
    lost: dict[str, int] = field(default_factory=dict)
    relocked: dict[str, int] = field(default_factory=dict)


class MocapBridge:
    """Turns raw frames into MocapFrames (pure: no zenoh, no clock; `process` is called from one thread).

    source_id: the frames' `source` (default `bridge_source_id()`, this process's)."""

    def __init__(
        self,
        specs: Mapping[str, BodySpec],
        obstacles: tuple[MocapBody, ...] = (),
        params: BridgeParams | None = None,
        source_id: str | None = None,
    ) -> None:
        self.specs = dict(specs)
        self.source_id = bridge_source_id() if source_id is None else source_id  # MocapFrame.source
        self.obstacles = tuple(obstacles)
        self.params = params or BridgeParams()
        self.stats = BridgeStats()
        self._stats_lock = threading.Lock()  # the bridge thread counts, the station's thread reads
        self._tracks: dict[str, _Track] = {}  # by body name
        self._last_t_ns: int | None = None
        self._times: deque[int] = deque()  # capture times of the last second, for the rate
        self._rate_hz: float | None = None

    @property
    def rate_hz(self) -> float | None:
        """Source frames per second over the last second of capture time; None before 0.2 s of frames."""
        return self._rate_hz

    def process(self, raw: RawMocapFrame) -> MocapFrame | None:
        """The MocapFrame of one raw frame; None (counted) when its t_ns is not after the previous frame's."""
        self.stats.frames_in += 1
        if self._last_t_ns is not None and raw.t_ns <= self._last_t_ns:
            self.stats.out_of_order += 1
            return None
        self._last_t_ns = raw.t_ns
        self._times.append(raw.t_ns)
        while self._times[0] < raw.t_ns - 1_000_000_000:
            self._times.popleft()
        span_ns = self._times[-1] - self._times[0]
        if span_ns >= RATE_MIN_SPAN_NS:  # computed here, so another thread reads one float
            self._rate_hz = (len(self._times) - 1) * 1e9 / span_ns

        seen = set()
        for b in raw.bodies:
            spec = self.specs.get(b.name)
            if spec is None:
                if b.name not in self.stats.unknown_bodies:
                    with self._stats_lock:
                        self.stats.unknown_bodies.add(b.name)
                continue
            seen.add(b.name)
            self._update(b.name, spec, b.position_m, raw.t_ns, b.yaw_rad)
        out = []
        for name, spec in self.specs.items():
            track = self._tracks.get(name)
            if track is None:
                continue
            if name not in seen:
                self._missing(name, spec, track)
            out.append(self._body(spec, track, raw.t_ns))
        self.stats.frames_out += 1
        return MocapFrame(raw.seq, raw.t_ns, (*out, *self.obstacles), source=self.source_id)

    def _update(
        self, name: str, spec: BodySpec, z: tuple[float, float], t_ns: int, yaw: float | None = None
    ) -> None:
        p = self.params
        track = self._tracks.get(name)
        if track is None or track.missing > p.lost_after_frames:
            self._tracks[name] = _Track(z[0], z[1], t_ns, yaw)  # first sighting, or back after being lost
            return
        track.missing = 0
        dt = (t_ns - track.t_ns) * 1e-9
        pred_x, pred_y = track.px + track.vx * dt, track.py + track.vy * dt
        gate_m = p.gate_factor * spec.max_speed_mps * dt + p.gate_margin_m
        if math.hypot(z[0] - pred_x, z[1] - pred_y) > gate_m:
            self._reject(name, spec, track, z, t_ns, yaw)
            return
        if track.samples == 1:
            # Two-point start: the velocity is the finite difference, the position the sample.
            track.vx, track.vy = (z[0] - track.px) / dt, (z[1] - track.py) / dt
            track.px, track.py = z
        else:
            theta = math.exp(-dt / p.velocity_tau_s)
            alpha, beta = 1.0 - theta * theta, (1.0 - theta) ** 2
            rx, ry = z[0] - pred_x, z[1] - pred_y
            track.px, track.py = pred_x + alpha * rx, pred_y + alpha * ry
            track.vx += beta * rx / dt
            track.vy += beta * ry / dt
        # No body outruns its gate speed: a tiny dt between two samples must not make a huge velocity.
        v_max = p.gate_factor * spec.max_speed_mps
        speed = math.hypot(track.vx, track.vy)
        if speed > v_max:
            track.vx, track.vy = track.vx * v_max / speed, track.vy * v_max / speed
        track.t_ns = t_ns
        track.yaw = yaw
        track.samples += 1
        track.rejected = 0
        track.candidate = None
        track.valid = True

    def _reject(
        self, name: str, spec: BodySpec, track: _Track, z: tuple[float, float], t_ns: int, yaw: float | None
    ) -> None:
        p = self.params
        self._count(self.stats.gated, spec.id)
        track.valid = False
        c = track.candidate
        if c is not None:
            dt_c = (t_ns - c[2]) * 1e-9
            agrees = math.hypot(z[0] - c[0], z[1] - c[1]) <= p.gate_factor * spec.max_speed_mps * dt_c + (
                p.gate_margin_m
            )
            track.rejected = track.rejected + 1 if agrees else 1
        else:
            track.rejected = 1
        track.candidate = (z[0], z[1], t_ns)
        if track.rejected >= p.relock_frames:
            # The rejected samples agree with each other: the body is really there now.
            self._tracks[name] = _Track(z[0], z[1], t_ns, yaw)
            self._count(self.stats.relocked, spec.id)

    def _missing(self, name: str, spec: BodySpec, track: _Track) -> None:
        track.missing += 1
        if track.missing == self.params.lost_after_frames + 1:
            self._count(self.stats.lost, spec.id)

    def _count(self, counter: dict[str, int], body_id: str) -> None:
        with self._stats_lock:
            counter[body_id] = counter.get(body_id, 0) + 1

    def stats_snapshot(self) -> BridgeStats:
        """A copy of the counters, safe to read from another thread."""
        with self._stats_lock:
            s = self.stats
            return BridgeStats(
                s.frames_in,
                s.frames_out,
                s.out_of_order,
                s.unencodable,
                set(s.unknown_bodies),
                dict(s.gated),
                dict(s.lost),
                dict(s.relocked),
            )

    def _body(self, spec: BodySpec, track: _Track, t_ns: int) -> MocapBody:
        lost = track.missing > self.params.lost_after_frames
        if track.missing and not lost and track.valid:
            dt = (t_ns - track.t_ns) * 1e-9  # coasting: the prediction at this frame's time
            pos = (track.px + track.vx * dt, track.py + track.vy * dt)
        else:
            pos = (track.px, track.py)
        return MocapBody(spec.id, spec.kind, pos, (track.vx, track.vy), track.valid and not lost, track.yaw)


# --- Sources ------------------------------------------------------------------------------------------------


class MocapSource(Protocol):
    """A stream of raw mocap frames. `open` may raise MecaError (one line saying what to do)."""

    name: str

    def open(self) -> None:
        """Connect or start; called once before next_frame."""

    def next_frame(self, timeout_s: float) -> RawMocapFrame | None:
        """The next frame, waiting up to timeout_s [s of wall time]; None when there is none yet."""

    @property
    def finished(self) -> bool:
        """True when the source has no more frames (a replay that reached its end)."""

    def close(self) -> None:
        """Release the connection; idempotent."""


@dataclass(frozen=True)
class SourceOptions:
    """What the sources need; each uses its own part. session: for `sim`; replay_*: for `replay`;
    mocap_*: for `motioncapture` (type as libmotioncapture names it, e.g. vicon, optitrack, qualisys, nokov,
    vrpn, mock; host; further connection arguments)."""

    fleet: FleetConfig
    mission: MissionConfig
    clock: Clock
    session: zenoh.Session | None = None
    replay_path: Path | None = None
    replay_loop: bool = False
    mocap_type: str = "mock"
    mocap_host: str | None = None
    mocap_args: Mapping[str, str] = field(default_factory=dict)


class SimSource:
    """The sim plant's raw mocap (`keys.raw_mocap`) over zenoh. The zenoh callback only queues the bytes;
    decoding happens in next_frame (malformed payloads are counted and dropped)."""

    name = "sim"
    QUEUE_FRAMES = 1024  # 10 s at 100 Hz: the bridge keeps up, the bound only protects memory

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self._session = session
        self.key = keys.raw_mocap(fleet)
        self._queue: queue.Queue[bytes] = queue.Queue(self.QUEUE_FRAMES)
        self._sub: Any = None
        self.malformed = 0
        self.dropped = 0
        self.finished = False

    @classmethod
    def from_options(cls, o: SourceOptions) -> SimSource:
        if o.session is None:
            raise ConfigError("the sim mocap source needs a zenoh session")
        return cls(o.session, o.fleet.fleet)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            self.dropped += 1

    def open(self) -> None:
        self._sub = self._session.declare_subscriber(self.key, self._on_sample)

    def next_frame(self, timeout_s: float) -> RawMocapFrame | None:
        try:
            payload = self._queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None
        try:
            return protocol.decode_raw_mocap_frame(payload)
        except WireError:
            self.malformed += 1
            return None

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class _Paced:
    """Frames due at clock times: waits on the clock (so a scaled clock replays faster)."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._wake = threading.Event()  # never set: a sleep that can be bounded in wall time

    def wait_until(self, due_ns: int, timeout_s: float) -> bool:
        """Sleep until clock time due_ns, at most timeout_s wall seconds; True when it is due."""
        left_s = (due_ns - self.clock.now_ns()) * 1e-9
        if left_s <= 0:
            return True
        if left_s / self.clock.scale > timeout_s:
            self.idle(timeout_s)
            return False
        self.clock.sleep(left_s)
        return True

    def idle(self, timeout_s: float) -> None:
        """Wait timeout_s wall seconds."""
        self.clock.wait(self._wake, timeout_s * self.clock.scale)


def mock_layout(fleet: FleetConfig, mission: MissionConfig) -> dict[str, tuple[float, float]]:
    """Static positions [m] for a dry run: robots in a row 0.3 m inside the arena's lower edge, targets in a
    row across the middle (body name -> position)."""
    (x0, x1), (y0, y1) = mission.arena.x_m, mission.arena.y_m
    robots, targets = fleet.enabled_robots, mission.targets

    def row(n: int, y: float) -> list[tuple[float, float]]:
        return [(x0 + (x1 - x0) * (i + 1) / (n + 1), y) for i in range(n)]

    out = {r.body: p for r, p in zip(robots, row(len(robots), y0 + 0.3), strict=True)}
    out.update({t.body: p for t, p in zip(targets, row(len(targets), (y0 + y1) / 2), strict=True)})
    return out


class MockSource:
    """Static bodies at a fixed rate [Hz], for dry runs and tests (positions by body name)."""

    name = "mock"
    finished = False

    def __init__(self, positions: Mapping[str, tuple[float, float]], rate_hz: float, clock: Clock) -> None:
        self.bodies = tuple(RawBody(n, p) for n, p in positions.items())
        self.rate_hz = float(rate_hz)
        self._pace = _Paced(clock)
        self._clock = clock
        self._seq = 0
        self._t0_ns = 0

    @classmethod
    def from_options(cls, o: SourceOptions) -> MockSource:
        return cls(mock_layout(o.fleet, o.mission), o.mission.mocap_rate_hz, o.clock)

    def open(self) -> None:
        self._t0_ns = self._clock.now_ns()

    def next_frame(self, timeout_s: float) -> RawMocapFrame | None:
        # Deadlines from the start time, so the rate does not drift with the time spent per frame.
        due = self._t0_ns + round(self._seq * 1e9 / self.rate_hz)
        if not self._pace.wait_until(due, timeout_s):
            return None
        frame = RawMocapFrame(self._seq, max(due, self._clock.now_ns()), self.bodies)
        self._seq += 1
        return frame

    def close(self) -> None:
        pass


def read_mocap_log(path: Path, id_to_body: Mapping[str, str] | None = None) -> list[RawMocapFrame]:
    """The mocap frames of an MCAP flight log, as raw frames in log order.

    Uses the channel with schema meca.RawMocapFrame when the file has one (the plant's raw output), else the
    meca.MocapFrame channel (the bridge's output): its valid robots and targets, renamed back to their body
    names with id_to_body (obstacles are left out; the bridge adds them from the mission config).
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    if not Path(path).is_file():
        raise ConfigError(f"{path}: replay file not found")
    raw: list[RawMocapFrame] = []
    processed: list[RawMocapFrame] = []
    id_to_body = dict(id_to_body or {})
    try:
        with open(path, "rb") as f:
            for schema, _channel, message in make_reader(f).iter_messages():
                name = schema.name if schema is not None else ""
                try:
                    if name == RawMocapFrame.SCHEMA_NAME:
                        raw.append(protocol.decode_raw_mocap_frame(message.data))
                    elif name == MocapFrame.SCHEMA_NAME:
                        fr = protocol.decode_mocap_frame(message.data)
                        bodies = tuple(
                            RawBody(id_to_body.get(b.id, b.id), b.position_m, b.yaw_rad)
                            for b in fr.bodies
                            if b.valid and b.kind != "obstacle"
                        )
                        processed.append(RawMocapFrame(fr.seq, fr.t_ns, bodies))
                except WireError:
                    continue  # a damaged message in a salvaged log: skip it
    except (McapError, OSError, ValueError, EOFError) as exc:
        raise ConfigError(f"{path}: cannot read the MCAP file: {str(exc)[:120]}") from None
    frames = raw or processed
    if not frames:
        raise ConfigError(f"{path}: no {RawMocapFrame.SCHEMA_NAME} or {MocapFrame.SCHEMA_NAME} messages")
    frames.sort(key=lambda fr: fr.t_ns)
    return frames


class ReplaySource:
    """Mocap from an MCAP flight log, paced by the recorded capture times on the process's clock.

    Frames are re-stamped with the current clock time (agents judge mocap freshness by t_ns) and renumbered;
    the spacing between frames is the recorded one. At the end it stops (`finished`), or starts over (loop).
    """

    name = "replay"

    def __init__(self, frames: list[RawMocapFrame], clock: Clock, loop: bool = False) -> None:
        self.frames = frames
        self.loop = loop
        self._clock = clock
        self._pace = _Paced(clock)
        self._i = 0
        self._seq = 0
        self._offset_ns = 0  # clock time minus recorded time
        self.finished = False

    @classmethod
    def from_options(cls, o: SourceOptions) -> ReplaySource:
        if o.replay_path is None:
            raise ConfigError("the replay mocap source needs a file: --replay FILE.mcap")
        id_to_body = {r.id: r.body for r in o.fleet.robots} | {t.id: t.body for t in o.mission.targets}
        return cls(read_mocap_log(o.replay_path, id_to_body), o.clock, o.replay_loop)

    def open(self) -> None:
        self._offset_ns = self._clock.now_ns() - self.frames[0].t_ns

    def next_frame(self, timeout_s: float) -> RawMocapFrame | None:
        if self._i >= len(self.frames):
            if not self.loop:
                self.finished = True
                self._pace.idle(timeout_s)
                return None
            period_ns = max(1, self.frames[-1].t_ns - self.frames[0].t_ns) + 10_000_000
            self._offset_ns += period_ns
            self._i = 0
        src = self.frames[self._i]
        due = src.t_ns + self._offset_ns
        if not self._pace.wait_until(due, timeout_s):
            return None
        self._i += 1
        self._seq += 1
        return RawMocapFrame(self._seq, max(due, self._clock.now_ns()), src.bodies)

    def close(self) -> None:
        pass


def yaw_from_quaternion(w: float, x: float, y: float, z: float) -> float | None:
    """The heading [rad, in [-pi, pi]] of a rotation given as a quaternion (w, x, y, z): the yaw of its
    z-y'-x'' Euler angles, i.e. the angle about world z of the body's x axis projected onto the ground plane.

    The quaternion need not be unit length (both atan2 arguments scale with its squared norm). None when it
    is not finite or is (close to) zero, as some systems report an untracked orientation.
    """
    n2 = w * w + x * x + y * y + z * z
    if not math.isfinite(n2) or n2 < 1e-12:
        return None
    yaw = math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)
    return max(-math.pi, min(math.pi, yaw))


class MotionCaptureSource:
    """A real mocap system through libmotioncapture's Python bindings (`pip install motioncapture`).

    `motioncapture.connect(type, {"hostname": host, ...})`; a reader thread waits for each frame and queues
    the rigid bodies' x, y [m] and yaw (`yaw_from_quaternion` of the body's `rotation`, a Quaternion with
    w, x, y, z; z, roll and pitch are dropped: the robots are planar). libmotioncapture gives no capture time
    on every system, so t_ns is the receive time on the process clock (the system's own latency, a few ms,
    is not subtracted). Bodies with a non-finite position (occluded on some systems) are left out, so the
    bridge treats them as missing; a non-finite orientation gives yaw None.
    """

    name = "motioncapture"
    QUEUE_FRAMES = 256

    def __init__(self, system: str, args: Mapping[str, str], clock: Clock) -> None:
        self.system = system
        self.args = dict(args)
        self._clock = clock
        self._queue: queue.Queue[RawMocapFrame] = queue.Queue(self.QUEUE_FRAMES)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None
        self.dropped = 0
        self.finished = False

    @classmethod
    def from_options(cls, o: SourceOptions) -> MotionCaptureSource:
        args = dict(o.mocap_args)
        if o.mocap_host is not None:
            args["hostname"] = o.mocap_host
        return cls(o.mocap_type, args, o.clock)

    def open(self) -> None:
        try:
            import motioncapture
        except ModuleNotFoundError as exc:
            if exc.name != "motioncapture":
                raise
            raise MotionCaptureMissing(
                f"the motioncapture source needs libmotioncapture's Python bindings: {MOTIONCAPTURE_INSTALL}"
            ) from None
        try:
            mc = motioncapture.connect(self.system, self.args)
        except RuntimeError as exc:
            raise MecaError(f"motioncapture: cannot connect to {self.system!r} {self.args}: {exc}") from None
        self._thread = threading.Thread(target=self._read, args=(mc,), name="motioncapture", daemon=True)
        self._thread.start()

    def _read(self, mc: Any) -> None:
        seq = 0
        try:
            while not self._stop.is_set():
                mc.waitForNextFrame()
                t_ns = self._clock.now_ns()
                bodies = []
                for name, rb in mc.rigidBodies.items():
                    x, y = float(rb.position[0]), float(rb.position[1])
                    if math.isfinite(x) and math.isfinite(y):
                        q = rb.rotation
                        yaw = yaw_from_quaternion(float(q.w), float(q.x), float(q.y), float(q.z))
                        bodies.append(RawBody(str(name), (x, y), yaw))
                try:
                    self._queue.put_nowait(RawMocapFrame(seq, t_ns, tuple(bodies)))
                except queue.Full:
                    self.dropped += 1
                seq += 1
        except (RuntimeError, WireError) as exc:  # the SDK lost the system, or sent an unusable name
            self.error = str(exc)[:200]
            self.finished = True

    def next_frame(self, timeout_s: float) -> RawMocapFrame | None:
        try:
            return self._queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)  # waitForNextFrame returns at the next frame
            self._thread = None


SOURCES: dict[str, Callable[[SourceOptions], MocapSource]] = {
    "sim": SimSource.from_options,
    "replay": ReplaySource.from_options,
    "mock": MockSource.from_options,
    "motioncapture": MotionCaptureSource.from_options,
}


def make_source(name: str, options: SourceOptions) -> MocapSource:
    """The source registered under `name` (ConfigError listing the choices for an unknown one)."""
    factory = SOURCES.get(name)
    if factory is None:
        raise ConfigError(f"unknown mocap source {name!r} (choose from {', '.join(SOURCES)})")
    return factory(options)


# --- Running ------------------------------------------------------------------------------------------------


def run_bridge(
    source: MocapSource,
    bridge: MocapBridge,
    publish: Callable[[bytes], None],
    stop: threading.Event,
    on_frame: Callable[[MocapFrame], None] | None = None,
    poll_s: float = 0.05,
) -> None:
    """Publish one MocapFrame per source frame until `stop` is set or the source is finished (call it in
    its own thread; the source must be open). on_frame gets each published frame (keep it quick)."""
    while not stop.is_set() and not source.finished:
        raw = source.next_frame(poll_s)
        if raw is None:
            continue
        try:
            frame = bridge.process(raw)
            payload = None if frame is None else protocol.encode(frame)
        except WireError:  # e.g. more bodies than a frame may hold: counted, the stream goes on
            bridge.stats.unencodable += 1
            continue
        if frame is None or payload is None:
            continue
        publish(payload)
        if on_frame is not None:
            on_frame(frame)
