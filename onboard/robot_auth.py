"""Authentication of what moves a robot and what it reports: robot commands and statuses carry an HMAC-SHA256
under the robot's own key, so only the holder of rX's key (rX's agent, and its base) makes messages that rX's
base obeys and that the ground station counts as rX's.

The MAC covers DOMAIN + the canonical encoding of the message with `mac` empty (onboard.messages: the encoding
the receiver re-creates from what it decoded, so what is authenticated is what it acts on). The domains keep a
command's MAC from passing as a status's and the other way round.

Robot keys (`auth.robot_keys` of the fleet config, onboard.config):
- "derived" (the default): rX's key is HMAC-SHA256(fleet key, KEY_DOMAIN + "rX"). Whoever lacks the fleet key
  can forge nothing; but every holder of the fleet key (every robot: it verifies mission commands with it) can
  make every robot's key, so a compromised robot could still drive another. For simulation and single-host labs.
- a folder: rX's key is the hex file FOLDER/rX.key, a random key of its own (`meca keys robots`). A robot's
  computer then holds only its own robot key (and the fleet key), so it cannot forge another robot; the
  ground station and a simulated plant hold them all.

Receivers (`RobotVerifier`) also check that the message names the robot of its topic, and refuse one that is
not newer than the last accepted one of that robot ((t_ns, seq) must grow): a captured command replayed later moves
nothing. A base that restarts forgets; a replay to it of a command older than its `window_ns` is refused too.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import msgspec

from onboard.errors import ConfigError
from onboard.messages import AuthError, RobotCommand, RobotStatus, canonical, decode, encode

__all__ = [
    "COMMAND_DOMAIN",
    "KEY_DOMAIN",
    "STATUS_DOMAIN",
    "RobotKeys",
    "RobotVerifier",
    "derive_robot_key",
    "robot_mac",
    "sign",
]

KEY_DOMAIN = b"meca.robot-key.v1\n"
COMMAND_DOMAIN = b"meca.RobotCommand.v1\n"
STATUS_DOMAIN = b"meca.RobotStatus.v1\n"
_DOMAINS = {RobotCommand: COMMAND_DOMAIN, RobotStatus: STATUS_DOMAIN}
DERIVED = "derived"


def derive_robot_key(fleet_key: bytes, robot_id: str) -> bytes:
    """rX's key in "derived" mode (module docstring)."""
    return hmac.new(fleet_key, KEY_DOMAIN + robot_id.encode(), hashlib.sha256).digest()


def robot_mac(msg: RobotCommand | RobotStatus, key: bytes) -> str:
    """The MAC (hex) of a command or status: over its domain and its canonical encoding with `mac` empty."""
    bare = msgspec.structs.replace(msg, mac="") if msg.mac else msg
    return hmac.new(key, _DOMAINS[type(msg)] + canonical(bare), hashlib.sha256).hexdigest()


def sign(msg: RobotCommand | RobotStatus, key: bytes) -> bytes:
    """The wire bytes of `msg` with its MAC under `key`. The message is checked as `encode` checks it (once:
    adding a MAC of the right form keeps it valid), and its canonical bytes are what the MAC covers."""
    bare = msgspec.structs.replace(msg, mac="") if msg.mac else msg
    mac = hmac.new(key, _DOMAINS[type(msg)] + encode(bare), hashlib.sha256).hexdigest()
    return canonical(msgspec.structs.replace(bare, mac=mac))


class RobotKeys:
    """The robot keys a process holds: robot id -> key. `for_robot` raises ConfigError for one it lacks."""

    def __init__(self, keys: dict[str, bytes], source: str) -> None:
        self._keys = dict(keys)
        self.source = source

    @classmethod
    def load(cls, setting: str | Path, fleet_key: bytes, robot_ids: Iterable[str]) -> RobotKeys:
        """The keys of `robot_ids` by `auth.robot_keys`: "derived", or a folder of <robot id>.key hex files
        (one that is missing or not a valid key raises ConfigError naming it)."""
        from onboard.config import _parse_key, check_private

        ids = list(robot_ids)
        if str(setting) == DERIVED:
            return cls({r: derive_robot_key(fleet_key, r) for r in ids}, "derived from the fleet key")
        folder = Path(setting)
        out = {}
        for r in ids:
            path = folder / f"{r}.key"
            try:
                text = path.read_text(encoding="utf-8")
            except OSError as exc:
                raise ConfigError(f"robot key of {r}: cannot read {path}: {exc.strerror or exc}") from None
            out[r] = _parse_key(text, str(path))  # a ConfigError naming the file when it is no valid key
            check_private(path, out[r], str(path))
        return cls(out, f"files in {folder}")

    def for_robot(self, robot_id: str) -> bytes:
        try:
            return self._keys[robot_id]
        except KeyError:
            raise ConfigError(f"no robot key for {robot_id!r} ({self.source})") from None

    def __contains__(self, robot_id: object) -> bool:
        return robot_id in self._keys


class RobotVerifier:
    """A receiver of robot commands or statuses (a base, the plant, the ground station): decodes a payload and
    accepts it only if its MAC is right under the key of the robot it names, it names `robot_id` (the topic's
    robot, when given), and its t_ns is above the last accepted one of that robot and no more than window_ns
    behind clock() (a replay to a receiver that restarted). Rejections raise AuthError with reason bad_mac,
    unsigned, unknown_robot, wrong_robot, replayed or stale; a malformed payload raises WireError as `decode`
    does. Thread-safe."""

    def __init__(
        self,
        cls: type[RobotCommand] | type[RobotStatus],
        keys: RobotKeys,
        window_ns: int = 2_000_000_000,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.cls, self.keys, self.window_ns, self._clock = cls, keys, int(window_ns), clock
        self._last: dict[str, tuple[int, int]] = {}
        self._lock = threading.Lock()

    def verify(self, payload: bytes, robot_id: str | None = None) -> RobotCommand | RobotStatus:
        return self.check(decode(self.cls, payload), robot_id)

    def check(
        self, msg: RobotCommand | RobotStatus, robot_id: str | None = None
    ) -> RobotCommand | RobotStatus:
        """`verify` of a message the caller decoded already (with `decode`, as `verify` does)."""
        name = self.cls.__name__
        if robot_id is not None and msg.robot_id != robot_id:
            raise AuthError("wrong_robot", f"{name} of {msg.robot_id!r} on {robot_id!r}'s topic")
        if msg.robot_id not in self.keys:
            raise AuthError("unknown_robot", f"{name} of {msg.robot_id!r}: no key for that robot")
        if not msg.mac:
            raise AuthError("unsigned", f"{name} seq {msg.seq} of {msg.robot_id}: no MAC")
        if not hmac.compare_digest(robot_mac(msg, self.keys.for_robot(msg.robot_id)), msg.mac):
            raise AuthError("bad_mac", f"{name} seq {msg.seq} of {msg.robot_id}: bad MAC (forged or altered)")
        stamp = (msg.t_ns, msg.seq)  # the seq orders two messages of one clock reading
        with self._lock:
            last = self._last.get(msg.robot_id)
            if last is not None and stamp <= last:
                raise AuthError("replayed", f"{name} of {msg.robot_id}: (t_ns, seq) {stamp} not above {last}")
            if msg.t_ns < int(self._clock()) - self.window_ns:
                raise AuthError(
                    "stale", f"{name} of {msg.robot_id}: t_ns {msg.t_ns} is older than the window"
                )
            self._last[msg.robot_id] = stamp
        return msg
