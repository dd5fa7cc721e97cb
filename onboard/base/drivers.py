"""Base drivers: what `meca base` calls to move a robot's wheels.

Every driver has the same three calls, made from one thread:

    set_velocity(vx, vy, wz)   body-frame velocity [m/s] and turn rate [rad/s] to hold until the next call
    stop()                     zero wheel speeds now
    close()                    zero wheel speeds and release the hardware (idempotent)

`sim`: no hardware. For the simulated plant path, where the plant (`meca sim plant`) executes the commands
itself: the driver keeps the calls it was asked (the newest RECORD_CALLS) and logs them, at most one velocity
line a second and every change between moving and stopped.

`serial`: a reference driver for a generic omnidirectional base with 3 or 4 omni wheels behind a wheel
controller on a serial port (robot_types.<type>.base of the fleet file, onboard.config.BaseConfig). It turns
the velocity into wheel speeds (onboard.base.kinematics) and writes ASCII lines, 8N1, no flow control:

    W <w1> <w2> <w3>[ <w4>]\\n   wheel speeds [rad/s], in the order of wheel_angles_deg, 3 decimals
                                 (e.g. "W -15.000 7.500 7.500")
    S\\n                          stop: every wheel to zero

It reads nothing (input from the controller is discarded). A controller should stop its wheels when no line
has come for a while (e.g. 0.5 s): `meca base` writes a W line for every command (10 Hz) while moving.
The port is opened with os.open and termios (standard library: pyserial is not a dependency of the onboard
install), raw mode at the configured baud rate.
"""

from __future__ import annotations

import collections
import errno
import os
import select
import sys
import termios
import time
from collections.abc import Callable
from typing import Protocol

from onboard.base.kinematics import wheel_speeds
from onboard.config import BaseConfig
from onboard.errors import MecaError

DRIVERS = ("sim", "serial")
RECORD_CALLS = 1000  # calls the sim driver keeps
WRITE_TIMEOUT_S = 0.05  # longest wait for room in the port's output buffer before a line counts as lost
LOG_PERIOD_NS = 1_000_000_000


class DriverError(MecaError):
    """The base's hardware cannot be opened or written; the message names the port."""


class Driver(Protocol):
    name: str

    def set_velocity(self, vx: float, vy: float, wz: float) -> None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...

    def describe(self) -> str: ...


def _log_stderr(message: str) -> None:
    sys.stderr.write(f"{message}\n")
    sys.stderr.flush()


class SimDriver:
    """No hardware: records and logs what it is asked (module docstring)."""

    name = "sim"

    def __init__(self, log: Callable[[str], None] = _log_stderr) -> None:
        self.calls: collections.deque[tuple[int, str, tuple[float, ...]]] = collections.deque(
            maxlen=RECORD_CALLS
        )  # (monotonic ns, "velocity" | "stop" | "close", arguments)
        self.closed = False
        self._log = log
        self._moving = False
        self._logged_ns: int | None = None

    def set_velocity(self, vx: float, vy: float, wz: float) -> None:
        now = time.monotonic_ns()
        self.calls.append((now, "velocity", (vx, vy, wz)))
        if not self._moving or self._logged_ns is None or now - self._logged_ns >= LOG_PERIOD_NS:
            self._logged_ns = now
            self._log(f"sim driver: velocity ({vx:.3f}, {vy:.3f}) m/s, {wz:.3f} rad/s")
        self._moving = True

    def stop(self) -> None:
        self.calls.append((time.monotonic_ns(), "stop", ()))
        if self._moving:
            self._log("sim driver: stop")
        self._moving = False

    def close(self) -> None:
        if not self.closed:
            self.calls.append((time.monotonic_ns(), "close", ()))
            self.closed = True

    def describe(self) -> str:
        return "sim (no hardware: the simulated plant executes the commands)"


class SerialDriver:
    """A wheel controller on a serial port, ASCII line protocol (module docstring)."""

    name = "serial"

    def __init__(self, base: BaseConfig, port: str | None = None) -> None:
        self.base = base
        self.port = port or base.port
        self.lines_lost = 0
        self.scaled = 0  # motions the wheel-speed cap slowed
        self._fd: int | None = None
        self._fd = _open_tty(self.port, base.baud)

    def set_velocity(self, vx: float, vy: float, wz: float) -> None:
        cmd = wheel_speeds(self.base, vx, vy, wz)
        if cmd.scale < 1.0:
            self.scaled += 1
        # round, then + 0.0: no "-0.000" for a wheel at rest
        self._write("W " + " ".join(f"{round(w, 3) + 0.0:.3f}" for w in cmd.speeds_radps) + "\n")

    def stop(self) -> None:
        self._write("S\n")

    def close(self) -> None:
        if self._fd is None:
            return
        try:
            self._write("S\n")
            termios.tcdrain(self._fd)
        except (DriverError, OSError, termios.error):
            pass  # closing anyway: the controller's own timeout stops the wheels
        finally:
            os.close(self._fd)
            self._fd = None

    def describe(self) -> str:
        angles = ", ".join(f"{a:g}" for a in self.base.wheel_angles_deg)
        return (
            f"serial {self.port} at {self.base.baud} baud, {len(self.base.wheel_angles_deg)} wheels at "
            f"[{angles}] deg, r {self.base.wheel_radius_m:g} m, L {self.base.centre_distance_m:g} m, "
            f"cap {self.base.max_wheel_speed_radps:g} rad/s"
        )

    def _write(self, line: str) -> None:
        if self._fd is None:
            raise DriverError(f"serial port {self.port}: closed")
        data = line.encode("ascii")
        deadline = time.monotonic() + WRITE_TIMEOUT_S
        try:
            termios.tcflush(self._fd, termios.TCIFLUSH)  # discard what the controller sent
            while data:
                try:
                    data = data[os.write(self._fd, data) :]
                except BlockingIOError:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.lines_lost += 1  # a full buffer: this line is lost, the next one replaces it
                        return
                    select.select([], [self._fd], [], left)
        except (OSError, termios.error) as exc:
            why = exc.strerror if isinstance(exc, OSError) else exc.args[-1]
            raise DriverError(f"serial port {self.port}: write failed: {why}") from None


def _open_tty(port: str, baud: int) -> int:
    """The port opened read-write, non-blocking, raw 8N1 at `baud`, without becoming the controlling tty.
    DriverError naming the port when it cannot be opened or is no terminal."""
    try:
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        raise DriverError(f"cannot open serial port {port}: {exc.strerror or exc}") from None
    try:
        attrs = termios.tcgetattr(fd)
        speed = getattr(termios, f"B{baud}")
        attrs[0] = 0  # iflag: no input processing, no software flow control
        attrs[1] = 0  # oflag: no output processing (no \n -> \r\n)
        attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL  # 8 data bits, no parity, 1 stop bit
        attrs[3] = 0  # lflag: no echo, not canonical, no signals
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except termios.error as exc:
        os.close(fd)
        why = exc.args[-1] if exc.args else exc
        if exc.args and exc.args[0] == errno.ENOTTY:
            why = "not a terminal (a serial port)"
        raise DriverError(f"cannot open serial port {port}: {why}") from None
    return fd


def make_driver(name: str, base: BaseConfig, port: str | None = None, log=_log_stderr) -> Driver:
    """The driver `name` (one of DRIVERS) for a robot whose type has `base`; `port` overrides base.port."""
    if name == "sim":
        return SimDriver(log)
    if name == "serial":
        return SerialDriver(base, port)
    raise DriverError(f"unknown driver {name!r} (expected one of {', '.join(DRIVERS)})")
