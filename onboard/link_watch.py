"""The agent's lost-link latch: after a mission lost its link to the ground, the robot holds until a new start.

While a mission runs (RUNNING or HOLD) an agent hears the ground station on two streams: mocap frames and
signed mission commands (the heartbeat). One of them going quiet is a fault the watchdogs hold for and resume
from (a mocap dropout, a missed heartbeat). Both quiet for the mission's heartbeat.timeout_s means the robot
lost its link: its network dropped or the router went away. Then the HOLD latches. When the link comes back
the agent reconnects, reports its status and keeps holding, even with fresh mocap and heartbeats, until a new
start (`meca mission start`, or a ground station arming a new mission): the fleet flew on without this robot,
and whether it joins again is the operator's decision. The first tick after a start with a new mission id
(ARMED) or a stop (STOPPED, which needs a start anyway) clears the latch.

Pure logic (no I/O, no clock): the agent calls `check` in each policy tick, before the state machine's tick.
"""

from __future__ import annotations

from collections.abc import Callable

from onboard import state

__all__ = ["LinkLatch"]

WATCHED = (state.RUNNING, state.HOLD)  # the states in which a lost link latches


class LinkLatch:
    """Latched once nothing came from the ground for `timeout_ns` during a running mission; see the module."""

    def __init__(self, timeout_ns: int, log: Callable[[str], None] = lambda line: None) -> None:
        self.timeout_ns = timeout_ns
        self.log = log  # told the reason once, when it latches
        self.reason = ""  # why it latched ("" while not latched)

    @property
    def latched(self) -> bool:
        return bool(self.reason)

    def check(
        self,
        robot_state: str,
        now_ns: int,
        last_heartbeat_ns: int | None,
        last_mocap_ns: int | None,
        ready: bool,
        why: str,
    ) -> tuple[bool, str]:
        """The watchdog's verdict (ready, why) after the latch: not ready while latched. last_*_ns: receive
        times [clock ns] of the newest authentic mission command and of the mocap frame in use."""
        if robot_state not in WATCHED:
            if robot_state in (state.ARMED, state.STOPPED, state.IDLE):
                self.reason = ""
            return ready, why
        if not self.latched and last_heartbeat_ns is not None:
            quiet = [now_ns - t for t in (last_heartbeat_ns, last_mocap_ns) if t is not None]
            if min(quiet) > self.timeout_ns:
                self.reason = (
                    f"link lost: no mocap and no mission command for {min(quiet) / 1e9:.2f} s "
                    f"(heartbeat timeout {self.timeout_ns / 1e9:g} s); holding until a new start"
                )
                self.log(self.reason)
        if self.latched:
            return False, self.reason
        return ready, why
