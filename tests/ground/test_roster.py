"""The fleet roster: health rules on a manual clock, and FleetWatch on real zenoh sessions, including how fast a
killed agent process is flagged lost (acceptance: within 500 ms)."""

from __future__ import annotations

import contextlib
import os
import signal
import time

import pytest

from ground.roster import FleetWatch, Roster
from onboard import keys, protocol
from onboard.clock import RealClock
from onboard.protocol import RobotStatus
from tests.conftest import wait_until
from tests.ground.helpers import (
    FLEET,
    FakeAgent,
    ManualClock,
    client_session,
    start_agent_process,
    wait_ready,
)

IDS = ("r1", "r2", "r3")


def status(rid: str, t_ns: int, state: str = "RUNNING", seq: int = 1) -> RobotStatus:
    return RobotStatus(
        seq,
        t_ns,
        rid,
        state,
        mocap_age_ms=12.0,
        latency_p99_us=180.0,
        latency_p50_us=None,
        dropped=0,
        malformed=0,
        auth_rejected=0,
        model_sha256="",
    )


def feed_statuses(roster: Roster, clock: ManualClock, rid: str, n: int, period_s: float) -> None:
    for i in range(n):
        roster.status(status(rid, clock.now_ns() - 2_000_000, seq=i + 1), clock.now_ns())  # 2 ms in flight
        clock.advance(period_s)


def test_a_robot_never_heard_is_lost():
    clock = ManualClock()
    h = Roster(IDS, clock).snapshot()["r1"]
    assert (h.health, h.reason, h.state) == ("lost", "never heard", None)


def test_token_and_fresh_status_make_a_robot_alive_with_its_state_and_latency():
    clock = ManualClock()
    roster = Roster(IDS, clock)
    roster.token("r1", True)
    feed_statuses(roster, clock, "r1", 5, 0.1)
    h = roster.snapshot()["r1"]
    assert (h.health, h.state, h.token) == ("alive", "RUNNING", True)
    assert h.latency_ms == pytest.approx(2.0)
    assert h.status_period_s == pytest.approx(0.1)
    assert h.inference_p99_us == 180.0 and h.statuses == 5


def test_stale_after_three_measured_status_periods_and_lost_after_one_second():
    clock = ManualClock()
    roster = Roster(IDS, clock)
    roster.token("r1", True)
    feed_statuses(roster, clock, "r1", 5, 0.1)  # 10 Hz: stale after 0.3 s, lost after 1 s
    clock.advance(0.15)  # 0.25 s since the last status
    assert roster.health()["r1"] == "alive"
    clock.advance(0.1)
    assert roster.health()["r1"] == "stale"
    clock.advance(0.7)
    assert roster.health()["r1"] == "lost"
    assert "nothing heard" in roster.snapshot()["r1"].reason


def test_a_burst_of_state_change_statuses_does_not_shrink_the_status_period():
    """A mission start moves each agent IDLE -> ARMED -> RUNNING, each with a status at once, a few ms
    apart: the robot stays alive for three of its periodic (5 Hz) periods after the burst."""
    clock = ManualClock()
    roster = Roster(IDS, clock)
    roster.token("r1", True)
    feed_statuses(roster, clock, "r1", 4, 0.2)
    feed_statuses(roster, clock, "r1", 3, 0.003)  # the burst
    assert roster.snapshot()["r1"].status_period_s == pytest.approx(0.2)
    clock.advance(0.5)
    assert roster.health()["r1"] == "alive"
    clock.advance(0.15)
    assert roster.health()["r1"] == "stale"


def test_a_slow_status_rate_stretches_stale_and_lost_to_its_period():
    clock = ManualClock()
    roster = Roster(IDS, clock)
    roster.token("r2", True)
    feed_statuses(roster, clock, "r2", 4, 0.5)  # 2 Hz: stale after 1.5 s, lost after 3 s
    clock.advance(0.6)  # 1.1 s since the last one
    assert roster.health()["r2"] == "alive"
    clock.advance(0.6)
    assert roster.health()["r2"] == "stale"
    clock.advance(2.0)
    assert roster.health()["r2"] == "lost"


def test_a_withdrawn_token_is_lost_at_once_even_with_a_fresh_status():
    clock = ManualClock()
    roster = Roster(IDS, clock)
    roster.token("r3", True)
    feed_statuses(roster, clock, "r3", 3, 0.1)
    roster.token("r3", False)
    h = roster.snapshot()["r3"]
    assert (h.health, h.reason) == ("lost", "liveliness token gone")
    assert roster.token_gone_ns("r3") == clock.now_ns()
    roster.token("r3", True)  # the agent came back
    roster.status(status("r3", clock.now_ns()), clock.now_ns())
    assert roster.health()["r3"] == "alive"


def test_status_without_a_token_still_counts_and_unknown_robots_are_ignored():
    clock = ManualClock()
    roster = Roster(IDS, clock)
    roster.status(status("r1", clock.now_ns()), clock.now_ns())
    roster.status(status("r9", clock.now_ns()), clock.now_ns())
    roster.token("r8", True)
    assert roster.health() == {"r1": "alive", "r2": "lost", "r3": "lost"}
    assert roster.counters.unknown == {"r8", "r9"}


# --- On zenoh -----------------------------------------------------------------------------------------------


def test_fleet_watch_sees_agents_declared_before_and_after_it_and_drops_spoofed_status(hub):
    key = b"k" * 32
    early = FakeAgent(hub.port, "r1", key)
    watcher = client_session(hub.port)
    roster = Roster(IDS, RealClock())
    watch = FleetWatch(watcher.session, FLEET, roster, RealClock())
    late = FakeAgent(hub.port, "r2", key)
    try:

        def both_alive() -> bool:
            watch.pump()
            statuses = all(roster.snapshot()[r].statuses > 0 for r in ("r1", "r2"))
            return statuses and roster.health() == {"r1": "alive", "r2": "alive", "r3": "lost"}

        assert wait_until(both_alive, timeout_s=10.0)
        # A status for r3 published on r1's key: rejected, r3 stays lost.
        spoof = protocol.encode(status("r3", time.time_ns()))
        for _ in range(5):
            hub.session.put(keys.robot_status(FLEET, "r1"), spoof)
        assert wait_until(lambda: (watch.pump(), roster.counters.malformed >= 5)[1], timeout_s=5.0)
        assert roster.health()["r3"] == "lost"
        assert 0.0 <= roster.snapshot()["r1"].latency_ms < 100.0
    finally:
        watch.close()
        for z in (early, late):
            z.close()
        watcher.close()


def test_a_closed_agent_session_is_flagged_lost_within_500_ms(hub):
    agent = FakeAgent(hub.port, "r1", b"k" * 32)
    watcher = client_session(hub.port)
    clock = RealClock()
    roster = Roster(IDS, clock)
    watch = FleetWatch(watcher.session, FLEET, roster, clock)
    try:
        assert wait_until(lambda: (watch.pump(), roster.health()["r1"] == "alive")[1], timeout_s=10.0)
        t_close = time.monotonic()
        agent.close()
        assert wait_until(lambda: (watch.pump(), roster.health()["r1"] == "lost")[1], timeout_s=2.0)
        assert time.monotonic() - t_close < 0.5
    finally:
        watch.close()
        watcher.close()


@contextlib.contextmanager
def _agent_process(hub, tmp_path, robot_id: str = "r2"):
    """A real agent process of a 3-robot fleet on the hub, ready, and a client session to watch it from."""
    from tests.ground.helpers import write_files

    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    proc = start_agent_process(files, robot_id, tmp_path / "agent.log")
    watcher = client_session(hub.port)
    try:
        wait_ready(proc)
        yield proc, watcher
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)  # a stopped process must run to be killed and reaped cleanly
            proc.kill()
        proc.wait()
        watcher.close()


@pytest.mark.slow
def test_a_killed_agent_process_is_flagged_lost_within_500_ms(hub, tmp_path):
    clock = RealClock()
    roster = Roster(IDS, clock)
    with _agent_process(hub, tmp_path) as (proc, watcher):
        watch = FleetWatch(watcher.session, FLEET, roster, clock)
        try:
            assert wait_until(lambda: (watch.pump(), roster.health()["r2"] == "alive")[1], timeout_s=10.0)
            t_kill = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            assert wait_until(lambda: (watch.pump(), roster.health()["r2"] == "lost")[1], timeout_s=2.0)
            flagged_s = time.monotonic() - t_kill
            assert roster.snapshot()["r2"].reason == "liveliness token gone"
            assert flagged_s < 0.5, flagged_s
        finally:
            watch.close()


def test_a_token_without_any_status_is_stale_after_one_and_a_half_status_periods():
    # A SIGSTOPped or hung agent keeps its zenoh session, so its token stays: `meca mission status` listens
    # 1 s and must not call it alive.
    clock = ManualClock()
    roster = Roster(IDS, clock)
    roster.token("r1", True)
    clock.advance(0.7)
    assert roster.health()["r1"] == "alive"
    clock.advance(0.1)
    h = roster.snapshot()["r1"]
    assert (h.health, h.reason) == ("stale", "liveliness token but no status in 0.8 s")
    feed_statuses(roster, clock, "r1", 1, 0.1)  # its first status
    assert roster.health()["r1"] == "alive"


@pytest.mark.slow
def test_a_stopped_agent_process_is_stale_to_a_fresh_roster_within_one_second(hub, tmp_path):
    # SIGSTOP: the process holds its zenoh session (the router keeps its token) but sends nothing. A roster
    # that starts listening then (as `meca mission status` does) must not call it alive.
    clock = RealClock()
    with _agent_process(hub, tmp_path) as (proc, watcher):
        # READY is printed once the token is declared here; the router has it once a watcher hears it (a
        # process stopped before its I/O thread sent the declaration would hold no token at the router)
        first, first_watch = Roster(IDS, clock), None
        try:
            first_watch = FleetWatch(watcher.session, FLEET, first, clock)
            assert wait_until(lambda: (first_watch.pump(), first.snapshot()["r2"].token)[1], timeout_s=5.0)
        finally:
            if first_watch is not None:
                first_watch.close()
        os.kill(proc.pid, signal.SIGSTOP)
        roster = Roster(IDS, clock)
        watch = FleetWatch(watcher.session, FLEET, roster, clock)
        try:
            assert wait_until(lambda: (watch.pump(), roster.snapshot()["r2"].token)[1], timeout_s=5.0)
            # stale within 1.5 status periods; a status still in flight at the stop can delay it to 3 periods
            assert wait_until(lambda: (watch.pump(), roster.health()["r2"] == "stale")[1], timeout_s=2.0)
            assert "no status" in roster.snapshot()["r2"].reason
        finally:
            watch.close()
