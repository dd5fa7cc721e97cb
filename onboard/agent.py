"""The onboard agent: one process per robot turning the zenoh mocap stream into velocity commands.

Data path of each policy tick (10 Hz, the training step dt = 0.1 s, on the run's clock):

    newest MocapFrame -> this robot's WorldView (`FrameReader`) -> `onboard.controller.Controller.step`:
      observation (`onboard.observation.build_observation`, the trainer's own function)
      -> ONNX actor (`onboard.model.PolicyModel`, one intra-op thread, session made once) -> discrete action
      -> velocity setpoint by the training dynamics (`onboard.spec.velocity_setpoint`)
      -> safety layer (`onboard.safety`)
    -> in the robot's command_frame (`onboard.heading`: a body-frame robot's setpoint rotated by its heading)
    -> RobotCommand on meca/<fleet>/robot/<id>/cmd

Commands go out at the policy rate, 10 Hz, in every state: the policy's setpoint in RUNNING (mode run), zero
velocity otherwise (mode hold in IDLE, ARMED and HOLD, stop in STOPPED, estop in ESTOP; `onboard.state`). An
authentic stop or e-stop is acted on as soon as it arrives (a zero-velocity command goes out at once), not at
the next tick. With `tick_on_frame` (a bench and lockstep-sim option) a tick runs as soon as a new frame
arrives instead, so commands follow the mocap rate; the 10 Hz clock tick still runs when frames stop coming.

Inputs, handled on zenoh's threads without blocking (the callbacks hand over, the mission callback after
verifying; they never call zenoh):
- meca/<fleet>/mocap: each payload is kept undecoded, with its receive time, in a slot of size one
  (`onboard.slots.MocapSlot`); a payload replaced before a tick took it counts as dropped, so a flood costs a
  copy per frame. The tick decodes the payload it takes: a malformed one is counted and dropped (the frame
  in use stays), a frame is checked for plausibility (`onboard.mocap_check`) and becomes the frame in use.
  Those checks see the frames the ticks take, not every frame on the wire. The ego robot is the body whose id
  is the robot's fleet id (or its mocap body name); other robots, targets and obstacles are the bodies of
  each kind; bodies marked invalid are masked; obstacles of the mission file that the frame lacks are added.
  The pads are the model's (`PolicyModel.pads`), raised to the frame's counts where it has more entities.
  Velocities come from the frame (the ground bridge estimates them); a body without one gets a finite
  difference of its positions over the last two frames the agent used (0 when there is none yet).
- meca/<fleet>/mission: SignedMission payloads, verified with the fleet key (`MissionVerifier`); forged,
  replayed, stale and other-fleet commands are counted (auth_rejected) and ignored. Every authentic command,
  heartbeats included, refreshes the heartbeat watchdog.

Watchdogs (checked every tick; a failed check moves RUNNING to HOLD in that tick, and HOLD back to RUNNING
when all pass again, unless the mission was stopped meanwhile or the link lost: no mocap and no mission
command for heartbeat.timeout_s latches HOLD until a new start, `onboard.link_watch`). The two time limits
are also deadlines: the loop wakes when the newest frame or heartbeat is about to expire and, in RUNNING,
holds at once (a zero command and a status go out) rather than at the next tick; and a payload that arrives
longer than the limit after the one before holds too (the callback notes the gap), so a gap in the mocap just
longer than the limit is never missed, whether it falls between two ticks or the loop wakes late:
- mocap age > `spec.STALE_FRAME_PERIODS` (3) policy periods; the age is max(now - frame t_ns, now - receive
  time), so a skewed clock on either side reads as stale rather than fresh;
- implausible mocap (`onboard.mocap_check`): a second source, a seq going backwards, a frame dated more than
  safety.mocap_future_tolerance_s ahead of this clock, a body faster than 3 times the fastest body's top
  speed; resumed after 1 s of plausible frames;
- the robot's own body missing from the newest frame or marked invalid;
- no authentic mission command for the mission's heartbeat.timeout_s.

Status (RobotStatus on meca/<fleet>/robot/<id>/status, 5 Hz, and at once on every state change): state,
mocap age, inference latency p50/p99 over the last `latency_window` ticks (the onnxruntime call only, measured
on a monotonic wall clock: it is a compute time, not mission time), dropped / malformed / auth_rejected
counts since start, the model's sha256.
Presence: liveliness token meca/<fleet>/alive/robot/<id>. SIGINT/SIGTERM: one last zero-velocity command
(mode stop, or estop when e-stopped), then the session is closed; exit code 0.
"""

from __future__ import annotations

import collections
import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from onboard import keys, protocol, robot_auth, spec, state
from onboard.clock import Clock, clock_from_env
from onboard.config import (
    check_compatible,
    estop_key,
    fleet_key,
    load_fleet,
    load_mission,
)
from onboard.controller import Controller, WorldView
from onboard.errors import ConfigError, ProtocolError
from onboard.frame_reader import FrameReader, VelocityEstimator
from onboard.heading import HeadingGuard
from onboard.link_watch import LinkLatch
from onboard.mocap_check import JUMP_SPEED_FACTOR, CheckLimits, MocapCheck
from onboard.model import PolicyModel
from onboard.model_fetch import ModelSwitcher
from onboard.protocol import AuthError, MissionCommand, MissionVerifier, MocapFrame, RobotCommand, RobotStatus
from onboard.robot_auth import RobotKeys
from onboard.slots import LatencyWindow, LatestSlot, MocapSlot  # noqa: F401  (LatestSlot: importers)
from onboard.zsession import ZenohSession, load_config

ALIVE_ROLE = "robot"  # liveliness role of agents: meca/<fleet>/alive/robot/<id>
STATUS_PERIOD_S = 0.2  # status heartbeat period [s of clock time]: 5 Hz
MALFORMED_LOG_PERIOD_NS = 1_000_000_000  # at most one line a second about malformed payloads
LATENCY_WINDOW = 1024  # inference latencies kept for the status percentiles [ticks]


@dataclass(frozen=True)
class AgentOptions:
    """What `meca onboard` was asked to run. None means the default named in each comment."""

    robot_id: str
    fleet_path: Path
    mission_path: Path
    model_path: Path | None = None  # the mission's `model`
    manifest_path: Path | None = None  # manifest.yaml in the folder of the mission's model
    model_dir: Path | None = None  # switched models (onboard.model_fetch): default_model_dir(fleet, robot)
    zenoh_path: Path | None = None  # the robot's zenoh config in the fleet file
    time_scale: float | None = None  # MECA_TIME_SCALE, else 1 (real time)
    epoch_ns: int | None = None  # MECA_EPOCH_NS, else now (only for a scaled clock)
    tick_on_frame: bool = False  # run a tick per new frame (bench, lockstep sims) instead of at 10 Hz
    cpus: tuple[int, ...] | None = None  # pin the agent and the threads it starts to these CPUs (None: any)
    allow_dev_key: bool = False  # accept the public demo key under backend: real (`--dev`)
    status_period_s: float = STATUS_PERIOD_S
    latency_window: int = LATENCY_WINDOW


# --- The process --------------------------------------------------------------------------------------------


def _log(robot_id: str, message: str) -> None:
    sys.stderr.write(f"meca onboard {robot_id}: {message}\n")
    sys.stderr.flush()


class Agent:
    """One robot's agent. Construction loads and checks everything (configs, key, model, zenoh config) and
    raises a MecaError with one line on the first problem, before any network activity; run() flies."""

    def __init__(self, options: AgentOptions) -> None:
        self.options = options
        if options.cpus is not None:
            pin_cpus(options.cpus)  # before onnxruntime and zenoh start threads: they inherit the mask
        self.clock: Clock = clock_from_env(options.time_scale, options.epoch_ns)
        self.fleet = load_fleet(options.fleet_path)
        self.mission = load_mission(options.mission_path)
        check_compatible(self.fleet, self.mission)
        self.robot = self.fleet.robot(options.robot_id)
        if not self.robot.enabled:
            raise ConfigError(f"{self.fleet.source}: robot {self.robot.id!r} is disabled (enabled: false)")
        key = fleet_key(self.fleet, allow_dev=options.allow_dev_key)
        # commands and statuses carry a MAC under this robot's own key (onboard.robot_auth)
        self.robot_key = RobotKeys.load(self.fleet.auth.robot_keys, key, [self.robot.id]).for_robot(
            self.robot.id
        )
        model_path = options.model_path or self.mission.model
        manifest = options.manifest_path or self.mission.model.parent / "manifest.yaml"
        # a model switched to over zenoh (onboard.model_fetch) runs instead of the mission's, unless --model
        self.models = ModelSwitcher(self.fleet.fleet, self.robot.id, key, options.model_dir, self.clock)
        self.model = self.models.initial(model_path, manifest, explicit=options.model_path is not None)
        self.model_pads = self.model.pads
        zenoh_path = options.zenoh_path or self.robot.zenoh
        self.zenoh_path = zenoh_path
        self.zenoh_config = load_config(zenoh_path)

        # Commands signed before this process started are refused (a restart forgets the senders' seqs).
        self.verifier = MissionVerifier(
            key,
            clock=self.clock.now_ns,
            fleet=self.fleet.fleet,
            not_before_ns=self.clock.now_ns(),
            estop_key=estop_key(self.fleet),
        )
        self.controller = Controller.from_config(
            self.model, self.mission, self.robot, self.clock.now_ns, tick_on_frame=options.tick_on_frame
        )
        self.reader = FrameReader(self.robot, self.fleet, self.mission)
        self.heading = HeadingGuard(self.robot.command_frame, lambda line: _log(self.robot.id, line))
        self.machine = state.StateMachine()
        self.period_ns = round(self.mission.policy_period_s * 1e9)
        self.stale_ns = spec.STALE_FRAME_PERIODS * self.period_ns
        self.heartbeat_timeout_ns = round(self.mission.heartbeat.timeout_s * 1e9)
        self.link = LinkLatch(self.heartbeat_timeout_ns, lambda line: _log(self.robot.id, line))
        self.status_period_ns = round(options.status_period_s * 1e9)
        # Implausible mocap holds the robot (onboard.mocap_check): a second source while the first is fresh,
        # a seq going back, a frame dated ahead of this clock, a body faster than JUMP_SPEED_FACTOR times the
        # fastest body's top speed.
        top_speed = max(
            spec.ROBOT_MAX_SPEED_MPS,
            self.mission.target_max_speed_mps,
            *(r.max_speed_mps for r in self.fleet.robots),
        )
        self.mocap_check = MocapCheck(
            CheckLimits(
                future_tolerance_ns=round(self.mission.safety.mocap_future_tolerance_s * 1e9),
                max_speed_mps=JUMP_SPEED_FACTOR * top_speed,
                source_window_ns=self.stale_ns,
            )
        )

        self.stop = threading.Event()
        self.wake = threading.Event()  # set by callbacks and signals: the main loop has something to do
        self._slot = MocapSlot()
        self._missions: collections.deque[tuple[int, MissionCommand]] = collections.deque()
        self._count_lock = threading.Lock()
        self.malformed = 0
        self.auth_rejected = 0
        self._reject_reasons: collections.Counter[str] = collections.Counter()
        self._last_reject = ""
        self._logged_rejects = 0
        self._rejects_logged_ns = -MALFORMED_LOG_PERIOD_NS  # the last line about them [clock ns]
        # malformed payloads by topic ("mocap", "mission") and the last one's error, logged with the rejects
        self._malformed_by: collections.Counter[str] = collections.Counter()
        self._last_malformed: dict[str, str] = {}
        self._logged_malformed = 0
        self._malformed_logged_ns: int | None = None  # clock time of the last such line
        self._inference = LatencyWindow(options.latency_window)
        self._velocities = VelocityEstimator()
        self._frame_velocities: dict[str, tuple[float, float]] = {}
        self._said_estimated = False
        self._last_heartbeat_ns: int | None = None
        self._stale_gap_ns: int | None = None  # set by the mocap callback: a frame came after a stale gap
        self._tick_now = False  # run a tick at the next loop pass and re-phase the 10 Hz clock to it
        self._cmd_seq = 0
        self._status_seq = 0
        self._cmd_pub: zenoh.Publisher | None = None
        self._status_pub: zenoh.Publisher | None = None
        self._previous_handlers: dict[int, Any] = {}
        self.controller.warm_up()  # a few inferences, so the first real tick is not the slow one

    @property
    def robot_id(self) -> str:
        return self.robot.id

    # --- zenoh callbacks: keep / verify, hand over, return (never block, never call zenoh) -----------------

    def _on_mocap(self, sample: zenoh.Sample) -> None:
        # Kept undecoded: the loop decodes the payload it takes (`_take_frame`), so a flood costs a copy each.
        now = self.clock.now_ns()
        previous_ns = self._slot.put(sample.payload.to_bytes(), now)
        if previous_ns is not None and now - previous_ns > self.stale_ns:  # nothing came for longer than that
            with self._count_lock:
                self._stale_gap_ns = now - previous_ns
        if self.options.tick_on_frame:
            self.wake.set()

    def _on_mission(self, sample: zenoh.Sample) -> None:
        now = self.clock.now_ns()
        try:
            cmd = self.verifier.verify(sample.payload.to_bytes())
        except AuthError as exc:
            with self._count_lock:
                self.auth_rejected += 1
                self._reject_reasons[exc.reason] += 1
                self._last_reject = str(exc)
            return
        except ProtocolError as exc:
            self._count_malformed("mission", exc)
            return
        self._missions.append((now, cmd))
        self.wake.set()

    def _count_malformed(self, topic: str, exc: ProtocolError) -> None:
        with self._count_lock:
            self.malformed += 1
            self._malformed_by[topic] += 1
            self._last_malformed[topic] = str(exc)[:160]

    # --- signals -------------------------------------------------------------------------------------------

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self.stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.stop.set()
        self.wake.set()

    def _open_session(self) -> ZenohSession:
        """The zenoh session. A robot's client config waits for the router (timeout_ms -1): meanwhile zenoh
        holds this thread, so a Python signal handler could only run once it returns; SIGINT and SIGTERM
        therefore keep their default action while it opens and end the process at once (nothing has been
        sent yet, so there is nothing to stop cleanly)."""
        if threading.current_thread() is not threading.main_thread():
            return ZenohSession(self.zenoh_config, handle_signals=False)
        previous = {sig: signal.signal(sig, signal.SIG_DFL) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            return ZenohSession(self.zenoh_config, handle_signals=False)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _install_signals(self) -> None:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[sig] = signal.signal(sig, self._on_signal)

    def _restore_signals(self) -> None:
        if threading.current_thread() is threading.main_thread():
            for sig, handler in self._previous_handlers.items():
                signal.signal(sig, handler)
            self._previous_handlers.clear()

    # --- main loop -----------------------------------------------------------------------------------------

    def run(self) -> int:
        """Fly until SIGINT / SIGTERM (or `stop` is set); returns the exit code, 0."""
        fleet, rid = self.fleet.fleet, self.robot.id
        zs_open = self._open_session()
        self._install_signals()
        try:
            with zs_open as zs:
                session = zs.session
                json_enc = zenoh.Encoding.APPLICATION_JSON
                # express: send at once rather than batch; commands are the latency-critical output.
                # DROP, not BLOCK, on congestion. A blocking publication waits while a link's queue is full,
                # up to zenoh's wait_before_close (5 s): at the router, for the slowest link it is forwarded
                # on (the base or plant, recorder, station), with everything else this robot sends waiting
                # behind it (tests/onboard/test_agent_dead_link.py); on this robot's own dead link, in put(),
                # which would stall this loop (no watchdog, no status, no stop). A dropped command is
                # superseded by the next a period later (10 Hz, in every state), and the base brakes on its
                # own when commands stop (onboard.base's watchdog, the plant's cmd_timeout_s). The price: a
                # router starved of CPU may drop one (after zenoh's wait_before_drop, 1 ms, with the
                # priority's batches all queued), and the base keeps the previous setpoint one period more.
                self._cmd_pub = session.declare_publisher(
                    keys.robot_cmd(fleet, rid),
                    encoding=json_enc,
                    priority=zenoh.Priority.REAL_TIME,
                    congestion_control=zenoh.CongestionControl.DROP,
                    express=True,
                )
                # Statuses drop for the same reason: the next comes within 0.2 s (5 Hz, and on each change).
                self._status_pub = session.declare_publisher(
                    keys.robot_status(fleet, rid),
                    encoding=json_enc,
                    congestion_control=zenoh.CongestionControl.DROP,
                    express=True,
                )
                session.declare_subscriber(keys.mocap(fleet), self._on_mocap)
                session.declare_subscriber(keys.mission(fleet), self._on_mission)
                self.models.start(session, self.wake)  # model switch orders; fetches on its own thread
                # Declared last: a peer that sees the token knows the subscriptions are in place.
                token = session.liveliness().declare_token(keys.alive(fleet, ALIVE_ROLE, rid))
                _log(
                    rid,
                    f"up: fleet {fleet}, model {self.model.path.name} (sha256 {self.model.sha256[:12]}..., "
                    f"pads {self.model_pads}), zenoh {self.zenoh_path}, "
                    f"{'tick on frame' if self.options.tick_on_frame else 'policy 10 Hz'}",
                )
                try:
                    self._loop()
                finally:
                    # Also on an unexpected error: the base's last word from this agent is zero velocity.
                    final_mode = "estop" if self.machine.state == state.ESTOP else "stop"
                    self._send_zero(self.clock.now_ns(), final_mode)
                    _log(rid, f"stopping: last command sent (zero velocity, mode {final_mode}), closing the session")
                    token.undeclare()
        finally:
            self._restore_signals()
        _log(rid, "stopped (session closed)")
        return 0

    def _loop(self) -> None:
        now = self.clock.now_ns()
        next_tick = now
        next_status = now
        while not self.stop.is_set():
            self.wake.clear()
            self._drain_missions()
            now = self.clock.now_ns()
            self._check_deadlines(now)
            rephase, self._tick_now = self._tick_now, False
            if rephase or now >= next_tick or (self.options.tick_on_frame and self._slot.has_new):
                self._tick(now)
                if self.options.tick_on_frame or rephase:
                    next_tick = now + self.period_ns
                else:
                    next_tick += self.period_ns
                    if next_tick <= now:  # overran (e.g. the process was suspended): skip, don't burst
                        next_tick = now + self.period_ns
            now = self.clock.now_ns()
            if now >= next_status:
                self._publish_status(now)
                next_status += self.status_period_ns
                if next_status <= now:
                    next_status = now + self.status_period_ns
            deadline = self._watchdog_deadline_ns()
            wake_ns = min(next_tick, next_status, deadline if deadline is not None else next_tick)
            wait_s = (wake_ns - self.clock.now_ns()) * 1e-9
            if wait_s > 0:
                self.clock.wait(self.wake, wait_s)

    def _drain_missions(self) -> None:
        while self._missions:
            recv_ns, cmd = self._missions.popleft()
            if self._last_heartbeat_ns is None or recv_ns > self._last_heartbeat_ns:
                self._last_heartbeat_ns = recv_ns
            transition = self.machine.mission(cmd.kind, cmd.mission_id)
            if transition is not None:
                _log(self.robot.id, f"{transition} from {cmd.sender}")
                if transition.new in (state.ESTOP, state.STOPPED):
                    self._send_zero(self.clock.now_ns(), self.machine.mode)  # at once, not at the next tick
                if transition.new == state.ARMED:
                    # Tick at once and re-phase the policy clock to the start: every robot's first policy step
                    # then comes within transport time of the mission start (targets flee from it), not up
                    # to one period later, and the fleet's ticks are in phase, as the training env's steps.
                    self._tick_now = True
                if self._status_pub is not None:
                    self._publish_status(self.clock.now_ns())
        with self._count_lock:
            rejected, last = self.auth_rejected, self._last_reject
            reasons = ", ".join(f"{r} {n}" for r, n in sorted(self._reject_reasons.items()))
        now = self.clock.now_ns()
        if rejected > self._logged_rejects and now - self._rejects_logged_ns >= MALFORMED_LOG_PERIOD_NS:
            self._rejects_logged_ns = now  # the first at once, then at most one line a second, as malformed
            _log(
                self.robot.id,
                f"ignored {rejected - self._logged_rejects} mission command(s) "
                f"(since start: {reasons}; last: {last})",
            )
            self._logged_rejects = rejected
        self._log_malformed()
        model = self.models.poll(self.machine.state, self.model)  # never while a mission is active
        if model is not None:
            self._use_model(model)

    def _use_model(self, model: PolicyModel) -> None:
        """Run `model` from the next tick on (checked by onboard.model_fetch), and say so in a status."""
        self.model, self.model_pads = model, model.pads
        self._inference = LatencyWindow(self.options.latency_window)  # the new model's latencies only
        tick = self.options.tick_on_frame
        self.controller = Controller.from_config(model, self.mission, self.robot, self.clock.now_ns, tick)
        self.controller.warm_up()
        self._publish_status(self.clock.now_ns())

    def _log_malformed(self) -> None:
        """One line for the malformed payloads since the last one, by topic, with the last error of each, at
        most once a second: a flood costs a line a second, not a line per payload."""
        if self.malformed == self._logged_malformed:  # the usual pass: nothing new (re-read under the lock)
            return
        now = self.clock.now_ns()
        if (
            self._malformed_logged_ns is not None
            and now - self._malformed_logged_ns < MALFORMED_LOG_PERIOD_NS
        ):
            return
        with self._count_lock:
            total = self.malformed
            if total == self._logged_malformed:
                return
            by = ", ".join(f"{t} {n}" for t, n in sorted(self._malformed_by.items()))
            last = "; ".join(f"{t}: {e}" for t, e in sorted(self._last_malformed.items()))
        _log(
            self.robot.id,
            f"dropped {total - self._logged_malformed} malformed payload(s) (since start: {by}; last {last})",
        )
        self._logged_malformed = total
        self._malformed_logged_ns = now

    def _watchdog_deadline_ns(self) -> int | None:
        """While RUNNING: when the newest frame or heartbeat turns stale [clock ns] (1 ns past its limit, the
        limits being strict): the loop wakes then. None when neither can expire (not running, nothing yet)."""
        if self.machine.state != state.RUNNING:
            return None
        ends = []
        item = self._slot.peek()
        if item is not None:
            frame, recv_ns = item
            ends.append(min(frame.t_ns, recv_ns) + self.stale_ns + 1)  # the age is measured from the older
        if self._last_heartbeat_ns is not None:
            ends.append(self._last_heartbeat_ns + self.heartbeat_timeout_ns + 1)
        return min(ends) if ends else None

    def _check_deadlines(self, now: int) -> None:
        """In RUNNING, hold at once (zero command) when a time limit failed: the newest frame or heartbeat is
        older than its limit now, or a frame came only after the previous one had gone stale (a gap the
        mocap callback saw: so a late wake-up of this loop cannot miss a short outage)."""
        with self._count_lock:
            gap_ns, self._stale_gap_ns = self._stale_gap_ns, None
        if self.machine.state != state.RUNNING:
            return
        limit_ms = self.stale_ns / 1e6
        age_ns = self._mocap_age_ns(now, self._slot.peek())
        if age_ns is not None and age_ns > self.stale_ns and self._slot.has_new:
            # the frame in use is stale but a newer payload waits (this loop woke late): use that one
            self._take_frame(now)
            age_ns = self._mocap_age_ns(now, self._slot.peek())
        silent_ns = None if self._last_heartbeat_ns is None else now - self._last_heartbeat_ns
        if gap_ns is not None:
            reason = f"mocap stale: no fresh frame for {gap_ns / 1e6:.0f} ms (limit {limit_ms:.0f} ms)"
        elif age_ns is not None and age_ns > self.stale_ns:
            reason = f"mocap stale: {age_ns / 1e6:.0f} ms old (limit {limit_ms:.0f} ms)"
        elif silent_ns is not None and silent_ns > self.heartbeat_timeout_ns:
            reason = (
                f"no mission heartbeat for {silent_ns / 1e9:.2f} s "
                f"(timeout {self.heartbeat_timeout_ns / 1e9:g} s)"
            )
        else:
            return
        self._transitioned(self.machine.tick(False, reason), now)
        self._send_zero(self.clock.now_ns(), self.machine.mode)

    def _transitioned(self, transition: state.Transition | None, now: int) -> None:
        """Log a state change and say it in a status at once (the 5 Hz heartbeat would miss a short HOLD)."""
        if transition is None:
            return
        _log(self.robot.id, str(transition))
        if self._status_pub is not None:
            self._publish_status(now)

    def _mocap_age_ns(self, now: int, item: tuple[MocapFrame, int] | None) -> int | None:
        if item is None:
            return None
        frame, recv_ns = item
        return max(now - frame.t_ns, now - recv_ns, 0)

    def _watchdog(self, now: int, age_ns: int | None, view: WorldView | None, why: str) -> tuple[bool, str]:
        if age_ns is None:
            return False, "no mocap frame yet"
        if age_ns > self.stale_ns:
            return False, f"mocap stale: {age_ns / 1e6:.0f} ms old (limit {self.stale_ns / 1e6:.0f} ms)"
        if self.mocap_check.reason:
            return False, f"implausible mocap: {self.mocap_check.reason}"
        if view is None:
            return False, why
        if self._last_heartbeat_ns is None:
            return False, "no mission heartbeat yet"
        silent_ns = now - self._last_heartbeat_ns
        if silent_ns > self.heartbeat_timeout_ns:
            return False, (
                f"no mission heartbeat for {silent_ns / 1e9:.2f} s "
                f"(timeout {self.heartbeat_timeout_ns / 1e9:g} s)"
            )
        return True, ""

    def _take_frame(self, now: int) -> None:
        """Decode the newest mocap payload if the loop has not taken it yet: a malformed one is counted and
        dropped (the frame in use stays); a frame is checked for plausibility (`mocap_check`, whose verdict
        the watchdog reads) and becomes the frame in use, with its velocities."""
        taken = self._slot.take()
        if taken is None:
            return
        payload, recv_ns = taken
        try:
            frame = protocol.decode_mocap_frame(payload)
        except ProtocolError as exc:
            self._count_malformed("mocap", exc)
            return
        self.mocap_check.check(frame, recv_ns, now)
        self._slot.use(frame, recv_ns)
        self._frame_velocities = self._velocities.update(frame)
        ego = self.reader.find_ego(frame)
        if not self._said_estimated and ego is not None and ego.id in self._velocities.estimated:
            self._said_estimated = True
            _log(self.robot.id, "the mocap frames carry no velocity of this robot: using finite differences")

    def _tick(self, now: int) -> None:
        self._take_frame(now)
        item = self._slot.peek()
        view, why = None, ""
        if item is not None:
            view, why = self.reader.read(item[0], self._frame_velocities)
            if self.heading.body and view is not None:  # a body-frame robot needs its yaw (no search else)
                view, why = self.heading.admit(view, why, self.reader.find_ego(item[0]))
        ready, reason = self._watchdog(now, self._mocap_age_ns(now, item), view, why)
        heard = (self._last_heartbeat_ns, None if item is None else item[1])
        ready, reason = self.link.check(self.machine.state, now, *heard, ready, reason)  # onboard.link_watch
        self._transitioned(self.machine.tick(ready, reason), now)
        if self.machine.state == state.RUNNING and view is not None:
            self._send_policy(view, item[0].t_ns)
        else:
            self._send_zero(self.clock.now_ns(), self.machine.mode)

    def _send_policy(self, view: WorldView, frame_t_ns: int) -> None:
        step = self.controller.step(view, frame_t_ns)
        self._inference.add(step.inference_us)
        now, action = step.t_ns, step.action
        v = self.heading.velocity(step.velocity_mps)  # after the safety layer, which works in the world frame
        cmd = RobotCommand(self._cmd_seq, now, self.robot.id, action, v, "run", frame=self.heading.frame)
        self._publish_cmd(cmd)

    def _send_zero(self, now: int, mode: str) -> None:
        self.controller.hold(now)
        zero = RobotCommand(self._cmd_seq, now, self.robot.id, 0, (0.0, 0.0), mode, frame=self.heading.frame)
        self._publish_cmd(zero)

    def _publish_cmd(self, cmd: RobotCommand) -> None:
        assert self._cmd_pub is not None
        self._cmd_pub.put(robot_auth.sign(cmd, self.robot_key))
        self._cmd_seq += 1

    def status(self, now: int) -> RobotStatus:
        """The status heartbeat as of clock time now [ns]."""
        age_ns = self._mocap_age_ns(now, self._slot.peek())
        p50, p99 = self._inference.percentiles()
        with self._count_lock:
            malformed, rejected = self.malformed, self.auth_rejected
        return RobotStatus(
            seq=self._status_seq,
            t_ns=now,
            robot_id=self.robot.id,
            state=self.machine.state,
            mocap_age_ms=None if age_ns is None else age_ns / 1e6,
            latency_p50_us=p50,
            latency_p99_us=p99,
            dropped=self._slot.dropped,
            malformed=malformed,
            auth_rejected=rejected,
            model_sha256=self.model.sha256,
        )

    def _publish_status(self, now: int) -> None:
        assert self._status_pub is not None
        self._status_pub.put(robot_auth.sign(self.status(now), self.robot_key))
        self._status_seq += 1


def pin_cpus(cpus: tuple[int, ...]) -> None:
    """Restrict this process's calling thread (and the threads it starts afterwards) to `cpus`; ConfigError
    when one is not available to it. On a robot's computer: cores that the rest of the system leaves alone
    (on this project's 2-core test host, `meca bench onboard --agent-cpus 1` measured no difference)."""
    available = os.sched_getaffinity(0)
    missing = sorted(set(cpus) - available)
    if not cpus or missing:
        raise ConfigError(
            f"--cpus {','.join(map(str, cpus))}: CPU {missing[0] if missing else '?'} is not available to "
            f"this process (available: {','.join(map(str, sorted(available)))})"
        )
    os.sched_setaffinity(0, set(cpus))


def run_agent(options: AgentOptions) -> int:
    """`meca onboard`: check everything, then fly until SIGINT / SIGTERM. MecaError on a bad start."""
    return Agent(options).run()
