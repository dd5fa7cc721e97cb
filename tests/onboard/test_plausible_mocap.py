"""The agent refuses implausible motion capture (onboard/mocap_check.py): a second source, a sequence going
backwards, a frame dated in the future or a body jumping faster than physics allows puts it in HOLD with the
reason in its log, and plausible frames for a second resume it. Real agent processes on real zenoh sessions
(127.0.0.1, scouting off), as in test_agent.py, plus the checker and the agent's mocap hand-over without zenoh;
and a flood of 256-body frames at 1 kHz leaves the 10 Hz command period alone."""

from __future__ import annotations

import os
import re
import statistics
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from onboard import keys, protocol
from onboard.config import load_mission
from onboard.mocap_check import RESUME_AFTER_NS, CheckLimits, MocapCheck
from onboard.protocol import MocapBody, MocapFrame
from tests.conftest import wait_until
from tests.messages import At, mocap_frame
from tests.onboard import test_agent
from tests.onboard.test_agent import FLEET, MISSION_FILE, Harness
from tests.onboard.test_controller import ManualClock, Publisher, agent_of

# test_agent's fixtures: a policy exported once per session, and an agent process for r1 fed by this process
model = test_agent.model
agent_factory = test_agent.agent_factory
agent = test_agent.agent

PERIOD_MS = 100.0  # deploy/mission.yaml: 10 Hz
MS = 1_000_000  # [ns]


def scene(
    seq: int, t_ns: int, source: str = "test", r1: tuple[float, float] = (0.0, 0.0), extra: int = 0
) -> MocapFrame:
    """The deploy files' bodies (as test_agent's frames), r1 at `r1`, plus `extra` static obstacles far away."""
    obstacles: dict[str, tuple[float, float] | At] = {"o1": (0.4, 0.3), "o2": (-0.5, -0.4)}
    obstacles |= {f"x{i}": (20.0 + 0.1 * i, 20.0) for i in range(extra)}
    return mocap_frame(
        seq,
        t_ns,
        robots={"r1": r1} | {f"r{i}": (0.5 * (i - 3), 0.8) for i in range(2, 7)},
        targets={"t1": (0.6, -0.5), "t2": (-0.6, -0.5)},
        obstacles=obstacles,
        source=source,
    )


class Stream:
    """This process as the mocap system, in place of the harness's feeder: every 1/rate_hz s it publishes
    make(i, seq, now) (frames for step i; seq counts up from after the harness's frames). Swap make at any
    time; `paused` stops the publishing."""

    def __init__(self, h: Harness, rate_hz: float = 50.0) -> None:
        self.h = h
        self.period_s = 1.0 / rate_hz
        self.make: Callable[[int, int, int], list[MocapFrame]] = self.plausible
        self.paused = threading.Event()
        self.seq = h._seq + 1000  # room below for a replay's older seqs
        self._quit = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def plausible(self, i: int, seq: int, now: int) -> list[MocapFrame]:
        return [scene(seq, now)]

    def put(self, f: MocapFrame) -> None:
        self.h.session.put(keys.mocap(FLEET), protocol.encode(f))

    def _run(self) -> None:
        i = 0
        while not self._quit.wait(self.period_s):
            if self.paused.is_set():
                continue
            self.seq += 1
            for f in self.make(i, self.seq, self.h.clock.now_ns()):
                self.put(f)
            i += 1

    def __enter__(self) -> Stream:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._quit.set()
        self._thread.join(timeout=2)


def take_over(h: Harness) -> Stream:
    """Run the mission on the harness's frames, then publish from a Stream instead."""
    h.run_mission()
    h.feed_frames.clear()
    time.sleep(0.05)  # the feeder may be mid-publish
    return Stream(h)


def held_for(h: Harness, stream: Stream, reason: str) -> float:
    """Wait for HOLD with `reason` (a regular expression) in the log, switch the stream to plausible frames,
    wait for RUNNING; the seconds from the switch to RUNNING."""
    assert h.wait_state("HOLD", timeout_s=4.0), h.log()
    assert wait_log(h, re.escape("RUNNING -> HOLD (unready: implausible mocap: ") + reason), h.log()
    t_switch = time.monotonic()
    stream.make = stream.plausible
    assert h.wait_state("RUNNING", timeout_s=5.0), h.log()
    return time.monotonic() - t_switch


def wait_log(h: Harness, pattern: str, timeout_s: float = 2.0) -> bool:
    """Wait until the agent's log has a match of the regular expression `pattern`."""
    deadline = time.monotonic() + timeout_s
    while re.search(pattern, h.log()) is None:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


# --- Real agent processes -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_frames_dated_in_the_future_hold_the_agent_and_a_second_of_plausible_frames_resumes_it(
    agent: Harness,
):
    with take_over(agent) as stream:
        t_hold = time.time_ns()
        stream.make = lambda i, seq, now: [scene(seq, now + 2_000 * MS)]
        held_s = held_for(agent, stream, r"mocap frame dated \d+ ms in the future \(tolerance 500 ms\)")
    # the resume rule: a second of plausible frames, then the next tick (and transport, scheduling)
    assert RESUME_AFTER_NS / 1e9 - 0.05 <= held_s <= RESUME_AFTER_NS / 1e9 + 1.0, held_s
    found: list = []

    def resumed_command() -> bool:  # the first run command after the hold may still be on its way here
        cmds = agent.commands.since(t_hold)
        holds = [i for i, c in enumerate(cmds) if c.mode == "hold"]
        runs = [i for i, c in enumerate(cmds) if holds and i > holds[0] and c.mode == "run"]
        found[:] = [cmds, holds[0], runs[0]] if runs else []
        return bool(found)

    assert wait_until(resumed_command, timeout_s=2.0)
    cmds, first_hold, resumed = found
    assert all(c.mode == "hold" and c.velocity_mps == (0.0, 0.0) for c in cmds[first_hold:resumed])
    # one line names why: the transition, not one line per frame refused
    assert len([ln for ln in agent.log().splitlines() if "implausible mocap" in ln]) == 1, agent.log()


@pytest.mark.slow
def test_a_second_source_interleaved_1_m_apart_holds_the_agent(agent: Harness):
    def two_sources(i: int, seq: int, now: int) -> list[MocapFrame]:  # 100 Hz in all, alternating
        return [scene(seq, now)] if i % 2 == 0 else [scene(seq, now, source="intruder", r1=(1.0, 0.0))]

    with take_over(agent) as stream:
        stream.period_s /= 2
        stream.make = two_sources
        held_for(agent, stream, "two mocap sources: test and intruder")


@pytest.mark.slow
def test_a_sequence_going_backwards_holds_the_agent(agent: Harness):
    def replayed(i: int, seq: int, now: int) -> list[MocapFrame]:  # the live stream and a replay of it
        return [scene(seq, now)] if i % 2 == 0 else [scene(seq - 500, now)]

    with take_over(agent) as stream:
        stream.period_s /= 2
        stream.make = replayed
        held_for(agent, stream, r"mocap seq went backwards: \d+ after \d+ from test")


@pytest.mark.slow
def test_a_body_jumping_1_m_in_10_ms_holds_the_agent(agent: Harness):
    with take_over(agent) as stream:
        stream.paused.set()
        time.sleep(0.03)
        t0 = agent.clock.now_ns()
        stream.seq += 1
        stream.put(scene(stream.seq, t0))
        time.sleep(0.12)  # a tick takes it
        stream.seq += 1
        stream.put(scene(stream.seq, t0 + 10 * MS, r1=(1.0, 0.0)))  # captured 10 ms later, 1 m away
        stream.make = lambda i, seq, now: [scene(seq, now, r1=(1.0, 0.0))]  # and it stays there
        stream.paused.clear()
        assert agent.wait_state("HOLD", timeout_s=3.0), agent.log()
        assert wait_log(agent, r"implausible mocap: body r1 jumped 1\.00 m in \d+ ms"), agent.log()
        assert agent.wait_state("RUNNING", timeout_s=5.0), agent.log()  # where it is now, plausibly


@pytest.mark.slow
def command_periods_ms(h: Harness, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """The intervals [ms] between the agent's commands received from t0_ns to t1_ns (wall ns): as received
    here, and as stamped by the agent (its own send times, without this process's scheduling)."""
    cmds = [(t, c) for t, c in h.commands.items() if t0_ns <= t <= t1_ns]
    assert len(cmds) >= 20 and all(c.mode == "run" for _, c in cmds), [c.mode for _, c in cmds]
    return np.diff([t for t, _ in cmds]) / 1e6, np.diff([c.t_ns for _, c in cmds]) / 1e6


def cpu_s(pid: int) -> float:
    """CPU time [s] (user + system) of process pid so far, its threads included."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def describe(name: str, periods: tuple[np.ndarray, np.ndarray]) -> str:
    (recv, stamp) = periods
    return (
        f"{name}: command period as received p50 {np.median(recv):.1f} ms, max {recv.max():.1f} ms; "
        f"as stamped p50 {np.median(stamp):.1f} ms, max {stamp.max():.1f} ms"
    )


def test_a_flood_of_256_body_frames_at_1_khz_leaves_the_command_period_at_100_ms(agent: Harness):
    agent.run_mission()
    t0 = time.time_ns()
    time.sleep(3.0)  # the baseline: the harness's frames at 50 Hz
    baseline = command_periods_ms(agent, t0 + 200 * MS, time.time_ns())
    agent.feed_frames.clear()
    time.sleep(0.05)
    # One frame encoded, then re-stamped per publication: this process must keep up with 1 kHz.
    seq0 = agent._seq + 100
    template = protocol.encode(scene(seq0, agent.clock.now_ns(), extra=246))
    assert len(protocol.decode_mocap_frame(template).bodies) == protocol.MAX_BODIES
    head = template[: template.index(b',"seq":')]
    pub = agent.session.declare_publisher(keys.mocap(FLEET))
    before = agent.latest_status()
    cpu0 = cpu_s(agent.proc.pid)
    t_start = time.time_ns()
    next_s, n = time.monotonic(), 0
    while time.monotonic() - next_s < 3.0 or n == 0:
        pub.put(head + b',"seq":%d,"source":"test","t_ns":%d,"v":1}' % (seq0 + n, agent.clock.now_ns()))
        n += 1
        due = next_s + n * 1e-3
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
    t_end = time.time_ns()
    cpu = (cpu_s(agent.proc.pid) - cpu0) / ((t_end - t_start) * 1e-9)  # the agent's CPU share [cores]
    rate_hz = n / ((t_end - t_start) * 1e-9)
    agent._seq = seq0 + n  # the harness's frames go on from the flood's seq
    agent.feed_frames.set()
    time.sleep(0.3)  # the last status of the flood
    after = agent.latest_status()
    flood = command_periods_ms(agent, t_start + 200 * MS, t_end)
    # For the record (not asserted: it depends on the machine): the agent's CPU share during the flood, and
    # what decoding every frame in the zenoh callback would cost (measured in this process).
    t_decode = time.perf_counter()
    for _ in range(200):
        protocol.decode_mocap_frame(template)
    decode_all = (time.perf_counter() - t_decode) / 200 * rate_hz
    print(
        f"\nflood: {n} frames of {len(template)} bytes at {rate_hz:.0f} Hz, "
        f"{after.dropped - before.dropped} dropped, agent CPU {100 * cpu:.0f}% of a core "
        f"(decoding all: {100 * decode_all:.0f}%); "
        f"{describe('flood', flood)}; {describe('baseline', baseline)}"
    )
    assert rate_hz >= 800
    for period in flood:
        assert 0.9 * PERIOD_MS <= statistics.median(period) <= 1.1 * PERIOD_MS
        # A flood that slowed the agent would stretch period after period. The ticks keep a fixed schedule, so
        # a tick the host delayed (the suite's other worker, or a training run, took the core for a moment:
        # 116 ms seen on 2 cores) makes one long period and a short one after it, never two long in a row.
        stretched = period > 1.1 * PERIOD_MS
        assert not (stretched[1:] & stretched[:-1]).any(), period
        assert stretched.mean() <= 0.2, period
        assert period.max() <= 1.5 * PERIOD_MS, period
    # The flood arrived and was not decoded: almost every frame was replaced before a tick took it.
    assert after.dropped - before.dropped >= 0.9 * n
    assert after.malformed == before.malformed
    assert agent.proc.poll() is None and after.state == "RUNNING"


# --- The agent's mocap hand-over, without zenoh -------------------------------------------------------------


def test_the_tick_decodes_only_the_newest_payload_and_counts_it_when_malformed(monkeypatch):
    clock = ManualClock()
    a = agent_of("r1", clock, monkeypatch)
    a._last_heartbeat_ns = clock.t_ns
    for seq in range(100):  # a malformed payload among them costs nothing once replaced
        a._slot.put(b"{" if seq == 50 else protocol.encode(scene(seq, clock.t_ns)), clock.t_ns)
    a._tick(clock.now_ns())
    assert a.machine.state == "RUNNING" and a.malformed == 0 and a._slot.dropped == 99
    assert a._slot.peek()[0].seq == 99
    clock.t_ns += 100 * MS
    a._last_heartbeat_ns = clock.t_ns
    a._slot.put(b"not json", clock.t_ns)  # the newest is malformed: counted when the tick decodes it
    a._tick(clock.now_ns())
    assert a.malformed == 1 and a._malformed_by["mocap"] == 1
    assert a._slot.peek()[0].seq == 99  # the frame in use stays
    assert protocol.decode_robot_command(a._cmd_pub.payloads[-1]).mode == "run"  # still fresh enough


def test_the_agent_holds_on_an_implausible_frame_in_its_tick_and_resumes_a_second_later(monkeypatch):
    clock = ManualClock()
    a = agent_of("r1", clock, monkeypatch)
    a._status_pub = Publisher()
    assert a.mocap_check.limits == CheckLimits(
        future_tolerance_ns=500 * MS, max_speed_mps=3.0, source_window_ns=3 * 100 * MS
    )

    def tick(f: MocapFrame) -> str:
        a._last_heartbeat_ns = clock.t_ns
        a._slot.put(protocol.encode(f), clock.t_ns)
        a._tick(clock.now_ns())
        mode = protocol.decode_robot_command(a._cmd_pub.payloads[-1]).mode
        clock.t_ns += 100 * MS
        return mode

    assert tick(scene(1, clock.t_ns)) == "run"
    assert tick(scene(2, clock.t_ns + 600 * MS)) == "hold" and a.machine.state == "HOLD"
    modes = [tick(scene(3 + k, clock.t_ns)) for k in range(12)]
    assert modes == ["hold"] * 10 + ["run"] * 2  # 1 s of plausible frames, then it runs


def test_the_deploy_mission_sets_the_future_tolerance():
    assert load_mission(MISSION_FILE).safety.mocap_future_tolerance_s == 0.5


# --- The checker, without the agent -------------------------------------------------------------------------

LIMITS = CheckLimits(future_tolerance_ns=500 * MS, max_speed_mps=3.0, source_window_ns=300 * MS)
T0 = 1_000_000 * MS


def one(seq: int, t_ns: int, x: float = 0.0, source: str = "bridge:a:1", valid: bool = True) -> MocapFrame:
    return MocapFrame(seq, t_ns, (MocapBody("r1", "robot", (x, 0.0), None, valid),), source=source)


def test_a_second_source_while_the_first_is_fresh_is_refused_and_a_quiet_one_is_replaced():
    c = MocapCheck(LIMITS)
    assert c.check(one(1, T0), T0, T0) == "" and c.source == "bridge:a:1"
    t = T0 + 300 * MS  # the first source's newest frame is 300 ms old: still fresh
    assert (
        c.check(one(1, t, x=1.0, source="bridge:b:2"), t, t) == "two mocap sources: bridge:a:1 and bridge:b:2"
    )
    assert c.source == "bridge:a:1"
    c = MocapCheck(LIMITS)
    c.check(one(900, T0), T0, T0)
    t = T0 + 301 * MS  # gone quiet: the new source is locked on to, with its own seq and positions
    assert c.check(one(1, t, x=1.0, source="bridge:b:2"), t, t) == ""
    assert c.source == "bridge:b:2" and c.refused == 0


def test_a_sequence_going_backwards_is_refused_once_per_step_back():
    c = MocapCheck(LIMITS)
    assert c.check(one(10, T0), T0, T0) == ""
    assert c.check(one(10, T0 + 10 * MS), T0, T0) == ""  # a repeat is not a step back
    assert c.check(one(9, T0 + 20 * MS), T0, T0) == "mocap seq went backwards: 9 after 10 from bridge:a:1"
    assert c.check(one(10, T0 + 30 * MS), T0, T0) != ""  # still held (the verdict is latched) ...
    assert c.refused == 1  # ... but the restarted count is followed: 10 after 9 is no step back


def test_a_frame_dated_beyond_the_tolerance_is_refused():
    c = MocapCheck(LIMITS)
    assert c.check(one(1, T0 + 500 * MS), T0, T0) == ""  # at the tolerance: accepted
    c = MocapCheck(LIMITS)
    assert (
        c.check(one(1, T0 + 501 * MS), T0, T0) == "mocap frame dated 501 ms in the future (tolerance 500 ms)"
    )


def test_a_body_faster_than_physics_is_refused_and_noise_and_lost_bodies_are_not():
    c = MocapCheck(LIMITS)
    c.check(one(1, T0), T0, T0)
    assert c.check(one(2, T0 + 100 * MS, x=0.3), T0, T0) == ""  # 3 m/s over 100 ms
    assert c.check(one(3, T0 + 110 * MS, x=0.34), T0, T0) == ""  # 4 cm in 10 ms: within the noise slack
    assert c.check(one(4, T0 + 120 * MS, x=2.0, valid=False), T0, T0) == ""  # an invalid body is not checked
    assert c.check(one(5, T0 + 130 * MS, x=1.34), T0, T0) == ""  # nor compared with its lost pose
    assert c.check(one(6, T0 + 140 * MS, x=2.34), T0, T0) == "body r1 jumped 1.00 m in 10 ms (at most 3 m/s)"


def test_the_verdict_holds_until_a_second_of_plausible_frames_and_a_bad_frame_restarts_it():
    c = MocapCheck(LIMITS)
    t = T0
    assert c.check(one(1, t), t, t) == ""
    assert c.check(one(2, t + 600 * MS), t, t) != ""  # future-dated
    for k in range(3, 13):
        t += 100 * MS
        assert c.check(one(k, t), t, t) != "", k  # 0.1 .. 0.9 s of plausible frames (from the first)
    bad = one(13, t + 2_000 * MS)
    assert c.check(bad, t, t) != ""  # restarts the second
    for k in range(14, 24):
        t += 100 * MS
        assert c.check(one(k, t), t, t) != ""
    t += 100 * MS
    assert c.check(one(24, t), t, t) == "" and c.reason == ""
    assert c.refused == 2
