"""`meca base`: the serial driver's wheel speeds read back from a real pseudo-terminal, the base's `base:`
config, the command gate (authentication, modes, watchdog, heading) and `meca base` as a real process fed by
real signed RobotCommands over zenoh on 127.0.0.1 (scouting off), driving a pty."""

from __future__ import annotations

import json
import math
import os
import secrets
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from onboard import keys
from onboard.base import commands as base_commands
from onboard.base.drivers import DRIVERS, DriverError, SerialDriver, SimDriver
from onboard.base.kinematics import body_velocity, wheel_speeds
from onboard.base.node import HEADINGS, WATCHDOG_S, CommandGate
from onboard.bench_onboard import agent_zenoh_config
from onboard.config import BaseConfig, load_fleet
from onboard.errors import ConfigError
from onboard.messages import MocapBody, MocapFrame, RobotCommand, encode
from onboard.robot_auth import RobotKeys, RobotVerifier, derive_robot_key, sign
from tests.conftest import REPO_ROOT, free_port, wait_until

FLEET_FILE = REPO_ROOT / "deploy" / "fleet.yaml"  # fleet demo, robots r1..r6, robot_keys derived
FLEET = "demo"
KEY_HEX = secrets.token_hex(32)
KEY = bytes.fromhex(KEY_HEX)
THREE = BaseConfig(wheel_angles_deg=(90.0, 210.0, 330.0), wheel_radius_m=0.02, centre_distance_m=0.04)
FOUR = BaseConfig(wheel_angles_deg=(0.0, 90.0, 180.0, 270.0), wheel_radius_m=0.025, centre_distance_m=0.1)


# --- A real pseudo-terminal: the test holds the controller's end ----------------------------------------------


class Pty:
    """A pseudo-terminal: `path` is the port a driver opens, `lines()` what it wrote, read at the master.
    The test keeps the slave end open too, so the master never reads EIO when a driver closes its end."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        self._buffer = b""

    def read_line(self, timeout_s: float) -> tuple[float, str] | None:
        """(monotonic s when read, the line without its newline), or None when none came within timeout_s."""
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.master], [], [], left)[0]:
                return None
            self._buffer += os.read(self.master, 4096)
        line, _, self._buffer = self._buffer.partition(b"\n")
        return time.monotonic(), line.decode("ascii")

    def lines(self, timeout_s: float = 0.2) -> list[str]:
        out = []
        while (got := self.read_line(timeout_s)) is not None:
            out.append(got[1])
        return out

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def pty() -> Iterator[Pty]:
    p = Pty()
    yield p
    p.close()


def speeds(line: str) -> list[float]:
    word, *values = line.split()
    assert word == "W", line
    return [float(v) for v in values]


# --- Kinematics and the serial driver --------------------------------------------------------------------------


def test_three_wheel_speeds_read_back_from_a_pty_match_the_inverse_kinematics(pty: Pty):
    driver = SerialDriver(THREE, pty.path)
    # vx 0.3 m/s: wheel at 90 deg -sin(90) * 0.3 / 0.02 = -15, at 210 and 330 deg +0.5 * 0.3 / 0.02 = 7.5
    driver.set_velocity(0.3, 0.0, 0.0)
    # vy 0.2 m/s, wz 1 rad/s: (cos(a) * 0.2 + 0.04 * 1) / 0.02 = 2, -6.660, 10.660
    driver.set_velocity(0.0, 0.2, 1.0)
    driver.stop()
    driver.close()
    lines = pty.lines()
    assert lines[0] == "W -15.000 7.500 7.500"
    assert speeds(lines[1]) == pytest.approx([2.0, -6.660, 10.660], abs=1e-3)
    assert lines[2:] == ["S", "S"]  # stop, then close stops the wheels too


def test_four_wheel_speeds_read_back_from_a_pty_match_the_inverse_kinematics(pty: Pty):
    driver = SerialDriver(FOUR, pty.path)
    # wheels at 0, 90, 180, 270 deg, r 0.025 m, L 0.1 m; vx 0.25, vy 0.5 m/s, wz 1 rad/s:
    # (-sin(a) 0.25 + cos(a) 0.5 + 0.1) / 0.025 = 24, -6, -16, 14
    driver.set_velocity(0.25, 0.5, 1.0)
    driver.set_velocity(0.0, 0.0, 0.0)
    driver.close()
    assert pty.lines() == ["W 24.000 -6.000 -16.000 14.000", "W 0.000 0.000 0.000 0.000", "S"]


def test_a_motion_beyond_the_wheel_cap_is_slowed_as_a_whole(pty: Pty):
    capped = BaseConfig(
        wheel_angles_deg=THREE.wheel_angles_deg, wheel_radius_m=0.02, max_wheel_speed_radps=10.0
    )
    cmd = wheel_speeds(capped, 0.3, 0.0, 0.0)  # uncapped -15, 7.5, 7.5
    assert cmd.scale == pytest.approx(10.0 / 15.0)
    assert cmd.speeds_radps == pytest.approx((-10.0, 5.0, 5.0))
    driver = SerialDriver(capped, pty.path)
    driver.set_velocity(0.3, 0.0, 0.0)
    assert pty.lines() == ["W -10.000 5.000 5.000"] and driver.scaled == 1
    driver.close()


def test_body_velocity_rotates_a_world_velocity_by_minus_the_heading():
    assert body_velocity(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, -1.0))  # facing +y: world x is body -y
    assert body_velocity(0.3, 0.4, 0.0) == (0.3, 0.4)


def test_a_port_that_cannot_be_opened_or_is_no_terminal_is_named(tmp_path: Path):
    with pytest.raises(DriverError, match=f"cannot open serial port {tmp_path}/ttyX: No such file"):
        SerialDriver(THREE, str(tmp_path / "ttyX"))
    with pytest.raises(DriverError, match="cannot open serial port /dev/null: not a terminal"):
        SerialDriver(THREE, "/dev/null")


def test_the_cli_choices_are_the_drivers_and_headings():
    assert base_commands.DRIVER_CHOICES == DRIVERS
    assert base_commands.HEADING_CHOICES == HEADINGS


# --- The `base:` block of a robot type ------------------------------------------------------------------------


def _fleet_with(tmp_path: Path, base: dict | None) -> Path:
    data = yaml.safe_load(FLEET_FILE.read_text())
    if base is not None:
        data["robot_types"]["omni_base"]["base"] = base
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_robot_types_base_block_is_read_with_defaults(tmp_path: Path):
    assert load_fleet(FLEET_FILE).robot("r1").base == BaseConfig()  # none given: the defaults
    fleet = load_fleet(_fleet_with(tmp_path, {"wheel_angles_deg": [45, 135, 225, 315], "baud": 57600}))
    base = fleet.robot("r3").base
    assert base.wheel_angles_deg == (45.0, 135.0, 225.0, 315.0) and base.baud == 57600
    assert base.wheel_radius_m == BaseConfig().wheel_radius_m and base.port == "/dev/ttyUSB0"
    lab = load_fleet(REPO_ROOT / "deploy" / "fleet-lab.yaml")
    assert len(lab.robot("r1").base.wheel_angles_deg) == 3


@pytest.mark.parametrize(
    ("base", "message"),
    [
        ({"wheel_angles_deg": [0, 90, 180, 270, 45]}, "wheel_angles_deg: expected 3 or 4 wheels, got 5"),
        ({"wheel_angles_deg": [0, 120]}, "wheel_angles_deg: expected a list of at least 3 entries"),
        (
            {"wheel_angles_deg": [30, 390, 30]},
            "wheel_angles_deg[1]: expected a number in [-360, 360], got 390",
        ),
        ({"wheel_angles_deg": [0, 360, 0]}, "cannot make every motion"),
        ({"baud": 12345}, "base.baud: expected one of 9600, 19200"),
        ({"wheel_radius_m": 0}, "base.wheel_radius_m: expected a number in (0, 0.5]"),
        ({"wheels": 3}, "base.wheels: unknown key"),
    ],
)
def test_a_bad_base_block_is_one_error_naming_its_key(tmp_path: Path, base: dict, message: str):
    with pytest.raises(ConfigError, match=r"robot_types\.omni_base\.base") as exc:
        load_fleet(_fleet_with(tmp_path, base))
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


# --- The command gate: authentication, modes, watchdog, heading (no transport) ------------------------------


T0 = 1_700_000_000_000_000_000
MS = 1_000_000


class Gate:
    """A CommandGate of r1 over a SimDriver, with the verifier's clock at `now`."""

    def __init__(self, heading: str = "none") -> None:
        self.now = T0
        robot_keys = RobotKeys.load("derived", KEY, ["r1"])
        verifier = RobotVerifier(RobotCommand, robot_keys, clock=lambda: self.now)
        self.logs: list[str] = []
        self.driver = SimDriver(self.logs.append)
        robot = load_fleet(FLEET_FILE).robot("r1")
        self.gate = CommandGate(robot, verifier, self.driver, heading, self.logs.append)
        self.seq = 0

    def send(self, v=(0.3, 0.0), mode="run", key=None, robot="r1", dt_ms: int = 100) -> None:
        self.now += dt_ms * MS
        self.seq += 1
        cmd = RobotCommand(self.seq, self.now, robot, 1 if mode == "run" else 0, v, mode)
        self.gate.on_command(sign(cmd, derive_robot_key(KEY, "r1") if key is None else key), self.now)

    def calls(self) -> list[tuple[str, tuple[float, ...]]]:
        return [(kind, args) for _, kind, args in self.driver.calls]


def test_authentic_commands_are_obeyed_and_forged_foreign_and_replayed_ones_are_not():
    g = Gate()
    g.send((0.3, 0.1))
    assert g.calls() == [("velocity", (0.3, 0.1, 0.0))]
    g.send((-0.5, 0.0), key=derive_robot_key(KEY, "r2"))  # r2's key on r1's command
    g.send((-0.5, 0.0), key=derive_robot_key(bytes(32), "r1"))  # a key made without the fleet key
    g.send((-0.5, 0.0), robot="r2", key=derive_robot_key(KEY, "r2"))  # r2's command on r1's topic
    g.send((-0.5, 0.0), key=b"")  # a MAC under an empty key
    unsigned = RobotCommand(99, g.now + MS, "r1", 1, (-0.5, 0.0), "run")
    g.gate.on_command(encode(unsigned), g.now)
    g.gate.on_command(b'{"v": 1, "seq": "x"}', g.now)
    assert g.calls() == [("velocity", (0.3, 0.1, 0.0))]  # nothing of them moved the base
    assert g.gate.rejected_by["bad_mac"] == 3 and g.gate.rejected_by["wrong_robot"] == 1
    assert g.gate.rejected_by["unsigned"] == 1 and g.gate.rejected_by["malformed"] == 1
    # the first command again: replayed, not obeyed
    replay = sign(RobotCommand(1, T0 + 100 * MS, "r1", 1, (0.3, 0.1), "run"), derive_robot_key(KEY, "r1"))
    g.gate.on_command(replay, g.now)
    assert g.gate.rejected_by["replayed"] == 1 and len(g.calls()) == 1
    # seven rejections within a second: one log line
    assert sum("command rejected" in line for line in g.logs) == 1, g.logs


def test_hold_stop_and_estop_zero_the_wheels_at_once_and_run_moves_them_again():
    g = Gate()
    for mode in ("hold", "stop", "estop"):
        g.send((0.3, 0.0))
        g.send((0.3, 0.0), mode=mode)  # its velocity is ignored: zero wheels
        assert g.calls()[-2:] == [("velocity", (0.3, 0.0, 0.0)), ("stop", ())], mode
        assert not g.gate.moving


def test_a_setpoint_above_the_robots_max_speed_is_slowed_to_it():
    g = Gate()
    g.send((3.0, 4.0))  # 5 m/s; r1's max_speed_mps is 1
    ((kind, (vx, vy, wz)),) = g.calls()
    assert (vx, vy, wz) == pytest.approx((0.6, 0.8, 0.0)) and g.gate.counts["slowed"] == 1


def test_the_watchdog_zeroes_the_wheels_0_3_s_after_the_last_authentic_command():
    g = Gate()
    g.send((0.3, 0.0))
    last = g.now
    g.gate.check_watchdog(last + round(WATCHDOG_S * 1e9))  # exactly 0.3 s: still moving
    assert g.gate.moving and g.calls()[-1][0] == "velocity"
    g.send((-0.5, 0.0), key=derive_robot_key(bytes(32), "r1"), dt_ms=200)  # a forgery does not feed it
    g.gate.check_watchdog(last + round(WATCHDOG_S * 1e9) + MS)
    assert not g.gate.moving and g.calls()[-1] == ("stop", ())
    assert g.gate.counts["watchdog_stops"] == 1
    g.gate.check_watchdog(last + 2 * round(WATCHDOG_S * 1e9))  # stopped already: no second stop
    assert g.gate.counts["watchdog_stops"] == 1
    g.send((0.2, 0.0))  # an authentic command moves it again
    assert g.calls()[-1] == ("velocity", (0.2, 0.0, 0.0))


def _frame(t_ns: int, yaw: float | None, valid: bool = True) -> bytes:
    body = MocapBody("r1", "robot", (0.0, 0.0), None, valid, yaw)
    return encode(MocapFrame(1, t_ns, (body,)))


def test_heading_mocap_turns_the_command_into_the_body_frame_and_stops_without_a_fresh_yaw():
    g = Gate("mocap")
    g.send((0.3, 0.0))  # no frame yet
    assert g.calls() == [("stop", ())] and g.gate.counts["no_heading"] == 1
    g.gate.mocap_payload = _frame(g.now + 50 * MS, math.pi / 2)
    g.send((0.3, 0.0))
    kind, (vx, vy, wz) = g.calls()[-1]
    # facing +y: world +x is the body's -y; wz turns it back towards yaw 0 at the cap of 1 rad/s
    assert kind == "velocity" and (vx, vy, wz) == pytest.approx((0.0, -0.3, -1.0))
    g.gate.mocap_payload = _frame(g.now, 0.1)
    g.send((0.3, 0.0), dt_ms=400)  # the frame is 0.4 s old now
    assert g.calls()[-1] == ("stop", ())
    g.gate.mocap_payload = _frame(g.now, None)  # the source gives no yaw
    g.send((0.3, 0.0), dt_ms=10)
    g.gate.mocap_payload = _frame(g.now, 0.1, valid=False)  # body lost
    g.send((0.3, 0.0), dt_ms=10)
    assert [k for k, _ in g.calls()[-2:]] == ["stop", "stop"] and g.gate.counts["no_heading"] == 4


@pytest.mark.skipif(
    "frame" not in RobotCommand.__struct_fields__, reason="RobotCommand has no frame field in this checkout"
)
def test_a_body_frame_command_goes_to_the_driver_as_it_is_also_with_heading_mocap():
    g = Gate("mocap")
    g.gate.mocap_payload = _frame(g.now + 100 * MS, math.pi / 2)
    g.now += 100 * MS
    g.seq += 1
    cmd = RobotCommand(g.seq, g.now, "r1", 1, (0.3, 0.0), "run", frame="body")
    g.gate.on_command(sign(cmd, derive_robot_key(KEY, "r1")), g.now)
    assert g.calls() == [("velocity", (0.3, 0.0, 0.0))]  # not turned again, no heading hold


# --- `meca base` as a real process ----------------------------------------------------------------------------


def _env() -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if k not in ("MECA_FLEET_KEY", "MECA_TIME_SCALE", "MECA_EPOCH_NS")
    }
    env["MECA_FLEET_KEY"] = KEY_HEX
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    return env


def _meca(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "onboard", *args],
        cwd=REPO_ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_a_port_that_cannot_be_opened_gives_one_line_naming_it_and_exit_code_2(tmp_path: Path):
    port = str(tmp_path / "ttyUSB9")
    result = _meca("base", "--robot", "r1", "--driver", "serial", "--fleet", str(FLEET_FILE), "--port", port)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        f"meca: error: cannot open serial port {port}: No such file or directory"
    ]
    assert result.stdout == ""


def _start_base(tmp_path: Path, zenoh_config: str, *args: str) -> tuple[subprocess.Popen, Path]:
    config = tmp_path / "base.json5"
    config.write_text(zenoh_config)
    log = tmp_path / "base.log"
    argv = [sys.executable, "-m", "onboard", "base", "--robot", "r1", "--fleet", str(FLEET_FILE)]
    argv += ["--zenoh", str(config), *args]
    with open(log, "w") as out:
        proc = subprocess.Popen(argv, cwd=REPO_ROOT, env=_env(), stdout=out, stderr=out)
    return proc, log


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_meca_base_drives_a_pty_from_signed_commands_over_zenoh(tmp_path: Path, pty: Pty, zenoh_factory):
    port = free_port()
    session = zenoh_factory(listen_port=port)
    proc, log = _start_base(tmp_path, agent_zenoh_config(port), "--driver", "serial", "--port", pty.path)
    try:
        assert pty.read_line(30.0)[1] == "S"  # the wheels are zeroed at start
        pub = session.declare_publisher(keys.robot_cmd(FLEET, "r1"))
        r1_key, seq = derive_robot_key(KEY, "r1"), 0

        def put(v, mode="run", key=r1_key, robot="r1") -> None:
            nonlocal seq
            seq += 1
            pub.put(sign(RobotCommand(seq, time.time_ns(), robot, 1, v, mode), key))

        # as an agent does: 10 Hz until the base hears us (its subscription reaches this peer)
        def heard() -> bool:
            put((0.3, 0.0))
            return pty.read_line(0.1) is not None

        assert wait_until(heard, timeout_s=30.0, interval_s=0.0), log.read_text()
        for _ in range(3):
            put((0.3, 0.0))
            assert pty.read_line(1.0)[1] == "W -15.000 7.500 7.500"  # r1's type: the default base
            time.sleep(0.1)
        # forged (r2's key; a key not made from the fleet key) and foreign (r2's command): not obeyed
        for _ in range(5):
            put((-0.3, 0.0), key=derive_robot_key(KEY, "r2"))
            put((-0.3, 0.0), key=derive_robot_key(bytes(32), "r1"))
            put((-0.3, 0.0), key=derive_robot_key(KEY, "r2"), robot="r2")
            time.sleep(0.05)
        # ... nor do they feed the watchdog: 0.3 s after the last authentic command the wheels stop
        got = []
        while (line := pty.read_line(2.0)) is not None and line[1] != "S":
            got.append(line[1])
        # nothing but the watchdog's stop (and at most one authentic line the reads above had not taken)
        assert line is not None and len(got) <= 1 and set(got) <= {"W -15.000 7.500 7.500"}, got
        put((0.0, 0.3))
        assert speeds(pty.read_line(1.0)[1]) == pytest.approx([0.0, -12.990, 12.990], abs=1e-3)
        put((0.0, 0.3), mode="hold")
        assert pty.read_line(1.0)[1] == "S"  # hold: zero at once

        # the watchdog, timed: the S line follows the last command by 0.3 s (plus delivery and the loop's 10 ms)
        for i in range(3):
            if i:
                time.sleep(0.1)
            put((0.3, 0.0))
            last_put = time.monotonic()
        lines = []
        while (line := pty.read_line(2.0)) is not None:
            lines.append(line)
            if line[1] == "S":
                break
        assert [text for _, text in lines] == ["W -15.000 7.500 7.500"] * 3 + ["S"], lines
        after = lines[-1][0] - last_put  # the base received the command a little after it was put
        print(f"watchdog: wheels stopped {after * 1e3:.0f} ms after the last command was put")
        assert WATCHDOG_S - 0.02 <= after <= WATCHDOG_S + 0.25, after
    finally:
        rc = _stop(proc)
    text = log.read_text()
    assert rc == 0, text
    assert pty.lines() == ["S", "S"], text  # SIGTERM: stop(), then close() stops again
    assert "rejected: bad_mac 10, wrong_robot 5" in text, text
    assert "watchdog stops 2" in text, text
    assert sum("command rejected" in line for line in text.splitlines()) <= 2, text  # at most one a second


def test_sigint_while_zenoh_is_still_connecting_stops_closes_and_exits_0(tmp_path: Path, pty: Pty):
    # a client that waits for a router that is not there, as a robot that booted before the ground station
    client = json.dumps(
        {
            "mode": "client",
            "connect": {
                "endpoints": [f"tcp/127.0.0.1:{free_port()}"],
                "timeout_ms": -1,
                "exit_on_failure": False,
            },
            "scouting": {"multicast": {"enabled": False}},
        }
    )
    proc, log = _start_base(tmp_path, client, "--driver", "serial", "--port", pty.path)
    try:
        assert pty.read_line(30.0)[1] == "S", log.read_text()  # up to the session's opening
        time.sleep(0.5)
        assert proc.poll() is None, log.read_text()
        t0 = time.monotonic()
        rc = _stop(proc, signal.SIGINT)
        took = time.monotonic() - t0
    finally:
        _stop(proc)
    assert rc == 0, log.read_text()
    assert took < 5.0, took
    assert pty.lines() == ["S", "S"]
    assert "stopped while connecting to zenoh" in log.read_text()


def test_the_sim_driver_process_logs_what_it_is_asked(tmp_path: Path, zenoh_factory):
    port = free_port()
    session = zenoh_factory(listen_port=port)
    proc, log = _start_base(tmp_path, agent_zenoh_config(port), "--driver", "sim")
    try:
        pub = session.declare_publisher(keys.robot_cmd(FLEET, "r1"))
        r1_key, seq = derive_robot_key(KEY, "r1"), [0]

        def moved() -> bool:
            seq[0] += 1
            pub.put(sign(RobotCommand(seq[0], time.time_ns(), "r1", 1, (0.25, -0.5), "run"), r1_key))
            return "sim driver: velocity (0.250, -0.500) m/s, 0.000 rad/s" in log.read_text()

        assert wait_until(moved, timeout_s=30.0, interval_s=0.1), log.read_text()
        assert wait_until(lambda: "watchdog" in log.read_text(), timeout_s=5.0), log.read_text()
    finally:
        rc = _stop(proc)
    text = log.read_text()
    assert rc == 0, text
    assert "driver sim (no hardware: the simulated plant executes the commands)" in text
    assert "sim driver: stop" in text
