"""`meca base`: one robot's base node. It subscribes to meca/<fleet>/robot/<id>/cmd, obeys only authentic
commands and drives the base through a driver (onboard.base.drivers).

- Authentication: each command is verified with onboard.robot_auth.RobotVerifier under the robot's own key
  (auth.robot_keys of the fleet file), as the simulated plant does. Forged, unsigned, another robot's,
  replayed and stale commands are counted by reason and dropped, and logged at most once a second (a flood
  cannot fill the log); a malformed payload likewise.
- Modes: run sets the velocity; hold, stop and estop zero the wheels at once. An e-stop is latched by the
  agent (until it restarts), not here: the base obeys each authentic command.
- Watchdog: no authentic command for WATCHDOG_S (on the process's clock, onboard.clock) zeroes the wheels; the
  next authentic run command moves them again.
- Speed: a setpoint above the robot's max_speed_mps is slowed to it (the agent's safety layer should already
  have done so); the serial driver also caps every wheel's speed.
- Frames: a command's velocity is world-frame unless its `frame` says "body" (an agent whose robot has
  command_frame body turned it by the robot's mocap heading already): a body-frame velocity goes to the
  driver as it is, wz 0. For a world-frame one, with heading "none" the base's x axis is taken to be the
  world's (a base that holds its heading itself, or the simulated plant path) and wz is 0: the policy
  commands no rotation. With heading "mocap" the node reads its body's yaw_rad from the newest mocap frame,
  turns the velocity into the body frame and turns the base back to yaw 0 with wz = -HEADING_GAIN_PER_S * yaw
  (at most HEADING_MAX_RADPS); without a fresh yaw (frame older than WATCHDOG_S, body lost, no yaw) it
  zeroes the wheels rather than drive in an unknown direction.
- Signals: SIGINT / SIGTERM (also while zenoh is still connecting) stop the wheels, close the driver, exit 0.
"""

from __future__ import annotations

import collections
import math
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard import keys
from onboard.base.drivers import Driver, DriverError, make_driver
from onboard.base.kinematics import body_velocity
from onboard.clock import clock_from_env
from onboard.config import RobotConfig, fleet_key, load_fleet
from onboard.errors import ConfigError
from onboard.messages import RobotCommand, WireError, decode_mocap_frame
from onboard.robot_auth import RobotKeys, RobotVerifier
from onboard.zsession import ZenohSession, load_config

WATCHDOG_S = 0.3  # no authentic command for this long [s]: zero wheels
HEADING_GAIN_PER_S = 2.0  # heading hold: wz = -gain * yaw [rad/s per rad]
HEADING_MAX_RADPS = 1.0  # its largest turn rate [rad/s]
HEADINGS = ("none", "mocap")
LOOP_WAIT_S = 0.01  # the loop wakes at least this often [s] for the watchdog
INBOX_MAX = 256  # commands waiting for the loop; beyond, the oldest are dropped (a flood)
LOG_PERIOD_NS = 1_000_000_000  # rejections and missing headings: one log line a second at most
REASONS = ("malformed", "bad_mac", "unsigned", "unknown_robot", "wrong_robot", "replayed", "stale")


def _log(robot_id: str, message: str) -> None:
    sys.stderr.write(f"meca base {robot_id}: {message}\n")
    sys.stderr.flush()


@dataclass(frozen=True)
class BaseOptions:
    robot_id: str
    driver: str  # onboard.base.drivers.DRIVERS
    fleet_path: Path
    port: str | None = None  # serial: overrides robot_types.<type>.base.port
    heading: str = "none"  # HEADINGS
    zenoh_path: Path | None = None  # default: the robot's zenoh config in the fleet file
    time_scale: float | None = None
    epoch_ns: int | None = None
    allow_dev_key: bool = False


class CommandGate:
    """What the node does with each payload and each loop turn, without transport (thread: the node's loop)."""

    def __init__(
        self,
        robot: RobotConfig,
        verifier: RobotVerifier,
        driver: Driver,
        heading: str = "none",
        log: Callable[[str], None] | None = None,
    ) -> None:
        if heading not in HEADINGS:
            raise ConfigError(f"heading: expected one of {', '.join(HEADINGS)}, got {heading!r}")
        self.robot, self.verifier, self.driver, self.heading = robot, verifier, driver, heading
        self._log = log or (lambda message: _log(robot.id, message))
        self.counts = {"accepted": 0, "rejected": 0, "watchdog_stops": 0, "slowed": 0, "no_heading": 0}
        self.rejected_by = dict.fromkeys(REASONS, 0)
        self.moving = False
        self.last_ok_ns: int | None = None
        self._rejects_logged_ns: int | None = None
        self._heading_logged_ns: int | None = None
        self.mocap_payload: bytes | None = None  # newest mocap frame (heading "mocap"), set by the node

    def on_command(self, payload: bytes, now_ns: int) -> None:
        try:
            cmd = self.verifier.verify(payload, self.robot.id)
        except WireError as exc:  # AuthError is a WireError with an auth reason
            reason = exc.reason if exc.reason in self.rejected_by else "malformed"
            self._reject(reason, exc, now_ns)
            return
        assert isinstance(cmd, RobotCommand)
        self.counts["accepted"] += 1
        self.last_ok_ns = now_ns
        if cmd.mode != "run":
            self._stop()
            return
        vx, vy = cmd.velocity_mps
        speed = math.hypot(vx, vy)
        if speed > self.robot.max_speed_mps:
            self.counts["slowed"] += 1
            vx, vy = vx * self.robot.max_speed_mps / speed, vy * self.robot.max_speed_mps / speed
        wz = 0.0
        # a body-frame command (RobotCommand.frame "body") was turned into the body frame by its agent already
        if self.heading == "mocap" and getattr(cmd, "frame", "world") == "world":
            yaw = self._yaw(now_ns)
            if yaw is None:
                self.counts["no_heading"] += 1
                if self._heading_logged_ns is None or now_ns - self._heading_logged_ns >= LOG_PERIOD_NS:
                    self._heading_logged_ns = now_ns
                    self._log(
                        f"no fresh heading of body {self.robot.body} in the mocap frames: wheels stopped "
                        f"({self.counts['no_heading']} commands so far)"
                    )
                self._stop()
                return
            vx, vy = body_velocity(vx, vy, yaw)
            wz = max(-HEADING_MAX_RADPS, min(HEADING_MAX_RADPS, -HEADING_GAIN_PER_S * yaw))
        self.driver.set_velocity(vx, vy, wz)
        self.moving = True

    def check_watchdog(self, now_ns: int) -> None:
        """Zero the wheels when the newest authentic command is older than WATCHDOG_S."""
        if not self.moving:
            return
        if self.last_ok_ns is None or now_ns - self.last_ok_ns > WATCHDOG_S * 1e9:
            self.counts["watchdog_stops"] += 1
            self._stop()
            self._log(f"watchdog: no authentic command for {WATCHDOG_S:g} s: wheels stopped")

    def summary(self) -> str:
        rejected = ", ".join(f"{r} {n}" for r, n in self.rejected_by.items() if n) or "none"
        c = self.counts
        return (
            f"{c['accepted']} commands obeyed, rejected: {rejected}; watchdog stops {c['watchdog_stops']}, "
            f"slowed to max_speed_mps {c['slowed']}"
            + (f", no heading {c['no_heading']}" if self.heading == "mocap" else "")
        )

    def _stop(self) -> None:
        self.driver.stop()
        self.moving = False

    def _reject(self, reason: str, exc: Exception, now_ns: int) -> None:
        self.counts["rejected"] += 1
        self.rejected_by[reason] += 1
        if self._rejects_logged_ns is None or now_ns - self._rejects_logged_ns >= LOG_PERIOD_NS:
            self._rejects_logged_ns = now_ns  # one line a second at most: a flood cannot fill the log
            self._log(f"command rejected ({reason}, {self.counts['rejected']} so far): {exc}")

    def _yaw(self, now_ns: int) -> float | None:
        """The robot body's yaw [rad] in the newest mocap frame, None unless that frame is at most WATCHDOG_S
        old and holds the body, valid, with a yaw."""
        payload = self.mocap_payload
        if payload is None:
            return None
        try:
            frame = decode_mocap_frame(payload)
        except WireError:
            return None
        if now_ns - frame.t_ns > WATCHDOG_S * 1e9:
            return None
        for body in frame.bodies:
            if body.id == self.robot.body:
                return body.yaw_rad if body.valid else None
        return None


class BaseNode:
    """One robot's base node. Construction loads and checks everything (fleet file, keys, zenoh config) and
    opens the driver, raising a MecaError with one line on the first problem; run() drives until a signal."""

    def __init__(self, options: BaseOptions, log: Callable[[str], None] | None = None) -> None:
        self.options = options
        self.clock = clock_from_env(options.time_scale, options.epoch_ns)
        self.fleet = load_fleet(options.fleet_path)
        self.robot = self.fleet.robot(options.robot_id)
        if not self.robot.enabled:
            raise ConfigError(f"{self.fleet.source}: robot {self.robot.id!r} is disabled (enabled: false)")
        self._log = log or (lambda message: _log(self.robot.id, message))
        key = fleet_key(self.fleet, allow_dev=options.allow_dev_key)
        robot_keys = RobotKeys.load(self.fleet.auth.robot_keys, key, [self.robot.id])
        # t_ns must grow and lie within the verifier's window of this clock: a replay after a restart is stale
        self.verifier = RobotVerifier(RobotCommand, robot_keys, clock=self.clock.now_ns)
        self.zenoh_path = options.zenoh_path or self.robot.zenoh
        self.zenoh_config = load_config(self.zenoh_path)
        self.driver = make_driver(options.driver, self.robot.base, options.port, self._log)
        self.gate = CommandGate(self.robot, self.verifier, self.driver, options.heading, self._log)
        self.stop = threading.Event()
        self.open_abandoned = False  # a signal came while zenoh was connecting (see run)
        self._wake = threading.Event()
        self._inbox: collections.deque[bytes] = collections.deque(maxlen=INBOX_MAX)
        self._previous_handlers: dict[int, Any] = {}

    # zenoh callbacks (zenoh's threads): hand over only
    def _on_cmd(self, sample) -> None:
        self._inbox.append(sample.payload.to_bytes())
        self._wake.set()

    def _on_mocap(self, sample) -> None:
        self.gate.mocap_payload = sample.payload.to_bytes()

    def _on_signal(self, signum: int, frame: object) -> None:
        self.stop.set()
        self._wake.set()

    def run(self) -> int:
        """Drive until SIGINT / SIGTERM (or `stop` is set); returns the exit code, 0. The wheels are zeroed
        first, and again on the way out, also after an error."""
        rid, fleet = self.robot.id, self.fleet.fleet
        main = threading.current_thread() is threading.main_thread()
        if main:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[sig] = signal.signal(sig, self._on_signal)
        zs: ZenohSession | None = None
        try:
            self.driver.stop()
            zs = self._open_session()
            if zs is None:
                self._log("stopped while connecting to zenoh")
                return 0
            session = zs.session
            session.declare_subscriber(keys.robot_cmd(fleet, rid), self._on_cmd)
            if self.options.heading == "mocap":
                session.declare_subscriber(keys.mocap(fleet), self._on_mocap)
            self._log(
                f"up: fleet {fleet}, driver {self.driver.describe()}, heading {self.options.heading}, "
                f"watchdog {WATCHDOG_S:g} s, zenoh {self.zenoh_path}"
            )
            while not self.stop.is_set():
                self._wake.wait(LOOP_WAIT_S)
                self._wake.clear()
                while self._inbox:
                    self.gate.on_command(self._inbox.popleft(), self.clock.now_ns())
                self.gate.check_watchdog(self.clock.now_ns())
        finally:
            try:
                self.driver.stop()
            except DriverError as exc:
                self._log(f"cannot stop the wheels: {exc}")
            self.driver.close()
            if zs is not None:
                zs.close()
            if main:
                for sig, handler in self._previous_handlers.items():
                    signal.signal(sig, handler)
                self._previous_handlers.clear()
        self._log(f"stopped: {self.gate.summary()}")
        return 0

    def _open_session(self) -> ZenohSession | None:
        """The zenoh session, opened on a helper thread: a robot's client config waits for the router for as
        long as it takes, and zenoh holds the opening thread meanwhile, where a Python signal handler could
        not run. None when `stop` is set first (`open_abandoned`: the helper thread may still be inside
        zenoh, so the caller ends the process without waiting for it)."""
        box: dict[str, Any] = {}
        done = threading.Event()

        def opener() -> None:
            try:
                box["session"] = ZenohSession(self.zenoh_config, handle_signals=False)
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread as it is
                box["error"] = exc
            finally:
                done.set()
                self._wake.set()

        threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
        while not done.is_set():
            if self.stop.is_set():
                self.open_abandoned = True
                return None
            self._wake.wait(0.05)
            self._wake.clear()
        if "error" in box:
            raise box["error"]
        return box["session"]


def run_base(options: BaseOptions) -> int:
    """`meca base`: check everything, open the driver, then drive until SIGINT / SIGTERM."""
    return BaseNode(options).run()
