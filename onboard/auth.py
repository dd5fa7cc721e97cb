"""Mission authentication over the encoded bytes: HMAC-SHA256 under the fleet key, replay window, fleet binding.

Mission commands travel in a `SignedMission` envelope, `{"mac": hex, "payload": {...}, "v": 1}`, where mac is
HMAC-SHA256 with the fleet key over MAC_DOMAIN + the canonical encoding of the payload (onboard.messages'
encoding of the decoded command, so what is authenticated is exactly what the receiver acts on).
"""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from collections.abc import Callable, Mapping

from onboard.config import KEY_MIN_BYTES
from onboard.errors import ConfigError
from onboard.keys import KeyExprError, check_id
from onboard.messages import AuthError, MissionCommand, SignedMission, WireError, canonical, decode, encode

__all__ = ["MAC_DOMAIN", "MissionSigner", "MissionVerifier", "mission_mac", "sign_mission"]

MAC_DOMAIN = b"meca.MissionCommand.v1\n"  # domain separation: a MAC over a mission can't be reused elsewhere


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, (bytes, bytearray)):
        raise ConfigError(f"fleet key must be bytes, got {type(key).__name__}")
    if len(key) < KEY_MIN_BYTES:
        raise ConfigError(f"fleet key is {len(key)} bytes, need at least {KEY_MIN_BYTES}")
    return bytes(key)


def _id(name: str, value: str) -> str:
    try:
        return check_id(value, name)
    except KeyExprError as exc:
        raise WireError("malformed", str(exc)) from None


def mission_mac(cmd: MissionCommand, key: bytes) -> str:
    """HMAC-SHA256 (hex) of a mission command with the fleet key, over MAC_DOMAIN + its canonical encoding."""
    return hmac.new(_check_key(key), MAC_DOMAIN + canonical(cmd), hashlib.sha256).hexdigest()


def sign_mission(cmd: MissionCommand, key: bytes) -> bytes:
    """The wire bytes of `cmd` in a SignedMission envelope."""
    return encode(SignedMission(cmd, mission_mac(cmd, key)))


class MissionSigner:
    """Mission control's side: builds, numbers and signs commands.

    seq is max(last + 1, clock()) so it keeps growing across restarts of mission control (agents remember the
    last seq per sender). clock() returns wall time [ns]: pass the process's clock object's method.

    An agent refuses a command whose seq is not above the last it accepted from the sender (a replay), so one
    sender's commands must go out in the order they were signed: a heartbeat signed after a start on another
    thread but sent before it would make the agent drop the start. `publish` signs and sends under one lock;
    `sign` alone is for a sender that sends from one thread.
    """

    def __init__(
        self, key: bytes, fleet: str, sender: str = "ground", clock: Callable[[], int] = time.time_ns
    ) -> None:
        self._key = _check_key(key)
        self.fleet = _id("fleet", fleet)
        self.sender = _id("sender", sender)
        self._clock = clock
        self._last_seq = -1
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()  # held from signing to sending (`publish`)

    def command(
        self, kind: str, mission_id: str, params: Mapping[str, int | float | str] | None = None
    ) -> MissionCommand:
        with self._lock:
            now = int(self._clock())
            self._last_seq = max(self._last_seq + 1, now)
            seq = self._last_seq
        return MissionCommand(seq, now, kind, mission_id, self.fleet, self.sender, dict(params or {}))

    def sign(
        self, kind: str, mission_id: str, params: Mapping[str, int | float | str] | None = None
    ) -> bytes:
        """Wire bytes of a new signed command."""
        return sign_mission(self.command(kind, mission_id, params), self._key)

    def publish(
        self,
        put: Callable[[bytes], object],
        kind: str,
        mission_id: str,
        params: Mapping[str, int | float | str] | None = None,
    ) -> bytes:
        """Sign a new command and hand its bytes to `put` (a zenoh publisher's or session's put) before any
        other thread can sign one: the signer's commands leave in seq order. Returns the bytes."""
        with self._send_lock:
            payload = self.sign(kind, mission_id, params)
            put(payload)
        return payload


class MissionVerifier:
    """An agent's side: decodes a SignedMission payload and accepts it only if authentic and fresh.

    Rejections raise AuthError with reason bad_mac (forged or altered), wrong_fleet (fleet given and differs),
    replayed (seq not above the last accepted seq of that sender), stale / future (t_ns more than window_ns
    [ns] before / after clock() [ns, wall time]), before_start (t_ns before not_before_ns: signed before this
    verifier's process started, so a command captured earlier cannot be replayed to a restarted agent, which
    has forgotten the senders' seqs; e-stops are exempt, a replayed one can only stop the robot); malformed
    payloads raise WireError as `decode` does. Only an accepted command updates the per-sender seq.
    An authentic e-stop is accepted whatever its t_ns and seq (it can only stop robots), and with `estop_key`
    also when signed with that key, which authorizes nothing but e-stops (docs/security.md).
    Thread-safe. The window is also the clock skew tolerated between signer and verifier (docs/deploy.md).
    """

    def __init__(
        self,
        key: bytes,
        window_ns: int = 2_000_000_000,
        clock: Callable[[], int] = time.time_ns,
        *,
        fleet: str | None = None,
        not_before_ns: int | None = None,
        estop_key: bytes | None = None,
    ) -> None:
        self._key = _check_key(key)
        self._estop_key = None if estop_key is None else _check_key(estop_key)
        if window_ns <= 0:
            raise ConfigError(f"mission time window must be positive, got {window_ns} ns")
        self.window_ns = int(window_ns)
        self._clock = clock
        self.fleet = None if fleet is None else _id("fleet", fleet)
        self._last_seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self.not_before_ns = not_before_ns

    def last_seq(self, sender: str) -> int | None:
        """The seq of the last command accepted from `sender`, None if none yet."""
        return self._last_seq.get(sender)

    def verify(self, payload: bytes) -> MissionCommand:
        signed = decode(SignedMission, payload)
        cmd = signed.command
        authentic = hmac.compare_digest(mission_mac(cmd, self._key), signed.mac)
        if not authentic and self._estop_key is not None and cmd.kind == "estop":
            authentic = hmac.compare_digest(mission_mac(cmd, self._estop_key), signed.mac)
        if not authentic:
            raise AuthError(
                "bad_mac", f"mission seq {cmd.seq} from {cmd.sender}: bad MAC (forged or altered)"
            )
        if self.fleet is not None and cmd.fleet != self.fleet:
            raise AuthError("wrong_fleet", f"mission for fleet {cmd.fleet!r}, this is fleet {self.fleet!r}")
        if cmd.kind == "estop":
            # Obeyed whatever its time and seq: a console with a skewed clock, or restarted with its seq
            # behind, must still stop the fleet, and a replayed e-stop can only stop it again.
            with self._lock:
                if cmd.seq > self._last_seq.get(cmd.sender, -1):
                    self._last_seq[cmd.sender] = cmd.seq
            return cmd
        with self._lock:
            last = self._last_seq.get(cmd.sender)
            if last is not None and cmd.seq <= last:
                raise AuthError("replayed", f"mission seq {cmd.seq} from {cmd.sender} not above {last}")
            now = int(self._clock())
            if cmd.t_ns < now - self.window_ns:
                raise AuthError("stale", f"mission t_ns {cmd.t_ns} is {(now - cmd.t_ns) / 1e9:.3f} s old")
            if cmd.t_ns > now + self.window_ns:
                raise AuthError("future", f"mission t_ns {cmd.t_ns} is {(cmd.t_ns - now) / 1e9:.3f} s ahead")
            if self.not_before_ns is not None and cmd.t_ns < self.not_before_ns:
                raise AuthError(
                    "before_start",
                    f"mission t_ns {cmd.t_ns} is {(self.not_before_ns - cmd.t_ns) / 1e9:.3f} s before this "
                    "agent started (a replay of an earlier command?)",
                )
            self._last_seq[cmd.sender] = cmd.seq
        return cmd
