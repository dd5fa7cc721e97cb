"""`meca sim plant`: the sim plant as a zenoh process (commands in; raw mocap, ground truth out; faults by topic).

One process, one zenoh session (fleet.yaml's zenoh.plant unless --zenoh), everything on the run's clock
(`onboard.clock`: real time, or a scaled clock from --time-scale/--epoch-ns or MECA_TIME_SCALE/MECA_EPOCH_NS;
plant time advances with clock time, so at scale 2 the world runs twice as fast as the wall clock):

    in   meca/<fleet>/robot/*/cmd            RobotCommand of every robot (strict decode; malformed, unknown
                                             robot or a robot_id that differs from the key's are counted;
                                             so is one whose frame is not the robot's command_frame, which
                                             the base ignores: sim.plant turns body-frame ones by the heading)
    in   meca/<fleet>/ground/mission_state   MissionState: with --targets mission (default) the targets flee
                                             only while the mission is RUNNING (an episode starts at rest)
    in   meca/<fleet>/plant/control          PlantControl faults and resets (sim.plant module doc)
    out  meca/<fleet>/plant/mocap_raw        RawMocapFrame at the mission's mocap rate, t_ns = capture time,
                                             positions and headings (Plant.headings)
    out  meca/<fleet>/plant/truth            ground truth JSON (sim.plant.Plant.truth) at --truth-rate-hz
    out  meca/<fleet>/alive/plant/<node-id>  liveliness token, declared once the subscriptions are in place

Timing: capture k happens at clock time start + k / rate; the physics is advanced to exactly that time
first, so a frame's t_ns is the instant its positions are true at. A command is applied at its receive time
(the physics is advanced to it first) and counts as fresh for cmd_timeout_s of plant time from then. When the
process falls behind (a busy machine, a high time scale), missed captures are skipped and counted
(`overruns` in the truth; their seq numbers are skipped, as lost frames), never bunched. Zenoh callbacks
only append to a deque; all decoding and all publishing happen in the main loop. SIGINT/SIGTERM set the stop
event: the loop exits within one wait, the session closes, exit code 0.
"""

from __future__ import annotations

import collections
import dataclasses
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh

from onboard import keys, protocol
from onboard.clock import Clock, clock_from_env
from onboard.config import FleetConfig, MissionConfig, check_compatible, fleet_key, load_fleet, load_mission
from onboard.errors import ConfigError, ProtocolError
from onboard.messages import AuthError, RobotCommand
from onboard.robot_auth import RobotKeys, RobotVerifier
from onboard.targets import parse_targets
from onboard.zsession import ZenohSession, load_config
from sim.mocap import MocapEmulator, MocapParams
from sim.plant import Plant, PlantControl, decode_control, encode_truth
from sim.scene import PlantParams, Scene

ALIVE_ROLE = "plant"
TARGET_MODES = ("mission", "always", "static")
LATENCY_WINDOW = 2048  # command transport latencies kept for the truth's percentiles
_CMD, _STATE, _CONTROL = 0, 1, 2


def _log(message: str) -> None:
    sys.stderr.write(f"meca sim plant: {message}\n")
    sys.stderr.flush()


@dataclass(frozen=True)
class Occlusion:
    """A body (mocap name or id) missing from the frames from start_s for duration_s [s after plant start]."""

    body: str
    start_s: float
    duration_s: float


@dataclass(frozen=True)
class NodeOptions:
    """Everything `meca sim plant` takes (see its --help)."""

    fleet_path: Path
    mission_path: Path
    zenoh_path: Path | None = None  # default: the fleet's zenoh.plant
    seed: int = 0
    time_scale: float | None = None  # default: $MECA_TIME_SCALE or 1
    epoch_ns: int | None = None  # default: $MECA_EPOCH_NS or now
    noise_mm: float = 0.0
    latency_ms: float = 0.0
    dropout_pct: float = 0.0
    occlusions: tuple[Occlusion, ...] = ()
    targets: str = "mission"  # mission: flee while RUNNING; always; static: never
    truth_rate_hz: float = 10.0
    duration_s: float | None = None  # stop after this much clock time (None: until a signal)
    positions_path: Path | None = None  # YAML/JSON {id: [x, y] or [x, y, yaw_rad]} of explicit start poses
    node_id: str = "sim"
    plant: PlantParams = field(default_factory=PlantParams)
    target_escape: str | None = None  # escape preset (onboard.targets) instead of the mission's

    def __post_init__(self) -> None:
        if self.targets not in TARGET_MODES:
            raise ConfigError(f"--targets must be one of {', '.join(TARGET_MODES)}, got {self.targets!r}")
        if not 0.0 < self.truth_rate_hz <= 1000.0:
            raise ConfigError(f"--truth-rate-hz must be in (0, 1000], got {self.truth_rate_hz}")
        keys.check_id(self.node_id, "--node-id")


def load_poses(path: Path) -> tuple[dict[str, tuple[float, float]], dict[str, float]]:
    """Start poses from a YAML or JSON file: a mapping {robot or target id: [x, y] or [x, y, yaw]} [m, rad];
    returns (positions, the headings given)."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read positions: {' '.join(str(exc).split())[:200]}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping {{id: [x, y]}}")
    out, headings = {}, {}
    for key, value in data.items():
        ok = isinstance(value, list) and len(value) in (2, 3)
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        if not isinstance(key, str) or not ok:
            raise ConfigError(f"{path}: {key!r}: expected [x, y] in metres or [x, y, yaw] (yaw in radians)")
        out[key] = (float(value[0]), float(value[1]))
        if len(value) == 3:
            headings[key] = float(value[2])
    return out, headings


class PlantNode:
    """The plant process: construction loads and checks everything, `run` flies until stopped."""

    def __init__(
        self,
        options: NodeOptions,
        *,
        clock: Clock | None = None,
        zenoh_config: zenoh.Config | None = None,
        fleet: FleetConfig | None = None,
        mission: MissionConfig | None = None,
    ) -> None:
        self.options = options
        self.fleet = fleet or load_fleet(options.fleet_path)
        self.mission = mission or load_mission(options.mission_path)
        if options.target_escape is not None:
            try:
                parse_targets(options.target_escape)
            except ValueError as exc:
                raise ConfigError(f"--target-escape: {exc}") from None
            self.mission = dataclasses.replace(self.mission, target_escape=options.target_escape)
        check_compatible(self.fleet, self.mission)
        self.clock = clock or clock_from_env(options.time_scale, options.epoch_ns)
        self.zenoh_path = options.zenoh_path or self.fleet.zenoh.plant
        self.zenoh_config = zenoh_config if zenoh_config is not None else load_config(self.zenoh_path)
        poses = load_poses(options.positions_path) if options.positions_path else (None, {})
        self.positions, headings = poses
        self.scene = Scene.from_configs(self.fleet, self.mission)
        self.plant = Plant(
            self.scene, options.plant, seed=options.seed, positions=self.positions, headings=headings
        )
        self._frames = {r.id: r.command_frame for r in self.scene.robots}
        self.plant.set_targets_active(options.targets == "always")
        self.mocap = MocapEmulator(
            self.scene.body_names,
            MocapParams(
                rate_hz=self.mission.mocap_rate_hz,
                noise_mm=options.noise_mm,
                latency_ms=options.latency_ms,
                dropout_pct=options.dropout_pct,
            ),
            seed=options.seed,
        )
        for occ in options.occlusions:
            self._body_name(occ.body)  # ConfigError now rather than at start
        # The plant obeys only commands with a valid MAC under their robot's key (onboard.robot_auth), as a
        # real base does; it is a simulator, so the public demo key is allowed here.
        keys_ = RobotKeys.load(
            self.fleet.auth.robot_keys, fleet_key(self.fleet, allow_dev=True), self.fleet.robot_ids
        )
        self.cmd_verifier = RobotVerifier(RobotCommand, keys_, clock=self.clock.now_ns)
        self._rejects_logged_ns: int | None = None
        self._inbox: collections.deque[tuple[int, str, bytes, int]] = collections.deque()
        self.stop = threading.Event()
        self.start_ns: int | None = None
        self.counts = {
            "commands": 0,
            "commands_malformed": 0,
            "commands_unknown_robot": 0,
            "commands_rejected": 0,  # failed authentication (forged, unsigned, another robot's, replayed)
            "commands_wrong_frame": 0,  # authentic, but not in the robot's command_frame: ignored
            "states": 0,
            "states_malformed": 0,
            "controls": 0,
            "controls_rejected": 0,
            "overruns": 0,
            "truth_published": 0,
        }
        self._cmd_latency_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self.mission_state: str | None = None
        self.last_control_error = ""

    # --- Callbacks (zenoh threads: hand over only) ---

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        self._inbox.append((_CMD, str(sample.key_expr), sample.payload.to_bytes(), self.clock.now_ns()))

    def _on_state(self, sample: zenoh.Sample) -> None:
        self._inbox.append((_STATE, "", sample.payload.to_bytes(), self.clock.now_ns()))

    def _on_control(self, sample: zenoh.Sample) -> None:
        self._inbox.append((_CONTROL, "", sample.payload.to_bytes(), self.clock.now_ns()))

    # --- Main loop ---

    def _plant_time_s(self, t_ns: int) -> float:
        assert self.start_ns is not None
        return (t_ns - self.start_ns) * 1e-9

    def _body_name(self, name: str) -> str:
        """The mocap body name of a robot or target given by id or body name; ConfigError if unknown."""
        sc = self.scene
        for spec in sc.movers:
            if name in (spec.id, spec.body):
                return spec.body
        raise ConfigError(f"no robot or target with id or mocap body {name!r} in the plant")

    def _drain(self, upto_s: float) -> None:
        while self._inbox:
            kind, key, payload, recv_ns = self._inbox.popleft()
            # Physics up to the receive time first, so the message acts from when it arrived.
            recv_s = self._plant_time_s(recv_ns)
            self.plant.advance_to(min(recv_s, upto_s))
            if kind == _CMD:
                self._apply_command(key, payload, recv_ns, recv_s)
            elif kind == _STATE:
                self._apply_state(payload)
            else:
                self._apply_control(payload, recv_ns)

    def _apply_command(self, key: str, payload: bytes, recv_ns: int, recv_s: float) -> None:
        try:
            robot_id = keys.parse(key).robot_id
            cmd = protocol.decode_robot_command(payload)
        except (ProtocolError, keys.KeyExprError):
            self.counts["commands_malformed"] += 1
            return
        if cmd.robot_id != robot_id:
            self.counts["commands_malformed"] += 1
            return
        if not self.plant.has_robot(robot_id):
            self.counts["commands_unknown_robot"] += 1
            return
        try:
            self.cmd_verifier.check(cmd, robot_id)
        except AuthError as exc:
            self.counts["commands_rejected"] += 1
            if self._rejects_logged_ns is None or recv_ns - self._rejects_logged_ns >= 1_000_000_000:
                self._rejects_logged_ns = recv_ns  # one line a second at most: a flood cannot fill the log
                _log(f"command rejected ({exc.reason}, {self.counts['commands_rejected']} so far): {exc}")
            return
        if cmd.frame != self._frames[robot_id]:  # a base moves wrongly on another frame's velocity
            self.counts["commands_wrong_frame"] += 1
            if self.counts["commands_wrong_frame"] == 1:
                want = self._frames[robot_id]
                _log(f"ignoring {robot_id}'s {cmd.frame}-frame commands: its command_frame is {want}")
            return
        self.counts["commands"] += 1
        self._cmd_latency_ms.append((recv_ns - cmd.t_ns) * 1e-6)
        self.plant.set_command(robot_id, cmd.velocity_mps, cmd.mode, t_s=max(recv_s, 0.0), frame=cmd.frame)

    def _apply_state(self, payload: bytes) -> None:
        try:
            state = protocol.decode_mission_state(payload)
        except ProtocolError:
            self.counts["states_malformed"] += 1
            return
        self.counts["states"] += 1
        if state.state != self.mission_state:
            _log(f"mission {state.mission_id or '-'} {state.state}")
        self.mission_state = state.state
        if self.options.targets == "mission":
            self.plant.set_targets_active(state.state == "RUNNING")

    def _apply_control(self, payload: bytes, now_ns: int) -> None:
        try:
            control = decode_control(payload)
            self.apply_control(control, now_ns)
        except (ProtocolError, ConfigError) as exc:
            self.counts["controls_rejected"] += 1
            self.last_control_error = str(exc)[:200]
            _log(f"control rejected: {self.last_control_error}")
            return
        self.counts["controls"] += 1

    def apply_control(self, c: PlantControl, now_ns: int) -> None:
        """Act on a fault or reset order now (clock ns): the fault-hook API behind the control topic."""
        end_ns = now_ns + round(c.duration_s * 1e9)
        if c.action == "occlude":
            self.mocap.occlude(self._body_name(c.body), now_ns, end_ns)
        elif c.action == "dropout":
            self.mocap.dropout_burst(now_ns, end_ns, 100.0 if c.value is None else c.value)
        elif c.action == "latency":
            assert c.value is not None
            self.mocap.set_extra_latency(c.value, end_ns if c.duration_s > 0 else None)
        elif c.action == "noise":
            assert c.value is not None
            self.mocap.set_noise(c.value, end_ns if c.duration_s > 0 else None)
        elif c.action == "reset":
            self.plant.reset(seed=None if c.value is None else int(c.value), positions=self.positions)
        _log(f"control: {c.action} {c.body} {c.duration_s:g} s {'' if c.value is None else c.value}".rstrip())

    def truth(self, now_ns: int) -> dict[str, Any]:
        lat = np.asarray(self._cmd_latency_ms)
        latency = {
            "n": int(lat.size),
            "p50": float(np.percentile(lat, 50)) if lat.size else None,
            "p99": float(np.percentile(lat, 99)) if lat.size else None,
        }
        return self.plant.truth(
            now_ns,
            {
                "mocap": self.mocap.stats(),
                "counts": dict(self.counts),
                "cmd_latency_ms": latency,
                "mission_state": self.mission_state,
                "occluded": sorted(self.mocap.occluded(now_ns)),
                "node_id": self.options.node_id,
            },
        )

    def run(self, stop: threading.Event | None = None) -> int:
        """Run until SIGINT/SIGTERM, `stop` is set or --duration passes; returns the exit code, 0."""
        external = stop is not None
        fleet = self.fleet.fleet
        with ZenohSession(self.zenoh_config, handle_signals=not external) as zs:
            self.stop = stop if external else zs.stop
            session = zs.session
            json_enc = zenoh.Encoding.APPLICATION_JSON
            raw_pub = session.declare_publisher(
                keys.raw_mocap(fleet),
                encoding=json_enc,
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP,
                express=True,
            )
            truth_pub = session.declare_publisher(keys.plant_truth(fleet), encoding=json_enc)
            session.declare_subscriber(keys.all_cmd(fleet), self._on_cmd)
            session.declare_subscriber(keys.mission_state(fleet), self._on_state)
            session.declare_subscriber(keys.plant_control(fleet), self._on_control)
            token = session.liveliness().declare_token(keys.alive(fleet, ALIVE_ROLE, self.options.node_id))
            _log(
                f"up: fleet {fleet}, {self.plant.n_robots} robots, {self.plant.n_targets} targets, "
                f"{len(self.scene.obstacles)} obstacles, mocap {self.mocap.params.rate_hz:g} Hz "
                f"(noise {self.mocap.params.noise_mm:g} mm, latency {self.mocap.params.latency_ms:g} ms, "
                f"dropout {self.mocap.params.dropout_pct:g} %), physics {self.plant.params.substep_hz:g} Hz, "
                f"targets {self.options.targets}, clock scale {self.clock.scale:g}, zenoh {self.zenoh_path}"
            )
            try:
                self._loop(raw_pub, truth_pub)
            finally:
                token.undeclare()
            _log(
                f"down: {self.mocap.published} frames published, {self.counts['commands']} commands, "
                f"contacts {sum(self.plant.contact_counts.values())}"
            )
        return 0

    def _loop(self, raw_pub: zenoh.Publisher, truth_pub: zenoh.Publisher) -> None:
        clock, mocap, plant = self.clock, self.mocap, self.plant
        start = self.start_ns = clock.now_ns()
        for occ in self.options.occlusions:
            a = start + round(occ.start_s * 1e9)
            mocap.occlude(self._body_name(occ.body), a, a + round(occ.duration_s * 1e9))
        period = mocap.params.period_ns
        truth_period = round(1e9 / self.options.truth_rate_hz)
        next_capture, next_truth = start, start
        end = None if self.options.duration_s is None else start + round(self.options.duration_s * 1e9)
        while not self.stop.is_set():
            now = clock.now_ns()
            if end is not None and now >= end:
                break
            self._drain(self._plant_time_s(next_capture))
            if now >= next_capture:
                behind = (now - next_capture) // period
                if behind:  # skip the captures we are too late for, never bunch them
                    self.counts["overruns"] += behind
                    mocap.skip(behind)
                    next_capture += behind * period
                plant.advance_to(self._plant_time_s(next_capture))
                pos, _ = plant.state()
                mocap.capture(next_capture, pos, plant.headings())
                next_capture += period
            for payload in mocap.pop_due(now):
                raw_pub.put(payload)
            if now >= next_truth:
                truth_pub.put(encode_truth(self.truth(now)))
                self.counts["truth_published"] += 1
                next_truth += max(1, (now - next_truth) // truth_period + 1) * truth_period
            due = mocap.next_due_ns()
            wake = min(next_capture, next_truth, due if due is not None else next_capture)
            if end is not None:
                wake = min(wake, end)
            if not self._inbox:
                clock.wait(self.stop, (wake - clock.now_ns()) * 1e-9)


def run_plant_node(options: NodeOptions) -> int:
    """`meca sim plant`: check everything, then run until SIGINT / SIGTERM. MecaError on a bad start."""
    return PlantNode(options).run()
