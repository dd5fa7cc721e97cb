"""`meca log replay`: republish a flight log's mocap, status and mission-state messages onto zenoh with their
recorded relative timing (scaled by a rate), so the ground's live view or another tool can consume a past flight.

Messages go out in recorder receive-time order, each at start + (log_time - first log_time) / rate on the
process's clock (`onboard.clock`), on the key they were recorded on (or under another fleet id). With
`restamp` (the default) every message's `t_ns` is moved to its replay time the same way, so consumers that
judge freshness (the live view, mission control) take it as live; `restamp=False` sends the recorded bytes.

Topics (`keys.parse(key).topic`): mocap, status and mission_state by default; cmd, mocap_raw and truth on
request. Signed mission commands (`mission`) are never replayed: every agent refuses them as replays, and an
old log must not be a way to send a start or an e-stop. Replaying onto a fleet whose robots or plant are alive
would drive them with old data: `replay` refuses unless `force` (or publish under another fleet id).
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
from mcap.records import Channel

from ground.flightlog.reader import Message, ReadState, read_records
from onboard import keys, protocol
from onboard.clock import Clock, clock_from_env
from onboard.errors import MecaError

if TYPE_CHECKING:
    import zenoh

DEFAULT_TOPICS = (keys.MOCAP, keys.STATUS, keys.MISSION_STATE)
OPTIONAL_TOPICS = (keys.CMD, keys.MOCAP_RAW, keys.PLANT_TRUTH)
REPLAYABLE = DEFAULT_TOPICS + OPTIONAL_TOPICS
_DECODERS = {
    keys.MOCAP: protocol.decode_mocap_frame,
    keys.STATUS: protocol.decode_robot_status,
    keys.MISSION_STATE: protocol.decode_mission_state,
    keys.CMD: protocol.decode_robot_command,
    keys.MOCAP_RAW: protocol.decode_raw_mocap_frame,
}


class ReplayError(MecaError):
    """A replay was refused (live robots on the fleet, unknown topic) or its file cannot be read."""


@dataclass(frozen=True)
class ReplayOptions:
    """rate: playback speed (2.0: twice as fast); topics: which topics (REPLAYABLE); fleet: publish under this
    fleet id (None: the recorded one); restamp: move t_ns to the replay time; force: replay even onto a fleet
    whose robots or plant are alive; start_s / end_s: only the part of the log between these offsets [s] from
    its first replayed message."""

    rate: float = 1.0
    topics: tuple[str, ...] = DEFAULT_TOPICS
    fleet: str | None = None
    restamp: bool = True
    force: bool = False
    start_s: float = 0.0
    end_s: float | None = None

    def __post_init__(self) -> None:
        if not 0.01 <= self.rate <= 1000.0:
            raise ReplayError(f"rate must be in [0.01, 1000], got {self.rate:g}")
        unknown = set(self.topics) - set(REPLAYABLE)
        if unknown:
            raise ReplayError(
                f"cannot replay topic(s) {', '.join(sorted(unknown))}: choose from {', '.join(REPLAYABLE)}"
                + (" (signed mission commands are never replayed)" if keys.MISSION in unknown else "")
            )
        if self.fleet is not None:
            keys.check_id(self.fleet, "fleet id")


@dataclass
class ReplayStats:
    """What a replay sent: messages per topic kind, wall time [s], and how late the latest message was [ms]."""

    sent: dict[str, int] = field(default_factory=dict)
    skipped: int = 0  # messages on the chosen topics that failed decoding (not sent)
    duration_s: float = 0.0
    max_late_ms: float = 0.0
    fleet: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(self.sent.values())


def iter_log(
    path: Path, topics: tuple[str, ...], warnings: list[str]
) -> Iterator[tuple[int, str, str, bytes]]:
    """(log_time [ns], topic kind, key, payload) of the json messages on the chosen topics, in file order (the
    recorder writes in receive order). An incomplete file is read up to its last complete record, and what is
    missing is added to warnings once the walk is over."""
    state = ReadState(size=0)
    channels: dict[int, tuple[str, str] | None] = {}
    for record in read_records(path, state):
        if type(record) is Message:
            hit = channels.get(record.channel_id)
            if hit is not None:
                yield record.log_time, hit[0], hit[1], record.data
        elif isinstance(record, Channel) and record.id not in channels:
            kind = None
            if record.message_encoding == "json":
                with contextlib.suppress(keys.KeyExprError):
                    kind = keys.parse(record.topic).topic
            channels[record.id] = (kind, record.topic) if kind in topics else None
    damage = state.damage()
    if damage is not None:
        warnings.append(f"{path} is incomplete: {damage}; replayed what lies in its complete records")


def _restamp(kind: str, payload: bytes, t_ns: Callable[[int], int]) -> bytes:
    """The payload with its t_ns mapped by t_ns(); raises protocol.WireError or ValueError when undecodable."""
    decode = _DECODERS.get(kind)
    if decode is not None:
        msg = decode(payload)
        return protocol.encode(msgspec.structs.replace(msg, t_ns=t_ns(msg.t_ns)))
    obj = json.loads(payload)  # plant truth: plain JSON with a t_ns
    if isinstance(obj, dict) and type(obj.get("t_ns")) is int:
        obj["t_ns"] = t_ns(obj["t_ns"])
    return json.dumps(obj, separators=(",", ":")).encode()


def _shift(start_now: int, log0: int, rate: float) -> Callable[[int], int]:
    """Recorded time [ns] -> replay time [ns]: the log's first receive time lands on start_now, scaled."""
    return lambda t: max(0, start_now + round((t - log0) / rate))


def _rename(key: str, fleet: str | None) -> str:
    if fleet is None:
        return key
    parts = key.split("/")
    parts[1] = fleet
    return "/".join(parts)


def live_nodes(session: zenoh.Session, fleet: str, timeout_s: float = 1.0) -> list[str]:
    """Liveliness tokens of robots and plants of the fleet that answer now (what a replay must not drive)."""
    found = []
    for reply in session.liveliness().get(keys.alive_all(fleet), timeout=timeout_s):
        with contextlib.suppress(AttributeError, keys.KeyExprError):
            parsed = keys.parse(str(reply.ok.key_expr))
            if parsed.role in ("robot", "plant"):
                found.append(f"{parsed.role}/{parsed.node_id}")
    return sorted(found)


def replay(
    session: zenoh.Session,
    path: str | os.PathLike[str],
    options: ReplayOptions | None = None,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
) -> ReplayStats:
    """Publish the log's messages on `session` (module docstring); returns when done or when `stop` is set."""
    options = options or ReplayOptions()
    clock = clock or clock_from_env()
    stop = stop or threading.Event()
    path = Path(path)
    stats = ReplayStats()
    rate = options.rate
    import zenoh

    publishers: dict[str, zenoh.Publisher] = {}
    t_first = None
    log0 = 0
    start_now = 0
    checked = False
    try:
        for log_ns, kind, key, payload in iter_log(path, options.topics, stats.warnings):
            if t_first is None:
                t_first = log_ns
            offset_s = (log_ns - t_first) * 1e-9
            if offset_s < options.start_s:
                continue
            if options.end_s is not None and offset_s > options.end_s:
                break
            if not checked:
                fleet = keys.parse(key).fleet
                stats.fleet = options.fleet or fleet
                alive = live_nodes(session, stats.fleet)
                if alive and not options.force:
                    raise ReplayError(
                        f"fleet {stats.fleet} has live nodes ({', '.join(alive)}): replaying onto it would drive "
                        "them with old data; publish under another fleet id (--as-fleet) or give --force"
                    )
                checked = True
                log0 = log_ns
                start_now = clock.now_ns()
            due = start_now + round((log_ns - log0) / options.rate)
            wait_s = (due - clock.now_ns()) * 1e-9
            if wait_s > 0 and clock.wait(stop, wait_s):
                break
            if stop.is_set():
                break
            if options.restamp:
                try:
                    payload = _restamp(kind, payload, _shift(start_now, log0, rate))
                except (protocol.WireError, ValueError):
                    stats.skipped += 1
                    continue
            out_key = _rename(key, options.fleet)
            pub = publishers.get(out_key)
            if pub is None:
                pub = publishers[out_key] = session.declare_publisher(out_key)
            pub.put(payload)
            stats.sent[kind] = stats.sent.get(kind, 0) + 1
            stats.max_late_ms = max(stats.max_late_ms, (clock.now_ns() - due) * 1e-6)
    finally:
        for pub in publishers.values():
            with contextlib.suppress(zenoh.ZError):  # the session may be closed already
                pub.undeclare()
    stats.duration_s = 0.0 if not checked else (clock.now_ns() - start_now) * 1e-9
    return stats
