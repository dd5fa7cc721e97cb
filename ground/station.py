"""The ground station process (`meca ground`) and the operator's commands from any shell (`meca mission`).

`GroundStation.run` holds, in one process with one zenoh session:

    bridge thread   source.next_frame -> MocapBridge -> keys.mocap (one frame per source frame)
    main thread     every 10 ms of clock time: roster events (liveliness, status), authentic mission commands
                    of other senders, MissionControl.tick (heartbeat, readiness, success, timeout,
                    MissionState on keys.mission_state), the view (rich live table at 2 Hz, or one line
                    per change with --no-view), the recorder's annotation and events
    model server    when the mission's model folder has a manifest.yaml: its models by sha256
                    (ground.model_server), for agents told to switch models
    recorder        optional (--record DIR): ground.recorder.FlightRecorder on meca/<fleet>/**
    foxglove        optional (--foxglove [PORT]): ground.foxglove_live.LiveView, a WebSocket server with the
                    recorder's scene and log channels and per-robot plot channels, fed from its own thread

It declares the liveliness token keys.alive(fleet, "ground", "station"). SIGINT / SIGTERM end it cleanly: the
bridge stops, the recorder finishes its file, the session closes. With --start it arms a mission at once;
with --once it exits END_LINGER_S after that mission has ended (exit code 0 on success, 1 otherwise), so
the flight log holds the robots' answer to the end.

The operator's commands (`operator_command`) open their own session, sign with their own sender id
(`cli-<pid>`, seq from the clock as every signer does), and read the roster the same way the station does.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import sys
import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from ground.arm_check import ModelRoster, expected_model, refusal
from ground.bridge import (
    MocapBridge,
    MocapSource,
    SourceOptions,
    body_specs,
    make_source,
    obstacle_bodies,
    run_bridge,
)
from ground.mission import TERMINAL, MissionControl, MissionParams, new_mission_id
from ground.monitor import REFRESH_HZ, ChangePrinter, LiveView, StationView, View
from ground.roster import FleetWatch, RobotHealth, Roster
from onboard import keys
from onboard.clock import Clock
from onboard.errors import ConfigError
from onboard.protocol import MissionSigner, MissionState, MissionVerifier, RobotStatus, WireError, encode
from onboard.robot_auth import RobotKeys, RobotVerifier

if TYPE_CHECKING:
    import zenoh

    from onboard.config import FleetConfig, MissionConfig
    from onboard.zsession import ZenohSession

GROUND_ROLE = "ground"
STATION_ID = "station"
LOOP_S = 0.01  # main loop period [s, clock time]
# With --once, how long the station keeps recording after its mission ended [s, clock time]: the robots'
# answer to the end (their stop or e-stop commands, a period or two later) belongs in the flight log.
END_LINGER_S = 0.3
ROBOT_CONFIRM = {
    "start": ("ARMED", "RUNNING", "HOLD"),
    "stop": ("STOPPED", "IDLE", "ESTOP"),
    "estop": ("ESTOP",),
}


def mission_publisher(session: zenoh.Session, fleet: str) -> Any:
    """The publisher of signed mission commands: reliable, top priority, express (not batched), so an e-stop
    is not queued behind mocap; dropped, not blocking, on congestion. The router forwards one publication to
    every robot: a blocking one waits for the slowest link, so one robot whose cable is cut would stall every
    robot's heartbeat and mocap for up to zenoh's wait_before_close (5 s), and the whole fleet would hold
    (tests/sim/test_multihost_netns.py cuts one). Heartbeats come every period and stop and estop are re-sent,
    so a copy dropped on a congested link is followed by the next."""
    import zenoh

    return session.declare_publisher(
        keys.mission(fleet),
        reliability=zenoh.Reliability.RELIABLE,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


def status_verifier(fleet: FleetConfig, key: bytes | None, clock: Clock) -> RobotVerifier | None:
    """The check of the robots' statuses under their robot keys (onboard.robot_auth); None when they cannot
    be had: keys derived from the fleet key, and no fleet key (`key` None)."""
    if key is None and fleet.auth.robot_keys == "derived":
        return None
    keys_ = RobotKeys.load(fleet.auth.robot_keys, key or b"", fleet.robot_ids)
    return RobotVerifier(RobotStatus, keys_, clock=clock.now_ns)


@dataclass(frozen=True)
class StationOptions:
    """How `meca ground` runs (the CLI's flags)."""

    source: str = "sim"
    record_dir: Path | None = None
    view: bool = True
    start: bool = False  # arm a mission at once
    once: bool = False  # exit when the --start mission has ended
    replay_path: Path | None = None
    replay_loop: bool = False
    mocap_type: str = "mock"
    mocap_host: str | None = None
    mocap_args: Mapping[str, str] = field(default_factory=dict)
    mission: MissionParams = field(default_factory=MissionParams)
    foxglove_port: int | None = None  # the Foxglove live view's WebSocket port (0: any free one); None: off
    foxglove_host: str = "127.0.0.1"


def recording_metadata(fleet: FleetConfig, mission: MissionConfig, source: str, clock: Clock) -> dict:
    """The MCAP metadata of a flight: the recorder's (fleet, mission, model sha256, software; it may run git,
    so call this before opening a zenoh session) plus the station's own settings."""
    from ground.recorder import config_metadata

    meta = config_metadata(fleet, mission)
    meta["ground"] = {"mocap_source": source, "time_scale": f"{clock.scale:g}"}
    return meta


def recorder_class() -> Any:
    from ground.recorder import FlightRecorder  # without the ground extra: onboard.cli names it

    return FlightRecorder


def _open_recorder(session: zenoh.Session, fleet: str, path: Path, metadata: dict, clock: Clock) -> Any:
    recorder = recorder_class()(session, fleet, path, metadata, clock=clock)
    recorder.start()
    return recorder


def _open_foxglove(station: GroundStation, opts: StationOptions) -> Any:
    from ground.foxglove_live import LiveView  # without the ground extra: onboard.cli names it
    from ground.recorder import body_radii

    live = LiveView(
        station.fleet.fleet,
        station.robot_ids,
        station.clock,
        host=opts.foxglove_host,
        port=opts.foxglove_port,
        radii_m=body_radii(station.fleet, station.mission_cfg),
        session=station.zs.session,  # the fleet topics, relayed as the recorder records them
    )
    try:
        live.start()
    except RuntimeError as exc:  # the port is taken, or the host is not an address of this machine
        raise ConfigError(
            f"--foxglove: cannot listen on {opts.foxglove_host}:{opts.foxglove_port}: {exc}"
        ) from None
    print(
        f"foxglove: ws://{opts.foxglove_host}:{live.port} (open it in Foxglove)", file=station.out, flush=True
    )
    return live


class GroundStation:
    """One `meca ground` process: bridge, mission control, roster, view, recorder (module docstring)."""

    def __init__(
        self,
        fleet: FleetConfig,
        mission: MissionConfig,
        key: bytes,
        zs: ZenohSession,
        clock: Clock,
        options: StationOptions | None = None,
        out: IO[str] | None = None,
        record_metadata: dict[str, dict[str, str]] | None = None,
    ) -> None:
        self.fleet = fleet
        self.record_metadata = record_metadata
        self.mission_cfg = mission
        self.zs = zs
        self.clock = clock
        self.options = options or StationOptions()
        self.out = out or sys.stdout
        self.robot_ids = tuple(r.id for r in fleet.enabled_robots)
        self.roster = Roster(self.robot_ids, clock)
        self.bridge = MocapBridge(body_specs(fleet, mission), obstacle_bodies(mission))
        self.signer = MissionSigner(key, fleet.fleet, sender="ground", clock=clock.now_ns)
        self._verifier = MissionVerifier(key, clock=clock.now_ns, fleet=fleet.fleet)
        self.status_verifier = status_verifier(fleet, key, clock)
        self._commands: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._events: deque[str] = deque(maxlen=4)
        self.recorder: Any = None
        self.recording_path: Path | None = None
        self.foxglove: Any = None  # ground.foxglove_live.LiveView while running with foxglove_port
        self.mission_state: MissionState | None = None
        self.auth_rejected = 0
        self._state_pub: Any = None
        self._printer: ChangePrinter | None = None
        self._t0_ns = clock.now_ns()

    # --- Callbacks ----------------------------------------------------------------------------------------

    def _on_mission_sample(self, sample: zenoh.Sample) -> None:
        self._commands.put(sample.payload.to_bytes())  # verified in the main loop

    def _on_state(self, state: MissionState) -> None:
        self.mission_state = state
        if self._state_pub is not None:
            self._state_pub.put(encode(state))
        if self._printer is not None:
            self._printer.mission((self.clock.now_ns() - self._t0_ns) * 1e-9, state)

    def _on_event(self, level: str, message: str, transition: bool) -> None:
        t_s = (self.clock.now_ns() - self._t0_ns) * 1e-9
        self._events.append(f"{t_s:7.2f} s {level} {message}")
        if self.recorder is not None:
            self.recorder.log_event(level, message)
        if self.foxglove is not None:
            self.foxglove.log_event(level, message)
        if not transition and not self.options.view:
            print(f"[{t_s:8.2f} s] {level} {message}", file=self.out, flush=True)

    # --- Run ----------------------------------------------------------------------------------------------

    def run(self) -> int:
        """Run until SIGINT/SIGTERM (or, with --once, the mission's end). Exit code (see module docstring)."""
        import zenoh

        opts, session, fleet = self.options, self.zs.session, self.fleet.fleet
        source = make_source(
            opts.source,
            SourceOptions(
                fleet=self.fleet,
                mission=self.mission_cfg,
                clock=self.clock,
                session=session,
                replay_path=opts.replay_path,
                replay_loop=opts.replay_loop,
                mocap_type=opts.mocap_type,
                mocap_host=opts.mocap_host,
                mocap_args=opts.mocap_args,
            ),
        )
        mission_id = new_mission_id(fleet, self.clock.now_ns()) if opts.start else None
        with contextlib.ExitStack() as stack:  # whatever fails midway, what was opened is closed, in reverse
            if opts.record_dir is not None:
                opts.record_dir.mkdir(parents=True, exist_ok=True)
                name = mission_id or new_mission_id(fleet, self.clock.now_ns())
                self.recording_path = opts.record_dir / f"{name}.mcap"
                meta = self.record_metadata
                if meta is None:
                    meta = recording_metadata(self.fleet, self.mission_cfg, opts.source, self.clock)
                self.recorder = _open_recorder(session, fleet, self.recording_path, meta, self.clock)
                stack.callback(self.recorder.close)
            if opts.foxglove_port is not None:
                self.foxglove = _open_foxglove(self, opts)
                stack.callback(self.foxglove.close)
            token = session.liveliness().declare_token(keys.alive(fleet, GROUND_ROLE, STATION_ID))
            stack.callback(token.undeclare)
            manifest = self.mission_cfg.model.parent / "manifest.yaml"
            if manifest.is_file():  # the fleet's models, by sha256, for agents told to switch
                from ground.model_server import ModelServer

                server = ModelServer(session, fleet, manifest, lambda m: self._on_event("info", m, False))
                stack.callback(server.close)
                self._on_event("info", f"serving {len(server.models)} model(s) of {manifest}", False)
            mocap_pub = session.declare_publisher(
                keys.mocap(fleet), congestion_control=zenoh.CongestionControl.DROP, express=True
            )
            stack.callback(mocap_pub.undeclare)
            self._state_pub = session.declare_publisher(keys.mission_state(fleet))
            stack.callback(self._state_pub.undeclare)
            command_pub = mission_publisher(session, fleet)
            stack.callback(command_pub.undeclare)
            mission_sub = session.declare_subscriber(keys.mission(fleet), self._on_mission_sample)
            stack.callback(mission_sub.undeclare)
            watch = FleetWatch(session, fleet, self.roster, self.clock, verifier=self.status_verifier)
            stack.callback(watch.close)
            self.control = control = MissionControl(
                self.mission_cfg,
                self.robot_ids,
                self.signer,
                command_pub.put,
                self.clock,
                opts.mission,
                on_event=self._on_event,
                on_state=self._on_state,
            )
            view: View
            if opts.view:
                view = LiveView(self.out)
            else:
                view = self._printer = ChangePrinter(self.out)
            stack.callback(view.close)
            source.open()
            stack.callback(source.close)
            bridge_stop = threading.Event()
            on_frame = control.on_frame
            if self.foxglove is not None:
                live = self.foxglove

                def on_frame(frame, _control=control.on_frame, _live=live.offer_frame) -> None:
                    _control(frame)
                    _live(frame)

            bridge_thread = threading.Thread(
                target=run_bridge,
                args=(source, self.bridge, mocap_pub.put, bridge_stop, on_frame),
                name="mocap-bridge",
                daemon=True,
            )
            bridge_thread.start()
            stack.callback(bridge_thread.join, 2.0)
            stack.callback(bridge_stop.set)
            if opts.start:
                control.arm(mission_id)
            return self._loop(control, watch, view, source)

    def _loop(self, control: MissionControl, watch: FleetWatch, view: View, source: MocapSource) -> int:
        stop = self.zs.stop
        next_view_ns = 0
        health: dict[str, str] = {}
        annotation: tuple | None = None
        source_end_logged = False
        ended_ns: int | None = None  # clock time the --once mission was seen ended
        while not self.clock.wait(stop, LOOP_S):
            now = self.clock.now_ns()
            watch.pump()
            self._follow_commands(control)
            snap = self.roster.snapshot(now)
            for rid, h in snap.items():
                if health.get(rid) != h.health:
                    if rid in health:
                        level = "info" if h.health == "alive" else "warning"
                        line = f"robot {rid} {h.health} {h.reason}".rstrip()
                        if self.recorder is not None:
                            self.recorder.log_event(level, line)
                        if self.foxglove is not None:
                            self.foxglove.log_event(level, line)
                    health[rid] = h.health
            control.tick(health, self.bridge.rate_hz)
            if self.recorder is not None:
                groups = dict(control.judgement.groups)
                if (tuple(sorted(groups.items())), self.mission_cfg.rho_m) != annotation:
                    annotation = (tuple(sorted(groups.items())), self.mission_cfg.rho_m)
                    self.recorder.set_annotation(groups or None, self.mission_cfg.rho_m)
            if self.foxglove is not None:  # references only: its own thread builds and sends the messages
                self.foxglove.update(
                    snap, control.judgement.groups, self.mission_cfg.rho_m, control.state, self.bridge.rate_hz
                )
            if now >= next_view_ns:  # the live view at REFRESH_HZ; the change printer looks at 20 Hz
                next_view_ns = now + round(1e9 / (REFRESH_HZ if self.options.view else 20.0))
                view.update(self.view(control, snap))
            if source.finished and not source_end_logged:
                source_end_logged = True
                self._on_event("warning", f"mocap source {source.name} has no more frames", False)
            if self.options.once and control.state in TERMINAL and control.settled:
                if ended_ns is None:
                    ended_ns = now
                elif now - ended_ns >= END_LINGER_S * 1e9:
                    return 0 if control.state == "SUCCEEDED" else 1
        return 0

    def _follow_commands(self, control: MissionControl) -> None:
        while True:
            try:
                payload = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                cmd = self._verifier.verify(payload)
            except WireError:
                self.auth_rejected += 1  # our own copies too: each is verified once, so none is a replay
                continue
            control.follow(cmd)

    def view(self, control: MissionControl, robots: Mapping[str, RobotHealth]) -> StationView:
        s = self.bridge.stats_snapshot()
        notes = []
        if s.gated or s.lost or s.unknown_bodies:
            notes.append(
                f"bridge: gated {sum(s.gated.values())}, lost {sum(s.lost.values())}, "
                f"unknown bodies {sorted(s.unknown_bodies)[:5]}"
            )
        if self.auth_rejected or self.roster.counters.malformed:
            notes.append(
                f"rejected mission commands {self.auth_rejected}, "
                f"malformed status {self.roster.counters.malformed}"
            )
        if self.options.view:
            notes.extend(self._events)
        return StationView(
            fleet=self.fleet.fleet,
            source=self.options.source,
            t_s=(self.clock.now_ns() - self._t0_ns) * 1e-9,
            mission=control.snapshot(),
            robots=robots,
            mocap_rate_hz=self.bridge.rate_hz,
            mocap_frames=s.frames_out,
            recording=None if self.recording_path is None else str(self.recording_path),
            notes=tuple(notes),
        )


# --- Operator commands (`meca mission start|stop|estop|status`) ---------------------------------------------


@dataclass
class FleetReport:
    """What an operator command saw: each robot's health and the station's mission state (None: no station
    heard)."""

    robots: dict[str, RobotHealth]
    mission: MissionState | None
    sent: int = 0
    not_confirmed: tuple[str, ...] = ()
    lost: tuple[str, ...] = ()
    refused: str = ""  # why a start was not sent (ground.arm_check), "" when it was

    def to_json(self) -> dict:
        m = self.mission
        return {
            "mission": None
            if m is None
            else {
                "mission_id": m.mission_id,
                "state": m.state,
                "reason": m.reason,
                "elapsed_s": m.elapsed_s,
                "time_limit_s": m.time_limit_s,
                "criterion": m.criterion,
                "success_paper": m.success_paper,
                "success_strict": m.success_strict,
                "groups": dict(m.groups),
                "mocap_rate_hz": m.mocap_rate_hz,
            },
            "robots": {
                r: {
                    "health": h.health,
                    "state": h.state,
                    "reason": h.reason,
                    "latency_ms": h.latency_ms,
                    "status_age_s": h.status_age_s,
                }
                for r, h in self.robots.items()
            },
            "sent": self.sent,
            "not_confirmed": list(self.not_confirmed),
            "lost": list(self.lost),
            "refused": self.refused,
        }


def format_report(report: FleetReport) -> str:
    m = report.mission
    lines = []
    if m is None:
        lines.append("mission: no ground station heard (is `meca ground` running?)")
    else:
        elapsed = "-" if m.elapsed_s is None else f"{m.elapsed_s:.1f} s"
        lines.append(
            f"mission {m.mission_id or '-'}: {m.state}"
            + (f" ({m.reason})" if m.reason else "")
            + f", elapsed {elapsed} of {m.time_limit_s:g} s, success paper "
            f"{'yes' if m.success_paper else 'no'} strict {'yes' if m.success_strict else 'no'}"
        )
    for rid, h in report.robots.items():
        latency = "-" if h.latency_ms is None else f"{h.latency_ms:.2f} ms"
        why = f" ({h.reason})" if h.reason else ""
        lines.append(f"  {rid:<10} {h.health:<6} {h.state or '-':<8} latency {latency}{why}")
    return "\n".join(lines)


def operator_command(
    zs: ZenohSession,
    fleet: FleetConfig,
    key: bytes | None,
    clock: Clock,
    kind: str,
    *,
    mission: MissionConfig | None = None,
    mission_id: str | None = None,
    gather_s: float = 1.0,
    timeout_s: float = 3.0,
    repeat_s: float = 1.0,
    out: IO[str] | None = None,
    status_key: bytes | None | bool = True,
) -> tuple[int, FleetReport]:
    """Run `meca mission <kind>`: status (listen gather_s, report), start, stop or estop (sign, send, wait
    until every robot that is not lost confirms, at most timeout_s [s]). Returns (exit code, report):
    0 when every enabled robot confirmed (status: always 0), 1 when any is lost or did not confirm.

    estop is sent at once and re-sent (freshly signed) every 50 ms for repeat_s, so it reaches agents even
    while this new session is still connecting; start goes out once, after the mission topic has a
    subscriber and the robots have been heard (or gather_s passed); stop is re-sent like estop.

    start is refused (exit code 1, one line naming the robots) when a robot that is not lost reports a model
    other than the mission's, or none yet (ground.arm_check); nothing is sent then.

    Only statuses with a valid MAC under their robot's key confirm (`status_verifier` with the fleet key:
    `status_key` True means `key` is it; an e-stop signed with the e-stop-only key passes the fleet key here,
    or None without one, and then no confirmation can be authenticated and the exit code is 1).
    """
    out = out or sys.stdout
    robot_ids = tuple(r.id for r in fleet.enabled_robots)
    roster = ModelRoster(robot_ids, clock)
    expected = expected_model(mission) if kind == "start" and mission is not None else None
    refused = ""
    session = zs.session
    verifier = status_verifier(fleet, key if status_key is True else status_key or None, clock)
    watch = FleetWatch(session, fleet.fleet, roster, clock, mission_state=True, verifier=verifier)
    pub = None if kind == "status" else mission_publisher(session, fleet.fleet)
    signer = None
    if kind != "status":
        if key is None:
            raise ConfigError("a mission command needs the fleet key")
        signer = MissionSigner(key, fleet.fleet, sender=f"cli-{os.getpid()}", clock=clock.now_ns)
    t0 = clock.now_ns()
    sent = 0
    first_send_ns: int | None = None
    next_send_ns = t0
    wake = threading.Event()
    try:
        while True:
            now = clock.now_ns()
            elapsed_s = (now - t0) * 1e-9
            watch.pump()
            snap = roster.snapshot(now)
            heard_all = all(h.health != "lost" for h in snap.values())
            if kind == "status":
                if elapsed_s >= gather_s or zs.stop.is_set():
                    break
                clock.wait(wake, 0.01)
                continue
            assert pub is not None and signer is not None
            if first_send_ns is None:
                if kind == "estop":
                    may_send = True  # at once: no waiting for discovery
                else:
                    heard = heard_all and (kind == "start" or watch.mission_state is not None)
                    heard = heard and (kind != "start" or roster.reported(snap))  # models known
                    may_send = pub.matching_status.matching and (heard or elapsed_s >= gather_s)
                if may_send:
                    first_send_ns = now
                    if mission_id is None and kind != "start" and watch.mission_state is not None:
                        mission_id = watch.mission_state.mission_id or None
                    mission_id = mission_id or new_mission_id(fleet.fleet, now)
            if first_send_ns is not None and now >= next_send_ns:
                if kind == "start" and sent == 0:
                    assert mission is not None and expected is not None
                    refused = refusal(roster.models, snap, expected)
                    if refused:
                        break
                    params = {"time_limit_s": mission.time_limit_s, "success": mission.success}
                    signer.publish(pub.put, "start", mission_id, params)
                    sent += 1
                elif kind != "start" and (now - first_send_ns) * 1e-9 <= repeat_s:
                    signer.publish(pub.put, kind, mission_id)
                    sent += 1
                    next_send_ns = now + 50_000_000
            live = [r for r, h in snap.items() if h.health != "lost"]
            confirmed = all(snap[r].state in ROBOT_CONFIRM[kind] for r in live)
            if sent and confirmed and (heard_all or elapsed_s >= gather_s):
                break
            if elapsed_s >= timeout_s or zs.stop.is_set():
                break
            clock.wait(wake, 0.01)
        snap = roster.snapshot()
        report = FleetReport(snap, watch.mission_state, sent)
        if kind != "status":
            report.lost = tuple(r for r, h in snap.items() if h.health == "lost")
            report.not_confirmed = tuple(
                r for r, h in snap.items() if h.health != "lost" and h.state not in ROBOT_CONFIRM[kind]
            )
    finally:
        watch.close()
        if pub is not None:
            pub.undeclare()
    print(format_report(report), file=out)
    if kind == "status":
        return 0, report
    if refused:
        report.refused = refused
        print(f"start: refused to arm: {refused}", file=out)
        return 1, report
    want = "/".join(ROBOT_CONFIRM[kind])
    if sent == 0:
        print(f"{kind}: not sent (nothing subscribes to {keys.mission(fleet.fleet)})", file=out)
        return 1, report
    for r in report.lost:
        print(f"{kind}: robot {r} is LOST ({snap[r].reason}): not confirmed", file=out)
    for r in report.not_confirmed:
        print(
            f"{kind}: robot {r} did not confirm: reports {snap[r].state or 'nothing'}, not {want}", file=out
        )
    if watch.roster.counters.unauthenticated:
        print(
            f"{kind}: ignored {watch.roster.counters.unauthenticated} robot statuses that failed "
            f"authentication (last: {watch.last_rejection})",
            file=out,
        )
    if verifier is None:
        print(
            f"{kind}: sent, but no confirmation can be authenticated: the robots' statuses are signed with "
            "keys derived from the fleet key, which this console lacks; check the robots",
            file=out,
        )
        return 1, report
    if report.lost or report.not_confirmed:
        return 1, report
    print(f"{kind}: every robot confirmed {want} ({sent} command(s) sent)", file=out)
    return 0, report


def report_json(report: FleetReport) -> str:
    return json.dumps(report.to_json(), indent=2)
