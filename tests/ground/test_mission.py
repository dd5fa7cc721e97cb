"""Mission control's state machine on a manual clock: every transition of its table, the signed heartbeat and
commands (checked by the agents' own MissionVerifier), and live success judged by sim.task's code."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np

from ground.mission import MissionControl, MissionParams, SuccessJudge, new_mission_id
from onboard import protocol
from onboard.config import load_mission
from onboard.protocol import MissionCommand, MissionSigner, MissionState, MissionVerifier, MocapFrame
from sim import task
from tests.ground.helpers import FLEET, ManualClock, write_files
from tests.messages import At, mission_state, mocap_frame

KEY = b"m" * 32
IDS = ("r1", "r2", "r3", "r4", "r5", "r6")
TARGETS = {"t1": (-0.5, 0.0), "t2": (0.5, 0.0)}
ALIVE = dict.fromkeys(IDS, "alive")


def ring(centre: tuple[float, float], n: int, radius: float) -> list[tuple[float, float]]:
    angles = [2 * math.pi * i / n for i in range(n)]
    return [(centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a)) for a in angles]


def frame(seq: int, t_ns: int, robots: list[tuple[float, float]], valid: bool = True) -> MocapFrame:
    """IDS at `robots` (all valid or all not), the two TARGETS; everything stands still."""
    return mocap_frame(seq, t_ns, {r: At(p, valid=valid) for r, p in zip(IDS, robots, strict=True)}, TARGETS)


ENCIRCLED = ring(TARGETS["t1"], 3, 0.2) + ring(TARGETS["t2"], 3, 0.2)  # on rho, evenly: both criteria pass
SPREAD = [(-1.0 + 0.4 * i, -1.0) for i in range(6)]
# Three robots bunched on one side of each target, within rho + D_thred and of each other: paper yes, strict no.
BUNCHED = [
    (t[0] + 0.2 * math.cos(a), t[1] + 0.2 * math.sin(a)) for t in TARGETS.values() for a in (-0.35, 0.0, 0.35)
]


class Harness:
    def __init__(self, tmp_path: Path, success: str = "paper", time_limit_s: float = 5.0, **params) -> None:
        files = write_files(tmp_path, 1, time_limit_s=time_limit_s, success=success)
        self.mission = load_mission(files.mission)
        self.clock = ManualClock()
        self.received: list[MissionCommand] = []
        self.events: list[tuple[str, str, bool]] = []
        self.states: list[MissionState] = []
        signer = MissionSigner(KEY, FLEET, sender="ground", clock=self.clock.now_ns)
        self.mc = MissionControl(
            self.mission,
            IDS,
            signer,
            self._agent_receives,
            self.clock,
            MissionParams(**params),
            on_event=lambda *e: self.events.append(e),
            on_state=self.states.append,
        )
        self.verifier = MissionVerifier(KEY, clock=self.clock.now_ns, fleet=FLEET)
        self.seq = 0

    def _agent_receives(self, payload: bytes) -> None:
        # What an agent does with every command: verify it (a replayed, stale or forged copy would raise).
        self.received.append(self.verifier.verify(payload))

    def commands(self) -> list[MissionCommand]:
        """The commands sent since the last call."""
        out, self.received[:] = list(self.received), []
        return out

    def feed(self, robots, valid: bool = True) -> None:
        self.seq += 1
        self.mc.on_frame(frame(self.seq, self.clock.now_ns(), robots, valid))

    def run_for(self, seconds: float, robots=None, health=ALIVE, step_s: float = 0.01) -> None:
        for _ in range(round(seconds / step_s)):
            if robots is not None:
                self.feed(robots)
            self.mc.tick(health, 100.0)
            self.clock.advance(step_s)

    def start(self) -> None:
        self.mc.arm("m-1")
        self.run_for(0.2, SPREAD)
        assert self.mc.state == "RUNNING"


def kinds(cmds: list[MissionCommand]) -> list[str]:
    return [c.kind for c in cmds]


def test_arm_sends_heartbeats_and_starts_once_every_robot_is_alive_and_tracked(tmp_path):
    h = Harness(tmp_path)
    assert h.mc.state == "IDLE"
    h.mc.arm("m-1")
    assert h.mc.state == "ARMED"
    h.run_for(0.5, SPREAD, health={**ALIVE, "r3": "stale"})
    cmds = h.commands()
    assert set(kinds(cmds)) == {"heartbeat"}
    assert 5 <= len(cmds) <= 6  # heartbeat.period_s = 0.1
    assert all(c.mission_id == "m-1" and c.sender == "ground" for c in cmds)
    h.run_for(0.2, SPREAD)  # r3 alive now
    assert h.mc.state == "RUNNING"
    cmds = h.commands()
    starts = [c for c in cmds if c.kind == "start"]
    assert len(starts) == 1
    assert dict(starts[0].params) == {"time_limit_s": 5.0, "success": "paper"}
    assert "heartbeat" in kinds(cmds)


def test_not_ready_within_the_timeout_aborts_and_names_the_missing_robots(tmp_path):
    h = Harness(tmp_path, ready_timeout_s=1.0)
    h.mc.arm("m-1")
    h.run_for(1.5, SPREAD, health={**ALIVE, "r2": "lost", "r5": "lost"})
    assert h.mc.state == "ABORTED"
    assert "r2, r5" in h.mc.reason
    assert "stop" in kinds(h.commands())
    h.run_for(1.0)
    assert set(kinds(h.commands())) <= {"stop"}  # no heartbeat after the end


def test_untracked_bodies_keep_it_armed(tmp_path):
    h = Harness(tmp_path)
    h.mc.arm("m-1")
    for _ in range(30):
        h.feed(SPREAD, valid=False)
        h.mc.tick(ALIVE)
        h.clock.advance(0.01)
    assert h.mc.state == "ARMED" and not h.mc.judgement.tracked


def test_ready_not_required_starts_at_once(tmp_path):
    h = Harness(tmp_path, require_ready=False)
    h.mc.arm()
    h.mc.tick({})
    assert h.mc.state == "RUNNING"
    assert h.mc.mission_id.startswith(f"{FLEET}-")


def test_paper_success_ends_the_mission_with_a_stop_and_freezes_the_elapsed_time(tmp_path):
    h = Harness(tmp_path)
    h.start()
    h.run_for(1.0, SPREAD)
    assert h.mc.state == "RUNNING"
    h.run_for(0.2, ENCIRCLED)
    assert h.mc.state == "SUCCEEDED"
    state = h.states[-1]
    assert state.success_paper and state.success_strict
    assert state.groups == {"r1": "t1", "r2": "t1", "r3": "t1", "r4": "t2", "r5": "t2", "r6": "t2"}
    elapsed = h.mc.elapsed_s()
    assert 1.0 <= elapsed <= 1.2 + 0.11  # judged once per policy period
    assert "stop" in kinds(h.commands())
    h.run_for(1.0)
    assert h.mc.elapsed_s() == elapsed


def test_the_strict_criterion_does_not_accept_robots_bunched_on_one_side(tmp_path):
    h = Harness(tmp_path, success="strict", time_limit_s=1.0)
    h.start()
    h.run_for(0.3, BUNCHED)
    assert h.mc.state == "RUNNING"
    assert h.mc.judgement.success_paper and not h.mc.judgement.success_strict
    h.run_for(1.0, BUNCHED)
    assert h.mc.state == "TIMED_OUT"


def test_the_time_limit_ends_an_unsuccessful_mission(tmp_path):
    h = Harness(tmp_path, time_limit_s=2.0)
    h.start()  # running for 0.2 s after this
    h.run_for(1.6, SPREAD)
    assert h.mc.state == "RUNNING"
    h.run_for(0.4, SPREAD)
    assert h.mc.state == "TIMED_OUT" and "time limit" in h.mc.reason
    assert "stop" in kinds(h.commands())


def test_a_frame_older_than_three_policy_periods_cannot_show_success(tmp_path):
    h = Harness(tmp_path)
    h.start()
    h.feed(ENCIRCLED)
    h.clock.advance(0.35)
    h.run_for(0.3)  # ticks, but no new frame
    assert h.mc.state == "RUNNING" and not h.mc.judgement.tracked


def test_estop_from_any_state_aborts_and_is_resent_freshly_signed(tmp_path):
    for setup in ("idle", "armed", "running", "succeeded"):
        h = Harness(tmp_path / setup)
        if setup == "armed":
            h.mc.arm("m-1")
        elif setup in ("running", "succeeded"):
            h.start()
            if setup == "succeeded":
                h.run_for(0.2, ENCIRCLED)
                assert h.mc.state == "SUCCEEDED"
        h.commands()
        h.mc.estop()
        h.run_for(1.0)
        assert h.mc.state == "ABORTED" and h.mc.reason == "operator e-stop"
        cmds = h.commands()  # each copy verifies: none is a replay of another
        assert set(kinds(cmds)) == {"estop"}, setup
        assert 5 <= len(cmds) <= 7  # at once, then every 0.1 s for resend_s = 0.5 s
        assert h.mc.settled


def test_operator_stop_aborts_a_running_mission(tmp_path):
    h = Harness(tmp_path)
    h.start()
    h.mc.stop()
    assert h.mc.state == "ABORTED" and h.mc.reason == "operator stop"
    assert kinds(h.commands())[-1] == "stop"
    h.mc.stop()  # nothing running: ignored, logged
    assert h.events[-1][0] == "warning"


def test_commands_of_another_sender_are_followed_and_our_own_ignored(tmp_path):
    h = Harness(tmp_path)
    other = MissionSigner(KEY, FLEET, sender="cli-42", clock=h.clock.now_ns)
    verifier = MissionVerifier(KEY, clock=h.clock.now_ns)
    h.mc.follow(verifier.verify(other.sign("start", "m-cli")))
    assert (h.mc.state, h.mc.mission_id) == ("RUNNING", "m-cli")
    h.run_for(0.3, SPREAD)
    beats = [c for c in h.commands() if c.kind == "heartbeat"]
    assert beats and all(c.mission_id == "m-cli" for c in beats)  # the station keeps the mission alive
    own = h.mc.signer.command("estop", "m-cli")
    h.mc.follow(own)
    assert h.mc.state == "RUNNING"
    h.mc.follow(verifier.verify(other.sign("stop", "m-cli")))
    assert h.mc.state == "ABORTED" and "stop from cli-42" in h.mc.reason
    h.mc.follow(verifier.verify(other.sign("estop", "m-cli")))
    assert h.mc.state == "ABORTED" and "estop from cli-42" in h.mc.reason


def test_a_lost_robot_is_logged_and_aborts_only_when_asked(tmp_path):
    for abort in (False, True):
        h = Harness(tmp_path / str(abort), abort_on_lost=abort)
        h.start()
        h.run_for(0.3, SPREAD, health={**ALIVE, "r4": "lost"})
        assert h.mc.state == ("ABORTED" if abort else "RUNNING")
        assert any("robot r4 lost" in e[1] for e in h.events)


def test_every_transition_is_an_event_and_every_state_validates_against_its_schema(tmp_path):
    h = Harness(tmp_path, time_limit_s=1.0)
    h.start()
    h.run_for(1.2, SPREAD)
    transitions = [e[1] for e in h.events if e[2]]
    assert [t.split(": ")[1] for t in transitions] == [
        "IDLE -> ARMED",
        "ARMED -> RUNNING",
        "RUNNING -> TIMED_OUT",
    ]
    validator = jsonschema.Draft202012Validator(protocol.SCHEMAS[MissionState.SCHEMA_NAME])
    assert len(h.states) >= 12  # every 0.1 s and at each transition
    for s in h.states:
        validator.validate(json.loads(protocol.encode(s)))
        assert protocol.decode_mission_state(protocol.encode(s)) == s
    assert [s.seq for s in h.states] == sorted({s.seq for s in h.states})


def test_the_judge_agrees_with_sim_task_on_random_layouts(tmp_path):
    mission = load_mission(write_files(tmp_path, 1).mission)
    judge = SuccessJudge(mission, IDS)
    rng = np.random.default_rng(3)
    agreed_success = 0
    for i in range(200):
        jitter = rng.normal(0, 0.03, size=(6, 2))
        robots = [tuple(np.add(p, j)) for p, j in zip(ENCIRCLED if i % 2 else SPREAD, jitter, strict=True)]
        j = judge(frame(i, 0, robots))
        rp = np.array([robots])
        tp = np.array([list(TARGETS.values())])
        groups = task.Assigner(6, 2)(rp, tp)
        assert j.success_paper == bool(task.success(rp, tp, groups, "paper")[0])
        assert j.success_strict == bool(task.success(rp, tp, groups, "strict")[0])
        agreed_success += j.success_paper
    assert 0 < agreed_success < 200  # the layouts cover both outcomes


def test_mission_ids_are_valid_and_sortable_by_time():
    a = new_mission_id("demo", 1_700_000_000_000_000_000)
    b = new_mission_id("demo", 1_700_000_000_001_000_000)
    assert a == "demo-20231114T221320.000Z" and a < b
    mission_state(1, 1, a, "IDLE", "paper", 5.0)  # accepted by the wire format
