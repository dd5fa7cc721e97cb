"""Plausibility of the mocap stream an agent flies on: pure logic (no I/O, no clock), fed the frames the agent
uses, one at a time, with their receive time and the clock's time.

A frame is implausible when
- it comes from a second source: the checker locks on to the first `source` it sees; a frame from another
  source while the locked one is still fresh (its newest frame received within `source_window_ns`, the
  agent's stale-mocap limit) means two publishers on the mocap topic ("two mocap sources: X and Y"). Once the
  locked source has gone quiet for longer, the checker locks on to the new one (a bridge restarted under a new
  process id), forgetting the old source's sequence and positions;
- its sequence goes backwards: `seq` below the previous frame's of the same source (equal is a repeat, not a
  step back). The checker keeps the new seq, so a source that restarted from 0 costs one HOLD, while a replay
  interleaved with the live stream keeps stepping back;
- it is dated in the future: `t_ns` more than `future_tolerance_ns` ahead of the agent's clock (clock skew
  between the mocap host and the robot is allowed up to that);
- a body jumps: a body valid in this frame and in the previous plausible-source frame moved farther than
  `max_speed_mps` times the capture-time difference (at least MIN_DT_NS) plus `jump_slack_m` (tracker noise).

After an implausible frame the verdict stays "implausible" (with the first reason) until frames have been
plausible for `resume_after_ns` of receive time: a stream that alternates between good and bad frames holds
the robot instead of letting it run between the bad ones, and an agent's HOLD/RUNNING flapping is bounded to
one change a second.

The agent checks the frames its ticks decode, not every frame on the wire (the zenoh callback only keeps the
newest payload, undecoded: onboard.agent): a second source or a replay is seen when the tick takes one of its
frames, which an interleaved stream gives within a few ticks; the jump check compares frames a tick apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.messages import MocapFrame

__all__ = [
    "JUMP_SLACK_M",
    "JUMP_SPEED_FACTOR",
    "MIN_DT_NS",
    "RESUME_AFTER_NS",
    "CheckLimits",
    "MocapCheck",
]

JUMP_SPEED_FACTOR = 3.0  # a body may move up to this many times the fastest body's top speed between frames
JUMP_SLACK_M = 0.05  # distance any body may move between two frames on top of that: tracker noise [m]
MIN_DT_NS = 1_000_000  # the jump check's shortest capture-time difference [ns]: a 1 kHz mocap's period
RESUME_AFTER_NS = 1_000_000_000  # plausible frames [ns of receive time] before a held stream is trusted


@dataclass(frozen=True)
class CheckLimits:
    """The checker's limits: see the module doc."""

    future_tolerance_ns: int
    max_speed_mps: float
    source_window_ns: int
    jump_slack_m: float = JUMP_SLACK_M
    resume_after_ns: int = RESUME_AFTER_NS


class MocapCheck:
    """Feed it each frame the agent uses (`check`); it says why the stream is implausible, "" when it is not.

    `refused` counts the implausible frames since start; `source` is the source locked on to (None before the
    first frame)."""

    def __init__(self, limits: CheckLimits) -> None:
        self.limits = limits
        self.source: str | None = None
        self.refused = 0
        self._source_recv_ns = 0  # receive time of the locked source's newest frame
        self._seq: int | None = None  # the locked source's newest seq
        self._positions: dict[str, tuple[float, float]] = {}  # valid bodies of the previous frame checked
        self._positions_t_ns: int | None = None  # that frame's capture time
        self._reason = ""  # why the stream is implausible, "" when it is trusted
        self._plausible_since_ns: int | None = None  # receive time of the first plausible frame since then

    @property
    def reason(self) -> str:
        """The current verdict: "" (plausible) or why not."""
        return self._reason

    def check(self, frame: MocapFrame, recv_ns: int, now_ns: int) -> str:
        """The verdict after one more frame received at recv_ns [ns], checked at clock time now_ns [ns]."""
        why = self._why(frame, recv_ns, now_ns)
        if why:
            self.refused += 1
            self._reason, self._plausible_since_ns = why, None
        elif self._reason:
            if self._plausible_since_ns is None:
                self._plausible_since_ns = recv_ns
            elif recv_ns - self._plausible_since_ns >= self.limits.resume_after_ns:
                self._reason, self._plausible_since_ns = "", None
        return self._reason

    def _why(self, frame: MocapFrame, recv_ns: int, now_ns: int) -> str:
        lim = self.limits
        source = frame.source
        if source != self.source:
            if self.source is not None and recv_ns - self._source_recv_ns <= lim.source_window_ns:
                return f"two mocap sources: {self.source or '(unnamed)'} and {source or '(unnamed)'}"
            self.source, self._seq, self._positions, self._positions_t_ns = source, None, {}, None
        self._source_recv_ns = recv_ns
        ahead_ns = frame.t_ns - now_ns
        if ahead_ns > lim.future_tolerance_ns:
            return (
                f"mocap frame dated {ahead_ns / 1e6:.0f} ms in the future "
                f"(tolerance {lim.future_tolerance_ns / 1e6:.0f} ms)"
            )
        previous_seq, self._seq = self._seq, frame.seq
        if previous_seq is not None and frame.seq < previous_seq:
            return f"mocap seq went backwards: {frame.seq} after {previous_seq} from {source or '(unnamed)'}"
        return self._jump(frame)

    def _jump(self, frame: MocapFrame) -> str:
        """The first body that moved faster than physics allows since the previous frame; "" if none."""
        previous, previous_t_ns = self._positions, self._positions_t_ns
        positions = {b.id: b.position_m for b in frame.bodies if b.valid}
        self._positions, self._positions_t_ns = positions, frame.t_ns
        if previous_t_ns is None:
            return ""
        dt_s = max(frame.t_ns - previous_t_ns, MIN_DT_NS) * 1e-9
        allowed_m = self.limits.max_speed_mps * dt_s + self.limits.jump_slack_m
        for body_id, (x, y) in positions.items():
            p = previous.get(body_id)
            if p is None:
                continue
            d = math.hypot(x - p[0], y - p[1])
            if d > allowed_m:
                return (
                    f"body {body_id} jumped {d:.2f} m in {dt_s * 1e3:.0f} ms "
                    f"(at most {self.limits.max_speed_mps:g} m/s)"
                )
        return ""
