"""Mission control: the mission's state machine, its signed commands and heartbeat, live success and timeout.

States (onboard.protocol.MISSION_STATES) and transitions; "sends" are signed MissionCommands on
keys.mission(fleet):

    from                          event                                              to          sends
    IDLE, SUCCEEDED, ABORTED,     arm() (meca ground --start)                        ARMED       heartbeats
      TIMED_OUT
    ARMED                         every robot alive and every robot and target       RUNNING     start
                                  tracked (or ready not required)
    ARMED                         not ready within ready_timeout_s                   ABORTED     stop
    ARMED, RUNNING                stop()                                             ABORTED     stop
    RUNNING                       the mission's criterion (paper or strict) holds    SUCCEEDED   stop
                                  on the newest frame, checked once a policy period
    RUNNING                       time_limit_s passed without success                TIMED_OUT   stop
    RUNNING                       a robot lost, when abort_on_lost                   ABORTED     stop
    any                           estop()                                            ABORTED     estop
    any                           authentic start from another sender                RUNNING     heartbeats
                                  (`meca mission start`)
    ARMED, RUNNING                authentic stop from another sender                 ABORTED     -
    any                           authentic estop from another sender                ABORTED     -

While ARMED or RUNNING a heartbeat goes out every heartbeat.period_s (agents hold without one). Stop and
estop are re-sent, each copy freshly signed (a copy of the same bytes would be a replay), every
`resend_period_s` for `resend_s` after the transition, so a command lost on the way is not the end of it.
Success is judged with the simulator's own code (`sim.task.Assigner` and `sim.task.success`, both
criteria) at the policy rate, as the training environment checks it once per step; both flags are
published, the mission's `success` criterion ends the mission. A success and the time limit reached at the
same check count as a success (the environment tests success first too). The mission state goes out as
a `MissionState` through `on_state` every state_period_s and on every transition.
"""

from __future__ import annotations

import datetime
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from onboard.clock import Clock
from onboard.protocol import MISSION_TERMINAL_STATES, MissionCommand, MissionSigner, MissionState, MocapFrame
from onboard.spec import STALE_FRAME_PERIODS  # frames older than this many policy periods show no success
from sim.task import Assigner, success

if TYPE_CHECKING:
    from onboard.config import MissionConfig

ACTIVE = ("ARMED", "RUNNING")
TERMINAL = MISSION_TERMINAL_STATES

# (level: info | warning | error, message, whether it reports a state transition)
EventSink = Callable[[str, str, bool], None]


@dataclass(frozen=True)
class MissionParams:
    """Mission control's own settings (the mission itself is the MissionConfig)."""

    ready_timeout_s: float = 10.0  # ARMED -> ABORTED when not ready for this long
    require_ready: bool = True  # ARMED waits for every robot alive and every body tracked
    resend_s: float = 0.5  # stop and estop are re-sent for this long [s] after the transition
    resend_period_s: float = 0.1  # ... every this often [s]
    abort_on_lost: bool = False  # a robot lost while RUNNING aborts the mission (else: logged only)
    state_period_s: float = 0.1  # MissionState published this often [s], and on every transition


def new_mission_id(fleet: str, t_ns: int) -> str:
    """A mission id from the fleet name and a UTC time [ns]: `<fleet>-20250101T120000.123Z`."""
    t = datetime.datetime.fromtimestamp(t_ns / 1e9, tz=datetime.timezone.utc)
    return f"{fleet}-{t.strftime('%Y%m%dT%H%M%S')}.{t.microsecond // 1000:03d}Z"


@dataclass(frozen=True)
class Judgement:
    """Success on one frame: groups robot id -> target id (empty when not every body is tracked)."""

    tracked: bool
    success_paper: bool
    success_strict: bool
    groups: Mapping[str, str]


class SuccessJudge:
    """sim.task's assignment and success tests on live mocap frames (one episode, batch of 1)."""

    def __init__(self, mission: MissionConfig, robot_ids: Iterable[str]) -> None:
        self.robot_ids = tuple(robot_ids)
        self.target_ids = mission.target_ids
        self.rho_m = mission.rho_m
        self.d_thred_m = mission.d_thred_m
        self._assigner = Assigner(len(self.robot_ids), len(self.target_ids))

    def __call__(self, frame: MocapFrame) -> Judgement:
        by_id = {b.id: b for b in frame.bodies}
        robots = [by_id.get(r) for r in self.robot_ids]
        targets = [by_id.get(t) for t in self.target_ids]
        if any(b is None or not b.valid for b in (*robots, *targets)):
            return Judgement(False, False, False, {})
        rp = np.array([[b.position_m for b in robots]], dtype=np.float64)  # (1, N, 2)
        tp = np.array([[b.position_m for b in targets]], dtype=np.float64)  # (1, K, 2)
        groups = self._assigner(rp, tp)  # (1, N)
        ok = {
            c: bool(success(rp, tp, groups, c, rho=self.rho_m, d_thred=self.d_thred_m)[0])
            for c in ("paper", "strict")
        }
        named = {r: self.target_ids[int(k)] for r, k in zip(self.robot_ids, groups[0], strict=True)}
        return Judgement(True, ok["paper"], ok["strict"], named)


class MissionControl:
    """The state machine of the module docstring. Call `tick` often (the station does at 100 Hz) from one
    thread; `on_frame` may be called from another (it only stores the newest frame)."""

    def __init__(
        self,
        mission: MissionConfig,
        robot_ids: Iterable[str],
        signer: MissionSigner,
        send: Callable[[bytes], None],
        clock: Clock,
        params: MissionParams | None = None,
        on_event: EventSink | None = None,
        on_state: Callable[[MissionState], None] | None = None,
    ) -> None:
        self.mission = mission
        self.robot_ids = tuple(robot_ids)
        self.signer = signer
        self._send = send
        self._clock = clock
        self.params = params or MissionParams()
        self._on_event = on_event
        self._on_state = on_state
        self._judge = SuccessJudge(mission, self.robot_ids)
        self.state = "IDLE"
        self.mission_id = ""
        self.reason = ""
        self.judgement = Judgement(False, False, False, {})
        self._frame: MocapFrame | None = None
        self._judged_seq: int | None = None
        self._armed_ns = 0
        self._started_ns: int | None = None
        self._ended_ns: int | None = None
        self._next_heartbeat_ns = 0
        self._next_judge_ns = 0
        self._next_state_ns = 0
        self._resend: tuple[str, int] | None = None  # (kind, until t_ns)
        self._next_resend_ns = 0
        self._seq = 0
        self._health: dict[str, str] = {}
        self._mocap_rate_hz: float | None = None
        self._lost_logged: set[str] = set()
        self.sent: dict[str, int] = {"start": 0, "stop": 0, "estop": 0, "heartbeat": 0}

    # --- Inputs -------------------------------------------------------------------------------------------

    def on_frame(self, frame: MocapFrame) -> None:
        """The newest mocap frame (from the bridge's thread: only stored here)."""
        self._frame = frame

    def arm(self, mission_id: str | None = None) -> str:
        """Start a new mission: ARMED now, RUNNING once the fleet is ready. Returns the mission id."""
        if self.state in ACTIVE:
            self._event("warning", f"arm ignored: mission {self.mission_id} is {self.state}")
            return self.mission_id
        now = self._clock.now_ns()
        self.mission_id = mission_id or new_mission_id(self.signer.fleet, now)
        self._armed_ns = now
        self._started_ns = self._ended_ns = None
        self._next_heartbeat_ns = now
        self._lost_logged.clear()
        self._transition("ARMED", "armed: waiting for every robot alive and every body tracked")
        return self.mission_id

    def stop(self, reason: str = "operator stop") -> None:
        """End an ARMED or RUNNING mission: ABORTED, signed stop."""
        if self.state not in ACTIVE:
            self._event("warning", f"stop ignored: no mission is armed or running ({self.state})")
            return
        self._end("ABORTED", reason, "stop")

    def estop(self, reason: str = "operator e-stop") -> None:
        """E-stop the fleet whatever the state: ABORTED, signed estop (re-sent for resend_s)."""
        if not self.mission_id:
            self.mission_id = new_mission_id(self.signer.fleet, self._clock.now_ns())
        self._end("ABORTED", reason, "estop")

    def follow(self, cmd: MissionCommand) -> None:
        """An authentic command from another sender (e.g. `meca mission start` in another shell)."""
        if cmd.sender == self.signer.sender or cmd.kind == "heartbeat":
            return
        who = f"{cmd.kind} from {cmd.sender}"
        if cmd.kind == "start":
            self.mission_id = cmd.mission_id
            self._armed_ns = cmd.t_ns
            self._started_ns = cmd.t_ns
            self._ended_ns = None
            self._next_heartbeat_ns = self._clock.now_ns()
            self._next_judge_ns = 0
            self._lost_logged.clear()
            self._transition("RUNNING", f"{who}: mission {cmd.mission_id} running")
        elif cmd.kind == "stop" and self.state in ACTIVE:
            self._ended_ns = cmd.t_ns
            self._transition("ABORTED", who)
        elif cmd.kind == "estop":
            self._ended_ns = cmd.t_ns
            self.mission_id = self.mission_id or cmd.mission_id
            self._transition("ABORTED", who)

    # --- Clock-driven -------------------------------------------------------------------------------------

    def tick(self, health: Mapping[str, str] | None = None, mocap_rate_hz: float | None = None) -> None:
        """Advance: heartbeat, readiness, success, timeout, re-sends, then publish the state."""
        now = self._clock.now_ns()
        if health is not None:
            self._health = dict(health)
        self._mocap_rate_hz = mocap_rate_hz
        if now >= self._next_judge_ns:
            self._next_judge_ns = now + round(self.mission.policy_period_s * 1e9)
            self._judge_newest(now)
            if self.state == "ARMED":
                self._check_ready(now)
            elif self.state == "RUNNING":
                self._check_running(now)
        if self.state in ACTIVE and now >= self._next_heartbeat_ns:
            self._next_heartbeat_ns = now + round(self.mission.heartbeat.period_s * 1e9)
            self._command("heartbeat")
        if self._resend is not None and now >= self._next_resend_ns:
            kind, until = self._resend
            if now > until:
                self._resend = None
            else:
                self._next_resend_ns = now + round(self.params.resend_period_s * 1e9)
                self._command(kind)
        if now >= self._next_state_ns:
            self.publish_state()

    def _judge_newest(self, now: int) -> None:
        frame = self._frame
        fresh_ns = STALE_FRAME_PERIODS * self.mission.policy_period_s * 1e9
        if frame is None or now - frame.t_ns > fresh_ns:
            self.judgement = Judgement(False, False, False, {})
            self._judged_seq = None
            return
        if frame.seq != self._judged_seq:
            self.judgement = self._judge(frame)
            self._judged_seq = frame.seq

    def _check_ready(self, now: int) -> None:
        not_alive = [r for r in self.robot_ids if self._health.get(r) != "alive"]
        ready = not self.params.require_ready or (not not_alive and self.judgement.tracked)
        if ready:
            self._started_ns = now
            self._command(
                "start", {"time_limit_s": self.mission.time_limit_s, "success": self.mission.success}
            )
            self._transition("RUNNING", f"mission {self.mission_id} started")
        elif now - self._armed_ns > self.params.ready_timeout_s * 1e9:
            why = (
                f"robots not alive: {', '.join(not_alive)}"
                if not_alive
                else "mocap does not track every body"
            )
            self._end("ABORTED", f"not ready after {self.params.ready_timeout_s:g} s ({why})", "stop")

    def _check_running(self, now: int) -> None:
        for r in self.robot_ids:
            if self._health.get(r) == "lost" and r not in self._lost_logged:
                self._lost_logged.add(r)
                self._event("warning", f"robot {r} lost during mission {self.mission_id}")
                if self.params.abort_on_lost:
                    self._end("ABORTED", f"robot {r} lost", "stop")
                    return
        j = self.judgement
        ok = j.success_paper if self.mission.success == "paper" else j.success_strict
        elapsed_s = self.elapsed_s(now) or 0.0
        if ok:
            self._end("SUCCEEDED", f"{self.mission.success} success after {elapsed_s:.2f} s", "stop")
        elif elapsed_s >= self.mission.time_limit_s:
            self._end("TIMED_OUT", f"time limit {self.mission.time_limit_s:g} s", "stop")

    # --- Outputs ------------------------------------------------------------------------------------------

    @property
    def settled(self) -> bool:
        """No stop or estop re-sends are pending."""
        return self._resend is None

    def elapsed_s(self, now_ns: int | None = None) -> float | None:
        """Seconds since the mission started running (frozen at its end); None before it started."""
        if self._started_ns is None:
            return None
        end = self._ended_ns if self._ended_ns is not None else now_ns or self._clock.now_ns()
        return max(0.0, (end - self._started_ns) * 1e-9)

    def snapshot(self) -> MissionState:
        """The mission state now (seq: the number of states published so far)."""
        now = self._clock.now_ns()
        j = self.judgement
        return MissionState(
            seq=self._seq,
            t_ns=now,
            mission_id=self.mission_id,
            state=self.state,
            criterion=self.mission.success,
            time_limit_s=self.mission.time_limit_s,
            elapsed_s=self.elapsed_s(now),
            success_paper=j.success_paper,
            success_strict=j.success_strict,
            groups=dict(j.groups),
            robots={r: h for r, h in self._health.items() if r in self.robot_ids},
            mocap_rate_hz=self._mocap_rate_hz,
            reason=self.reason[:256],
        )

    def publish_state(self) -> None:
        """Hand a MissionState to on_state now (tick does every state_period_s)."""
        self._next_state_ns = self._clock.now_ns() + round(self.params.state_period_s * 1e9)
        self._seq += 1
        if self._on_state is not None:
            self._on_state(self.snapshot())

    def _command(self, kind: str, params: Mapping[str, int | float | str] | None = None) -> None:
        self.signer.publish(self._send, kind, self.mission_id, params)
        self.sent[kind] += 1

    def _end(self, state: str, reason: str, kind: str) -> None:
        now = self._clock.now_ns()
        if self._started_ns is not None and self._ended_ns is None:
            self._ended_ns = now
        self._command(kind)
        self._resend = (kind, now + round(self.params.resend_s * 1e9))
        self._next_resend_ns = now + round(self.params.resend_period_s * 1e9)
        self._transition(state, reason)

    def _transition(self, state: str, reason: str) -> None:
        old, self.state, self.reason = self.state, state, reason
        level = "error" if state == "ABORTED" else "warning" if state == "TIMED_OUT" else "info"
        self._event(level, f"mission {self.mission_id}: {old} -> {state}: {reason}", transition=True)
        self.publish_state()

    def _event(self, level: str, message: str, transition: bool = False) -> None:
        if self._on_event is not None:
            self._on_event(level, message, transition)
