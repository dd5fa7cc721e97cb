"""Fleet roster: which robots' agents are alive, stale or lost, from liveliness tokens and status messages.

Health of one robot (`Roster.snapshot`):

    lost    its liveliness token was withdrawn (zenoh withdraws it within milliseconds when the agent's
            process dies and its link closes; after a host or network failure it is the session lease, 10 s
            by default), or nothing was heard from it for `lost_after_s` = max(1 s, 6 status periods),
            or it was never heard at all
    stale   its token is there but no status came for more than 3 status periods (1.5 when none came yet)
    alive   otherwise

The status period of each robot is measured (an average of the intervals between its status messages;
0.5 s, the slowest rate an agent may use, until two have arrived; intervals under MIN_STATUS_INTERVAL_S,
the extra statuses an agent sends on a state change, are left out), so `stale` means "missed about three
status messages" whatever rate an agent publishes at. latency_ms is the status message's one-way delay, its
receive time minus its send time t_ns: meaningful across hosts only when their clocks are synchronized.

`FleetWatch` declares the zenoh subscribers; their callbacks only queue what arrives (zenoh's threads never
block), and `FleetWatch.pump()`, called from the owner's thread, applies it to the roster.
"""

from __future__ import annotations

import queue
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from onboard import keys, protocol
from onboard.clock import Clock
from onboard.protocol import MissionState, RobotStatus, WireError
from onboard.robot_auth import RobotVerifier

if TYPE_CHECKING:
    import zenoh

ROBOT_ROLE = "robot"  # agents declare keys.alive(fleet, ROBOT_ROLE, robot_id)
DEFAULT_STATUS_PERIOD_S = 0.5  # agents publish status at 2 Hz or more
STALE_STATUS_PERIODS = 3  # no status for this many status periods: stale (it counts statuses, not frame ages)
# A token and no status at all for this many (default) status periods: stale. An agent sends its first status
# as it declares its token, so a process that holds its session but does not run (SIGSTOP, a hang) shows
# within `meca mission status`'s one-second listen.
FIRST_STATUS_PERIODS = 1.5
# Agents also publish a status at once on every state change (on top of their periodic one), so a mission
# start gives bursts milliseconds apart: intervals shorter than this are not a status period and are not
# averaged in (a period measured from them made every robot "stale" a few ms after a burst).
MIN_STATUS_INTERVAL_S = 0.05
LOST_PERIODS = 6
LOST_AFTER_S = 1.0
LATENCY_SMOOTHING = 0.2  # weight of the newest sample in the latency and period averages


@dataclass(frozen=True)
class RobotHealth:
    """One robot in a roster snapshot. Ages [s], latency [ms]; None where nothing was measured yet."""

    robot_id: str
    health: str  # alive | stale | lost
    reason: str  # why it is not alive ("" when it is)
    token: bool  # its liveliness token is present
    state: str | None  # the state it last reported (onboard.protocol.ROBOT_STATES)
    status_age_s: float | None
    status_period_s: float
    latency_ms: float | None
    mocap_age_ms: float | None = None
    inference_p99_us: float | None = None
    statuses: int = 0
    malformed: int = 0  # as counted by the agent
    auth_rejected: int = 0


@dataclass
class _Robot:
    token: bool = False
    token_seen: bool = False
    token_gone_ns: int | None = None
    first_heard_ns: int | None = None
    last_status_ns: int | None = None
    period_s: float | None = None
    latency_ms: float | None = None
    status: RobotStatus | None = None
    statuses: int = 0


@dataclass
class RosterCounters:
    malformed: int = 0  # status payloads that failed to decode
    unauthenticated: int = 0  # statuses that failed their MAC check (forged, unsigned, replayed): ignored
    unknown: set[str] = field(default_factory=set)  # robot ids heard that are not in the fleet


class Roster:
    """Health of each robot of a fleet; fed with token and status events; not thread-safe (one owner)."""

    def __init__(self, robot_ids: Iterable[str], clock: Clock, lost_after_s: float = LOST_AFTER_S) -> None:
        self.robot_ids = tuple(robot_ids)
        self._robots = {rid: _Robot() for rid in self.robot_ids}
        self._clock = clock
        self.lost_after_s = float(lost_after_s)
        self.counters = RosterCounters()

    def token(self, robot_id: str, present: bool, t_ns: int | None = None) -> None:
        """A liveliness token of robot_id appeared (present) or was withdrawn, at t_ns [ns, clock time]."""
        r = self._robots.get(robot_id)
        if r is None:
            self.counters.unknown.add(robot_id)
            return
        now = self._clock.now_ns() if t_ns is None else t_ns
        r.token = present
        if present:
            r.token_seen = True
            r.token_gone_ns = None
            if r.first_heard_ns is None:
                r.first_heard_ns = now
        else:
            r.token_gone_ns = now

    def status(self, msg: RobotStatus, recv_ns: int | None = None) -> None:
        """A status message, received at recv_ns [ns, clock time]."""
        r = self._robots.get(msg.robot_id)
        if r is None:
            self.counters.unknown.add(msg.robot_id)
            return
        now = self._clock.now_ns() if recv_ns is None else recv_ns
        if r.last_status_ns is not None and now > r.last_status_ns:
            interval = (now - r.last_status_ns) * 1e-9
            if interval >= MIN_STATUS_INTERVAL_S:
                r.period_s = interval if r.period_s is None else _smooth(r.period_s, interval)
        latency = (now - msg.t_ns) * 1e-6
        r.latency_ms = latency if r.latency_ms is None else _smooth(r.latency_ms, latency)
        r.last_status_ns = now
        if r.first_heard_ns is None:
            r.first_heard_ns = now
        r.status = msg
        r.statuses += 1

    def health_of(self, robot_id: str, now_ns: int | None = None) -> RobotHealth:
        r = self._robots[robot_id]
        now = self._clock.now_ns() if now_ns is None else now_ns
        period = r.period_s if r.period_s is not None else DEFAULT_STATUS_PERIOD_S
        lost_after = max(self.lost_after_s, LOST_PERIODS * period)
        last = r.last_status_ns if r.last_status_ns is not None else r.first_heard_ns
        age = None if last is None else max(0.0, (now - last) * 1e-9)
        status_age = None if r.last_status_ns is None else max(0.0, (now - r.last_status_ns) * 1e-9)
        if r.token_seen and not r.token:
            health, reason = "lost", "liveliness token gone"
        elif age is None:
            health, reason = "lost", "never heard"
        elif age > lost_after:
            health, reason = "lost", f"nothing heard for {age:.1f} s"
        elif r.last_status_ns is None and age > FIRST_STATUS_PERIODS * period:
            # a token but no status: the process holds its zenoh session but does not run (stopped, hung)
            health, reason = "stale", f"liveliness token but no status in {age:.1f} s"
        elif age > STALE_STATUS_PERIODS * period:
            health, reason = "stale", f"no status for {age:.1f} s"
        else:
            health, reason = "alive", ""
        s = r.status
        return RobotHealth(
            robot_id=robot_id,
            health=health,
            reason=reason,
            token=r.token,
            state=None if s is None else s.state,
            status_age_s=status_age,
            status_period_s=period,
            latency_ms=r.latency_ms,
            mocap_age_ms=None if s is None else s.mocap_age_ms,
            inference_p99_us=None if s is None else s.latency_p99_us,
            statuses=r.statuses,
            malformed=0 if s is None else s.malformed,
            auth_rejected=0 if s is None else s.auth_rejected,
        )

    def snapshot(self, now_ns: int | None = None) -> dict[str, RobotHealth]:
        """Every robot's health, in fleet order."""
        now = self._clock.now_ns() if now_ns is None else now_ns
        return {rid: self.health_of(rid, now) for rid in self.robot_ids}

    def health(self, now_ns: int | None = None) -> dict[str, str]:
        """robot id -> alive | stale | lost."""
        return {rid: h.health for rid, h in self.snapshot(now_ns).items()}

    def token_gone_ns(self, robot_id: str) -> int | None:
        """When robot_id's token was withdrawn [ns, clock time]; None while it is present or never seen."""
        return self._robots[robot_id].token_gone_ns


def _smooth(avg: float, sample: float) -> float:
    return (1.0 - LATENCY_SMOOTHING) * avg + LATENCY_SMOOTHING * sample


class FleetWatch:
    """The zenoh side of a roster: robot liveliness tokens (with history, so tokens declared before this
    watch are reported too), robot status and, optionally, the ground's mission state.

    Callbacks queue (tag, key, payload or None, receive time); `pump` applies the queue to the roster and
    keeps the newest MissionState in `mission_state`. Close it (or the session) before exit.
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        roster: Roster,
        clock: Clock,
        mission_state: bool = False,
        verifier: RobotVerifier | None = None,
    ) -> None:
        import zenoh

        self.fleet = fleet
        # With a verifier, only statuses with a valid MAC under their robot's key count (onboard.robot_auth):
        # a forged ESTOP status can't confirm an e-stop, a forged RUNNING can't hide a lost robot.
        self.verifier = verifier
        self.last_rejection = ""
        self.roster = roster
        self._clock = clock
        self._queue: queue.SimpleQueue[tuple[str, str, bytes | None, int]] = queue.SimpleQueue()
        self._zenoh = zenoh
        self.mission_state: MissionState | None = None
        self.mission_state_malformed = 0
        self._subs: list[Any] = [
            session.liveliness().declare_subscriber(
                keys.alive_role(fleet, ROBOT_ROLE), self._on_alive, history=True
            ),
            session.declare_subscriber(keys.all_status(fleet), self._on_status),
        ]
        if mission_state:
            self._subs.append(session.declare_subscriber(keys.mission_state(fleet), self._on_mission_state))

    # Callbacks: zenoh threads, hand over only.
    def _on_alive(self, sample: zenoh.Sample) -> None:
        present = sample.kind == self._zenoh.SampleKind.PUT
        self._queue.put(("alive", str(sample.key_expr), b"1" if present else None, self._clock.now_ns()))

    def _on_status(self, sample: zenoh.Sample) -> None:
        self._queue.put(("status", str(sample.key_expr), sample.payload.to_bytes(), self._clock.now_ns()))

    def _on_mission_state(self, sample: zenoh.Sample) -> None:
        self._queue.put(("state", str(sample.key_expr), sample.payload.to_bytes(), self._clock.now_ns()))

    def pump(self) -> int:
        """Apply every queued event to the roster (from the owner's thread); returns how many."""
        n = 0
        while True:
            try:
                tag, key, payload, t_ns = self._queue.get_nowait()
            except queue.Empty:
                return n
            n += 1
            if tag == "alive":
                try:
                    parsed = keys.parse(key)
                except keys.KeyExprError:
                    continue
                if parsed.node_id is not None:
                    self.roster.token(parsed.node_id, payload is not None, t_ns)
            elif tag == "status":
                try:
                    msg = protocol.decode_robot_status(payload or b"")
                    if keys.parse(key).robot_id != msg.robot_id:  # one robot speaking for another
                        raise WireError("malformed", f"status of {msg.robot_id} on {key}")
                except (WireError, keys.KeyExprError):
                    self.roster.counters.malformed += 1
                    continue
                if self.verifier is not None and msg.robot_id in self.verifier.keys:
                    try:
                        self.verifier.check(msg, msg.robot_id)
                    except WireError as exc:
                        self.roster.counters.unauthenticated += 1
                        self.last_rejection = str(exc)
                        continue
                self.roster.status(msg, t_ns)
            else:
                try:
                    self.mission_state = protocol.decode_mission_state(payload or b"")
                except WireError:
                    self.mission_state_malformed += 1

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
