"""`meca log replay FLIGHT.mcap --foxglove [PORT]`: a recorded flight served over the live view's foxglove-sdk
WebSocket server (ground.foxglove_live.LiveView), with its channels, schemas and builders, at the recorded
pace scaled by a rate.

The log's messages are read in recorder receive-time order (as `ground.replay` reads them for zenoh) and
each is handed to the view at start + (log_time - first log_time) / rate on the process's clock:

    meca/<fleet>/mocap          the frame becomes the view's newest (/scene and /tf are built from it) and
                                its payload the relayed mocap topic's
    meca/<fleet>/robot/<id>/status   a roster (ground.roster.Roster) fed as the station's is: health, state
                                and latencies of /fleet and /robot/<id>; the payload is relayed
    meca/<fleet>/ground/mission_state  mission state, groups (the scene's colours) and mocap rate; relayed
    meca/<fleet>/alive          robot liveliness tokens, into the roster
    /log                        the recorded events, on the view's /log

So the view serves what `meca ground --foxglove` served during the flight; the scene is rebuilt from the
mocap frames with the flight's radii and rho (its metadata, ground.flightlog.setup), so a recording made before
/tf existed gets its frame transforms too. With `restamp` (the default) every time stamp is moved to the
replay time, as `meca log replay` does on zenoh, so the view reads as live; `restamp=False` keeps the recorded
ones. By default the replay starts when the first client subscribes (a viewer that connects a few seconds
late sees the whole flight); `wait_for_client=False` starts at once.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
from mcap.records import Channel

from ground.flightlog.reader import Message, ReadState, read_records
from ground.recorder import LOG_TOPIC
from ground.replay import ReplayError, ReplayOptions, _shift
from onboard import keys, protocol
from onboard.clock import Clock, clock_from_env

LINGER_S = 0.25  # after the last message: a few publishing periods, so the view sends the last frame
_KINDS = (keys.MOCAP, keys.STATUS, keys.MISSION_STATE)
_LOG = "log"


@dataclass
class FoxgloveReplayStats:
    """What a replay handed to the view: messages per kind, wall time [s] from the first message, how late the
    latest message was [ms], the wait for a client [s], the URL served."""

    sent: dict[str, int] = field(default_factory=dict)
    skipped: int = 0  # messages that failed decoding (not handed over)
    duration_s: float = 0.0
    max_late_ms: float = 0.0
    waited_s: float = 0.0
    url: str = ""
    fleet: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(self.sent.values())


def iter_view_messages(path: Path, warnings: list[str]) -> Iterator[tuple[int, str, str, bytes]]:
    """(log_time [ns], kind, topic, payload) of the json messages a view takes (mocap, status, mission_state,
    alive, and /log as kind "log"), in file order; an incomplete file is read up to its last complete record
    and a warning says what is missing."""
    state = ReadState(size=0)
    channels: dict[int, str | None] = {}
    topics: dict[int, str] = {}
    for record in read_records(path, state):
        if type(record) is Message:
            kind = channels.get(record.channel_id)
            if kind is not None:
                yield record.log_time, kind, topics[record.channel_id], record.data
        elif isinstance(record, Channel) and record.id not in channels:
            kind = None
            if record.message_encoding == "json":
                parts = record.topic.split("/")
                if record.topic == LOG_TOPIC:
                    kind = _LOG
                elif len(parts) == 3 and parts[0] == keys.ROOT and parts[2] == keys.ALIVE:
                    kind = keys.ALIVE  # the recorder's liveliness events (meca.AliveEvent)
                else:
                    with contextlib.suppress(keys.KeyExprError):
                        kind = keys.parse(record.topic).topic
            channels[record.id] = kind if kind in (*_KINDS, keys.ALIVE, _LOG) else None
            topics[record.id] = record.topic
    damage = state.damage()
    if damage is not None:
        warnings.append(f"{path} is incomplete: {damage}; replayed what lies in its complete records")


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set `stop` while inside (main thread only; elsewhere nothing is installed)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _log_time_ns(obj: dict) -> int | None:
    ts = obj.get("timestamp")
    if isinstance(ts, dict) and type(ts.get("sec")) is int and type(ts.get("nsec")) is int:
        return ts["sec"] * 1_000_000_000 + ts["nsec"]
    return None


def serve_replay(
    path: str | Path,
    options: ReplayOptions | None = None,
    port: int = 8765,
    host: str = "127.0.0.1",
    clock: Clock | None = None,
    stop: threading.Event | None = None,
    wait_for_client: bool = True,
    on_listening: Callable[[str], None] | None = None,
) -> FoxgloveReplayStats:
    """Serve the flight at `path` over a LiveView on host:port (port 0: any free one) until its last message
    or `stop`. options: rate, start_s / end_s and restamp of `meca log replay` (its topics, fleet and force
    are zenoh's and do not apply). on_listening(url) is called once the server listens. Raises ReplayError
    (or FlightLogError) for a file that cannot be read, ConfigError for a port that is taken."""
    from ground.flightlog.flight import read_flight
    from ground.flightlog.setup import flight_setup
    from ground.foxglove_live import LiveView, start_view
    from ground.roster import Roster

    options = options or ReplayOptions()
    clock = clock or clock_from_env()
    stop = stop or threading.Event()
    path = Path(path)
    stats = FoxgloveReplayStats()
    flight = read_flight(path)  # the setup (robots, radii, rho) from the metadata; raises for a non-MCAP file
    setup = flight_setup(flight, [])
    fleet = flight.fleet
    if not fleet:
        raise ReplayError(f"{path}: no fleet id in its metadata (not a flight log of `meca ground`?)")
    stats.fleet = fleet
    robot_ids = tuple(setup.robot_ids)
    live = LiveView(
        fleet,
        robot_ids,
        clock,
        host=host,
        port=port,
        radii_m=setup.radii_m,
        relay_fleet_topics=True,
        name=f"meca log replay {path.name}",
    )
    start_view(live)
    try:
        stats.url = f"ws://{host}:{live.port}"
        if on_listening is not None:
            on_listening(stats.url)
        t_wait = clock.now_ns()
        while wait_for_client and not stop.is_set() and not live.subscribed():
            clock.wait(stop, 0.02)
        stats.waited_s = (clock.now_ns() - t_wait) * 1e-9
        if not stop.is_set():
            _feed(live, path, options, clock, stop, stats, Roster(robot_ids, clock), setup.rho_m)
            clock.wait(stop, LINGER_S)
    finally:
        live.close()
    return stats


def _feed(live, path, options, clock, stop, stats, roster, rho_m) -> None:
    """Hand the log's messages to `live` at their replay times (module docstring)."""
    t_first = None
    log0 = start_now = 0
    shift = None
    mission: protocol.MissionState | None = None
    for log_ns, kind, topic, payload in iter_view_messages(path, stats.warnings):
        if t_first is None:
            t_first = log_ns
        offset_s = (log_ns - t_first) * 1e-9
        if offset_s < options.start_s:
            continue
        if options.end_s is not None and offset_s > options.end_s:
            break
        if shift is None:
            log0, start_now = log_ns, clock.now_ns()
            shift = _shift(start_now, log0, options.rate)
        due = start_now + round((log_ns - log0) / options.rate)
        wait_s = (due - clock.now_ns()) * 1e-9
        if (wait_s > 0 and clock.wait(stop, wait_s)) or stop.is_set():
            break
        now = clock.now_ns()
        try:
            if kind == _LOG:
                obj = json.loads(payload)
                t_ns = _log_time_ns(obj)
                t_ns = now if t_ns is None else (shift(t_ns) if options.restamp else t_ns)
                live.log_event(obj["level"], str(obj["message"]), t_ns)
            elif kind == keys.ALIVE:
                event = json.loads(payload)
                if event.get("role") == "robot" and isinstance(event.get("id"), str):
                    roster.token(event["id"], bool(event["alive"]), now)
            else:
                msg = protocol.decode(protocol.MESSAGE_TYPES[protocol.TOPIC_SCHEMAS[kind]], payload)
                moved = msgspec.structs.replace(msg, t_ns=shift(msg.t_ns))
                if options.restamp:
                    msg, payload = moved, protocol.encode(moved)
                if kind == keys.MOCAP:
                    live.offer_frame(msg)
                elif kind == keys.STATUS:
                    roster.status(moved, now)  # receive minus send time: the recorded latency
                else:
                    mission = msg
                live.offer_raw(topic, payload, now)
        except (protocol.WireError, ValueError, KeyError, TypeError):
            stats.skipped += 1
            continue
        live.update(
            roster.snapshot(now),
            mission.groups if mission is not None else None,
            rho_m,
            mission.state if mission is not None else None,
            mission.mocap_rate_hz if mission is not None else None,
        )
        stats.sent[kind] = stats.sent.get(kind, 0) + 1
        stats.max_late_ms = max(stats.max_late_ms, (clock.now_ns() - due) * 1e-6)
    stats.duration_s = 0.0 if shift is None else (clock.now_ns() - start_now) * 1e-9
