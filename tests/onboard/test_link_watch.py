"""The lost-link latch (onboard.link_watch): both ground streams quiet for the heartbeat timeout holds the
robot until a new start; one stream quiet is the watchdogs' business and resumes."""

from __future__ import annotations

from onboard import state
from onboard.link_watch import LinkLatch

S = 1_000_000_000  # ns
TIMEOUT = 1 * S


def test_one_stream_quiet_does_not_latch():
    latch = LinkLatch(TIMEOUT)
    # no heartbeat for 5 s but fresh mocap (a lost heartbeat): the watchdog's verdict passes through
    assert latch.check(state.HOLD, 10 * S, 5 * S, 10 * S - 10_000_000, False, "no mission heartbeat") == (
        False,
        "no mission heartbeat",
    )
    # stale mocap for 5 s with fresh heartbeats (a mocap dropout): resumes when the watchdog is ready
    assert latch.check(state.HOLD, 10 * S, 10 * S - 100_000_000, 5 * S, True, "") == (True, "")
    assert not latch.latched


def test_both_quiet_past_the_timeout_latches_until_armed_and_logs_once():
    lines: list[str] = []
    latch = LinkLatch(TIMEOUT, lines.append)
    assert latch.check(state.HOLD, 10 * S, 9 * S, 9 * S, False, "mocap stale") == (False, "mocap stale")
    ready, why = latch.check(state.HOLD, 10 * S + 1, 9 * S, 9 * S, False, "mocap stale")
    assert not ready and why.startswith("link lost: no mocap and no mission command for 1.00 s")
    assert lines == [why]
    # the link is back, everything fresh: still holding, and nothing more logged
    for t in range(11, 15):
        assert latch.check(state.HOLD, t * S, t * S, t * S, True, "") == (False, why)
    assert lines == [why]
    # a start of the same mission keeps HOLD (state machine); a new one arms: the latch clears
    assert latch.check(state.ARMED, 15 * S, 15 * S, 15 * S, True, "") == (True, "")
    assert latch.check(state.RUNNING, 16 * S, 16 * S, 16 * S, True, "") == (True, "")


def test_a_stop_clears_it_and_idle_or_estop_never_latch():
    latch = LinkLatch(TIMEOUT)
    latch.check(state.RUNNING, 10 * S, 1 * S, 1 * S, False, "mocap stale")
    assert latch.latched
    latch.check(state.STOPPED, 11 * S, 11 * S, 11 * S, True, "")
    assert not latch.latched
    for quiet_state in (state.IDLE, state.ESTOP, state.STOPPED):
        assert latch.check(quiet_state, 100 * S, 1 * S, 1 * S, True, "") == (True, "")
        assert not latch.latched
    # before any mission command there is no heartbeat to lose
    assert latch.check(state.HOLD, 100 * S, None, 1 * S, False, "no mission heartbeat yet")[1] == (
        "no mission heartbeat yet"
    )
