"""The flight recorder: every message of a fleet into a crash-safe MCAP file, with Foxglove scene and log
channels. Reading, reviewing and salvaging the files is `ground.flightlog`'s.

File layout written by FlightRecorder (MCAP, chunked, zstd):

    a channel per key of a known topic (onboard.protocol.TOPIC_SCHEMAS: `meca/<fleet>/mocap`, `.../mission`,
        `.../robot/<id>/cmd`, `.../robot/<id>/status`, ...), named by the key: message encoding json,
        schema = onboard.protocol.SCHEMAS[<type>] (jsonschema), the payload bytes as received;
        log_time = receive time, publish_time = the message's t_ns (send time).
    the same topic once more with message encoding `application/octet-stream` and no schema, metadata
        {"meca.rejected": "true"}: payloads on a known key that failed strict decoding, kept raw.
    other keys under meca/<fleet>/**: json without a schema (or octet-stream when not JSON).
    `meca/<fleet>/alive`: meca.AliveEvent, one per liveliness token put or delete under alive/**.
    `/scene`: foxglove.SceneUpdate at scene_rate_hz from the mocap frames, each after a foxglove.FrameTransforms
        of the same frame on `/tf` (world -> each robot and target, ground.foxglove.frame_transforms);
        `/log`: foxglove.Log.
    metadata: what the caller passes (mission, fleet, model, software), `recorder` at the start and
    `recorder_end` just before the summary.

Crash safety: zenoh callbacks only push (key, payload, receive time) into a queue; one writer thread writes,
and finishes the current chunk (flush + fsync) so that no received message stays unwritten for longer than
flush_interval_s. A killed recorder leaves a file without summary or footer, which the review reads as it is
and `ground.flightlog.recover` turns into a complete one; only the last unflushed part (at most
flush_interval_s of data) is lost.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import os
import platform
import queue
import subprocess
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from ground import foxglove
from onboard import keys, protocol
from onboard.clock import Clock, clock_from_env
from onboard.errors import MecaError

if TYPE_CHECKING:
    import zenoh

    from onboard.config import FleetConfig, MissionConfig

SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
LOG_TOPIC = "/log"
LOGGER_NAME = "meca.recorder"
JSON_ENCODING = "json"
RAW_ENCODING = "application/octet-stream"
SCHEMA_ENCODING = "jsonschema"
MAX_BACKLOG = 200_000  # queued messages (about 3 minutes of a 10-robot fleet): past it new ones are dropped
CLOSE_TIMEOUT_S = 5.0
_BATCH = 2000  # messages written between two flush checks

ALIVE_SCHEMA_NAME = "meca.AliveEvent"
ALIVE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": ALIVE_SCHEMA_NAME,
    "description": "A liveliness token of a fleet process appeared (alive true) or went away (alive false).",
    "type": "object",
    "properties": {
        "key": {"type": "string", "description": "the token's key expression"},
        "role": {"type": ["string", "null"]},
        "id": {"type": ["string", "null"]},
        "alive": {"type": "boolean"},
        "t_ns": {"type": "integer", "minimum": 0, "description": "receive time [ns, recorder clock]"},
    },
    "required": ["key", "role", "id", "alive", "t_ns"],
    "additionalProperties": False,
}

# Queue items: (kind, ...). A tuple per item: the callback must stay cheap.
_MSG, _ALIVE, _LOG, _STOP = 0, 1, 2, 3


class RecorderError(MecaError):
    """The recorder could not write its file (disk full, permissions) or finish it in time."""


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


@dataclass
class _KeyInfo:
    topic: str  # the MCAP channel topic: the key expression
    cls: type | None  # message type of a known key, None for other keys
    channel: int = 0  # json channel, 0 until its first message
    raw_channel: int = 0  # octet-stream channel for rejected or non-JSON payloads
    seq: itertools.count = field(default_factory=lambda: itertools.count(1))


class FlightRecorder:
    """Records every message on meca/<fleet>/** of a zenoh session into an MCAP file at `path`.

    metadata: MCAP metadata records name -> {key: value} written at the start (mission config, fleet,
    model sha256, software version: see `config_metadata`); values that are not strings are stored as
    JSON. clock: the process's clock (receive times and log times, [ns]); default `clock_from_env()`.
    flush_interval_s [s]: no received message stays unwritten (not yet handed to the OS and fsynced) longer
    than this: the writer finishes its chunk when the oldest unflushed message is half that old.
    scene_rate_hz [Hz]: foxglove.SceneUpdate messages per second of mocap time (0: none).
    radii_m: disc radius [m] per body id (or kind) in the scene, e.g. `body_radii(fleet, mission)`; default
    the paper's radii per kind.

    The session stays the caller's: close() undeclares the recorder's subscribers, the caller closes the
    session afterwards. Thread-safe: set_annotation and log_event may be called from any thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        path: Path,
        metadata: dict[str, dict[str, str]],
        clock: Clock | None = None,
        flush_interval_s: float = 1.0,
        scene_rate_hz: float = 10.0,
        radii_m: Mapping[str, float] | None = None,
    ) -> None:
        self.fleet = keys.check_id(fleet, "fleet id")
        if not 0.01 <= flush_interval_s <= 60.0:
            raise ValueError(f"flush_interval_s must be in [0.01, 60] s, got {flush_interval_s}")
        if not 0.0 <= scene_rate_hz <= 1000.0:
            raise ValueError(f"scene_rate_hz must be in [0, 1000] Hz, got {scene_rate_hz}")
        self.path = Path(path)
        self._session = session
        self._metadata = {str(name): _string_map(name, data) for name, data in metadata.items()}
        self._clock = clock if clock is not None else clock_from_env()
        self.flush_interval_s = float(flush_interval_s)
        # Flush when the oldest unflushed message is half the interval old: the other half is the margin for
        # a busy machine (the writer thread late, a slow fsync), so the bound holds under load too.
        self._flush_after_s = 0.5 * self.flush_interval_s
        self.scene_rate_hz = float(scene_rate_hz)
        self._scene_period_ns = int(1e9 / scene_rate_hz) if scene_rate_hz > 0 else 0
        self._next_scene_ns: int | None = None
        self._radii_m = {str(k): float(v) for k, v in (radii_m or {}).items()}
        self._queue: queue.SimpleQueue[tuple] = queue.SimpleQueue()
        self._lock = threading.Lock()  # counts and drop counters
        self._close_lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._dropped = 0  # queue overflow
        self._rejected = 0  # failed strict decoding (kept raw)
        self._flushes = 0
        self._annotation: tuple[dict[str, str] | None, float | None] = (None, None)
        self._state = "new"
        self._error: BaseException | None = None
        self._keys: dict[str, _KeyInfo] = {}
        self._subscribers: list[Any] = []
        self._thread: threading.Thread | None = None
        self._file: io.BufferedWriter | None = None
        self._writer: Writer | None = None
        self._start_ns = 0
        self._log_channel = self._scene_channel = self._tf_channel = self._alive_channel = 0
        self._json_schemas: dict[str, int] = {}

    # --- Public API ---------------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the file, write the header and metadata, start the writer thread, then subscribe to
        meca/<fleet>/** (and, where the session supports it, to the liveliness tokens under alive/**)."""
        import zenoh

        with self._close_lock:
            if self._state != "new":
                raise RuntimeError(f"recorder already {self._state}")
            self._open()
            self._state = "recording"
            self._thread = threading.Thread(target=self._run, name="meca-recorder", daemon=True)
            self._thread.start()
            key = keys.all_under(self.fleet)
            self._subscribers.append(self._session.declare_subscriber(key, self._on_sample))
            try:
                alive = self._session.liveliness().declare_subscriber(
                    keys.alive_all(self.fleet), self._on_alive, history=True
                )
                self._subscribers.append(alive)
            except zenoh.ZError as exc:  # recording goes on without presence events
                self.log_event("warning", f"no liveliness subscriber: {exc}")
        self.log_event("info", f"recorder started: {key} to {self.path}")

    def set_annotation(self, groups: dict[str, str] | None, rho_m: float | None) -> None:
        """Set the scene's groups (robot id -> target id, robots coloured by target) and rho [m] (the circle
        drawn around each target); None clears either."""
        groups = None if groups is None else {str(k): str(v) for k, v in groups.items()}
        self._annotation = (groups, None if rho_m is None else float(rho_m))

    def log_event(self, level: str, message: str, t_ns: int | None = None) -> None:
        """Write a foxglove.Log message on /log (level: debug, info, warning, error, fatal; t_ns: the event's
        time [ns], default now). Ignored once the recorder is closed."""
        lvl = foxglove.log_level(level)
        now = self._clock.now_ns()
        if self._state != "closed":
            self._queue.put((_LOG, lvl, str(message), now if t_ns is None else int(t_ns), now))

    def counts(self) -> dict[str, int]:
        """Messages written so far per MCAP topic (rejected raw payloads included under their key)."""
        with self._lock:
            return dict(self._counts)

    def stats(self) -> dict[str, int]:
        """Totals: written messages, messages dropped because the queue was full, payloads that failed strict
        decoding (written raw), chunk flushes, and the current queue length."""
        with self._lock:
            written = sum(self._counts.values())
            return {
                "written": written,
                "dropped": self._dropped,
                "rejected": self._rejected,
                "flushes": self._flushes,
                "backlog": self._queue.qsize(),
            }

    @property
    def closed(self) -> bool:
        return self._state == "closed"

    def close(self) -> None:
        """Undeclare the subscribers, write what is queued, then the summary and footer; idempotent.

        Takes about the time to write the backlog (milliseconds at a fleet's rates). Raises RecorderError when
        the file could not be written or finished (the part already written can be salvaged with recover).
        """
        import zenoh

        with self._close_lock:
            if self._state == "closed":
                return
            if self._state == "new":
                self._state = "closed"
                return
            for sub in self._subscribers:
                # ZError: the caller closed the session first, so nothing more can arrive anyway.
                with contextlib.suppress(zenoh.ZError):
                    sub.undeclare()
            self._subscribers.clear()
            self._queue.put((_STOP, self._clock.now_ns()))
            assert self._thread is not None
            self._thread.join(CLOSE_TIMEOUT_S)
            self._state = "closed"
            if self._thread.is_alive():
                raise RecorderError(
                    f"{self.path}: the writer did not finish within {CLOSE_TIMEOUT_S:g} s; "
                    f"salvage the file with `meca log recover {self.path} -o FIXED.mcap`"
                )
        if self._error is not None:
            raise RecorderError(f"{self.path}: recording failed: {self._error}") from self._error

    def __enter__(self) -> FlightRecorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- Zenoh callbacks: hand over and return ------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._queue.qsize() >= MAX_BACKLOG:
            with self._lock:
                self._dropped += 1
            return
        payload = sample.payload.to_bytes()
        self._queue.put((_MSG, str(sample.key_expr), payload, self._clock.now_ns(), time.monotonic()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        import zenoh

        put = sample.kind == zenoh.SampleKind.PUT
        self._queue.put((_ALIVE, str(sample.key_expr), put, self._clock.now_ns()))

    def enqueue(self, key: str, payload: bytes, recv_t_ns: int) -> None:
        """What the sample callback does with a message, for benchmarks that feed the writer without zenoh
        (`ground.bench_flightlog`)."""
        self._queue.put((_MSG, key, payload, recv_t_ns, time.monotonic()))

    # --- Writer thread ------------------------------------------------------------------------------------

    def _open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed by _finish in the writer thread
        except OSError as exc:
            raise RecorderError(f"{self.path}: cannot create the flight log: {exc.strerror}") from None
        try:
            self._write_head()
        except OSError as exc:
            with contextlib.suppress(OSError):
                self._file.close()  # flushes the buffer again, and fails again
            raise RecorderError(f"{self.path}: cannot write the flight log: {exc.strerror or exc}") from None

    def _write_head(self) -> None:
        """Header, metadata records, the log and scene channels; flushed to disk."""
        writer = Writer(self._file, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"meca-hil {_software_version()} ({LIBRARY_IDENTIFIER})")
        self._writer = writer
        self._start_ns = self._clock.now_ns()
        for name, data in self._metadata.items():
            writer.add_metadata(name, data)
        writer.add_metadata(
            "recorder",
            {
                "start_time_ns": str(self._start_ns),
                "clock_scale": f"{self._clock.scale:g}",
                "fleet": self.fleet,
                "key_expr": keys.all_under(self.fleet),
                "flush_interval_s": f"{self.flush_interval_s:g}",
                "scene_rate_hz": f"{self.scene_rate_hz:g}",
                "scene_topic": SCENE_TOPIC,
                "tf_topic": TF_TOPIC,
                "log_topic": LOG_TOPIC,
                "host": platform.node(),
            },
        )
        self._log_channel = writer.register_channel(
            LOG_TOPIC, JSON_ENCODING, self._schema(foxglove.LOG, foxglove.schema_text(foxglove.LOG))
        )
        if self._scene_period_ns:
            scene_schema = self._schema(foxglove.SCENE_UPDATE, foxglove.schema_text(foxglove.SCENE_UPDATE))
            self._scene_channel = writer.register_channel(SCENE_TOPIC, JSON_ENCODING, scene_schema)
            tf_schema = self._schema(
                foxglove.FRAME_TRANSFORMS, foxglove.schema_text(foxglove.FRAME_TRANSFORMS)
            )
            self._tf_channel = writer.register_channel(TF_TOPIC, JSON_ENCODING, tf_schema)
        self._flush()  # the header and metadata are on disk before the first message

    def _schema(self, name: str, data: bytes) -> int:
        if name not in self._json_schemas:
            assert self._writer is not None
            self._json_schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, data)
        return self._json_schemas[name]

    def _run(self) -> None:
        get = self._queue.get
        # time.monotonic() when the oldest message not yet flushed was received (or, for log and liveliness
        # events, written). Durability is a wall-time property whatever the mission clock's scale: monotonic.
        pending_since: float | None = None
        try:
            while True:
                wait_s = (
                    0.05
                    if pending_since is None
                    else self._flush_after_s - (time.monotonic() - pending_since)
                )
                try:
                    item = get(timeout=min(0.05, max(0.0, wait_s)))
                except queue.Empty:
                    item = None
                n = 0
                stop = None
                while item is not None:
                    if item[0] == _STOP:
                        stop = item
                        break
                    self._handle(item)
                    if pending_since is None:
                        pending_since = item[4] if item[0] == _MSG else time.monotonic()
                    n += 1
                    if n >= _BATCH:
                        break
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        item = None
                if stop is not None:
                    self._finish(stop[1])
                    return
                if pending_since is not None and time.monotonic() - pending_since >= self._flush_after_s:
                    self._flush()
                    pending_since = None
        # Disk full, a file closed under us, or a bug: the thread must not die silently, close() reports it.
        except Exception as exc:  # noqa: BLE001
            self._error = exc
            if self._file is not None:
                with contextlib.suppress(OSError, ValueError):
                    self._file.close()  # what was written stays salvageable with recover

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == _MSG:
            self._write_sample(item[1], item[2], item[3])
        elif kind == _LOG:
            _, level, message, t_ns, log_time = item
            data = _dumps(foxglove.log_message(level, message, t_ns, LOGGER_NAME))
            self._write(self._log_channel, LOG_TOPIC, log_time, data, t_ns, 0)
        elif kind == _ALIVE:
            self._write_alive(item[1], item[2], item[3])

    def _write(
        self, channel: int, topic: str, log_time: int, data: bytes, publish_time: int, seq: int
    ) -> None:
        assert self._writer is not None
        self._writer.add_message(channel, log_time, data, publish_time, seq & 0xFFFFFFFF)
        with self._lock:
            self._counts[topic] = self._counts.get(topic, 0) + 1

    def _key_info(self, key: str) -> _KeyInfo:
        info = self._keys.get(key)
        if info is None:
            try:
                topic = keys.parse(key).topic
            except keys.KeyExprError:
                topic = None
            name = protocol.TOPIC_SCHEMAS.get(topic) if topic is not None else None
            info = _KeyInfo(key, protocol.MESSAGE_TYPES[name] if name else None)
            self._keys[key] = info
        return info

    def _write_sample(self, key: str, payload: bytes, recv: int) -> None:
        assert self._writer is not None
        info = self._key_info(key)
        publish = recv
        msg = None
        raw = False
        if info.cls is not None:
            try:
                msg = protocol.decode(info.cls, payload)
            except protocol.WireError:
                raw = True
                with self._lock:
                    self._rejected += 1
            else:
                sent = msg.command.t_ns if info.cls is protocol.SignedMission else getattr(msg, "t_ns", None)
                publish = recv if sent is None else sent
        else:
            try:
                obj = json.loads(payload)
            except ValueError:
                raw = True
            else:
                t = obj.get("t_ns") if isinstance(obj, dict) else None
                if type(t) is int and 0 <= t <= protocol.MAX_UINT:
                    publish = t
        if raw:
            if not info.raw_channel:
                info.raw_channel = self._writer.register_channel(
                    key, RAW_ENCODING, 0, {"meca.rejected": "true"}
                )
            channel = info.raw_channel
        else:
            if not info.channel:
                schema = 0
                if info.cls is not None:
                    name = info.cls.SCHEMA_NAME
                    schema = self._schema(name, json.dumps(protocol.SCHEMAS[name], indent=1).encode())
                info.channel = self._writer.register_channel(key, JSON_ENCODING, schema)
            channel = info.channel
        self._write(channel, key, recv, payload, publish, next(info.seq))
        if type(msg) is protocol.MocapFrame and self._scene_period_ns:
            self._maybe_scene(msg, recv)

    def _maybe_scene(self, frame: protocol.MocapFrame, recv: int) -> None:
        period, nxt = self._scene_period_ns, self._next_scene_ns
        # A fixed grid of mocap time, so jitter in the frame times does not lower the rate; it restarts after a
        # gap of more than one period, or when mocap time went back (a replayed or restarted source).
        if nxt is None or frame.t_ns < nxt - 2 * period:
            nxt = frame.t_ns
        if frame.t_ns < nxt:
            self._next_scene_ns = nxt
            return
        nxt += period
        self._next_scene_ns = nxt if nxt > frame.t_ns else frame.t_ns + period
        groups, rho = self._annotation
        tf = _dumps(foxglove.frame_transforms(frame, frame.t_ns))
        self._write(self._tf_channel, TF_TOPIC, recv, tf, frame.t_ns, 0)  # before the scene that uses it
        data = _dumps(foxglove.scene_update(frame, groups, rho, frame.t_ns, self._radii_m))
        self._write(self._scene_channel, SCENE_TOPIC, recv, data, frame.t_ns, 0)

    def _write_alive(self, key: str, alive: bool, recv: int) -> None:
        assert self._writer is not None
        if not self._alive_channel:
            schema = self._schema(ALIVE_SCHEMA_NAME, json.dumps(ALIVE_SCHEMA, indent=1).encode())
            self._alive_channel = self._writer.register_channel(
                f"{keys.ROOT}/{self.fleet}/{keys.ALIVE}", JSON_ENCODING, schema
            )
        try:
            parsed = keys.parse(key)
            role, node = parsed.role, parsed.node_id
        except keys.KeyExprError:
            role = node = None
        event = {"key": key, "role": role, "id": node, "alive": alive, "t_ns": recv}
        self._write(
            self._alive_channel, f"{keys.ROOT}/{self.fleet}/{keys.ALIVE}", recv, _dumps(event), recv, 0
        )

    def _flush(self) -> None:
        assert self._writer is not None and self._file is not None
        self._writer.flush()  # finishes the chunk in progress and flushes the stream
        os.fsync(self._file.fileno())  # also survive a crash of the machine, not only of this process
        with self._lock:
            self._flushes += 1

    def _finish(self, stop_ns: int) -> None:
        assert self._writer is not None and self._file is not None
        stats = self.stats()
        message = (
            f"recorder stopped: {stats['written']} messages written, {stats['dropped']} dropped "
            f"(queue full), {stats['rejected']} rejected by strict decoding (kept raw)"
        )
        self._handle((_LOG, foxglove.log_level("info"), message, stop_ns, stop_ns))
        stats = self.stats()
        self._writer.add_metadata(
            "recorder_end",
            {
                "stop_time_ns": str(stop_ns),
                "duration_s": f"{(stop_ns - self._start_ns) / 1e9:.3f}",
                "messages": str(stats["written"]),
                "dropped": str(stats["dropped"]),
                "rejected": str(stats["rejected"]),
            },
        )
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def _string_map(name: str, data: Mapping[str, Any]) -> dict[str, str]:
    if not isinstance(data, Mapping):
        raise TypeError(f"metadata {name!r}: expected a mapping of str to str, got {type(data).__name__}")
    return {str(k): v if isinstance(v, str) else json.dumps(v, default=str) for k, v in data.items()}


# --- Metadata for a flight --------------------------------------------------------------------------------


def _software_version() -> str:
    try:
        return importlib_metadata.version("meca-hil")
    except importlib_metadata.PackageNotFoundError:
        return "0+unknown"


def software_metadata() -> dict[str, str]:
    """Versions of this software and its main libraries, and the git commit of the checkout if any."""
    out = {"meca_hil": _software_version(), "python": platform.python_version()}
    for dist in ("mcap", "eclipse-zenoh", "onnxruntime", "numpy"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            continue
    repo = Path(__file__).resolve().parents[1]
    if (repo / ".git").exists():
        try:
            done = subprocess.run(
                ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
            )
            if done.returncode == 0:
                out["git_commit"] = done.stdout.strip()
            dirty = subprocess.run(
                ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=5,
            )
            if dirty.returncode == 0:
                out["git_dirty"] = "true" if dirty.stdout.strip() else "false"
        except (OSError, subprocess.TimeoutExpired):
            pass
    return out


def _config_record(cfg: Any) -> dict[str, str]:
    from onboard.config import to_dict

    record = {"source": str(cfg.source)}
    with contextlib.suppress(OSError):
        record["text"] = Path(cfg.source).read_text()  # the file as written, comments and all
    for key, value in to_dict(cfg).items():
        if key != "source":
            record[key] = value if isinstance(value, str) else json.dumps(value)
    return record


def body_radii(fleet: FleetConfig, mission: MissionConfig | None = None) -> dict[str, float]:
    """Disc radius [m] of every body the configuration names (robots by id, targets, obstacles), for the scene."""
    radii = {r.id: r.radius_m for r in fleet.robots}
    if mission is not None:
        radii.update({t.id: t.radius_m for t in mission.targets})
        radii.update({o.id: o.radius_m for o in mission.obstacles})
    return radii


def config_metadata(fleet: FleetConfig, mission: MissionConfig | None = None) -> dict[str, dict[str, str]]:
    """The metadata records of a flight: `fleet`, `mission` (when given), `model` (path and sha256 of the
    mission's ONNX file, "" when absent) and `software` (versions, git commit). Call it before opening a
    zenoh session: it may run git."""
    import hashlib

    out = {"fleet": _config_record(fleet)}
    if mission is not None:
        out["mission"] = _config_record(mission)
        model = {"path": str(mission.model), "sha256": ""}
        if Path(mission.model).is_file():
            model["sha256"] = hashlib.sha256(Path(mission.model).read_bytes()).hexdigest()
        out["model"] = model
    out["software"] = software_metadata()
    return out
