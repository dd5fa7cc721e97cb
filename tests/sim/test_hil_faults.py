"""Fault acceptance on real HIL processes (`meca hil --faults`), judged from the MCAP flight log.

Each test flies one mission of seed 6 (a layout whose unfaulted mission succeeds in about 2-3 s) with one
fault file of deploy/faults and checks what the recorder saw: commands, statuses, mission states, liveliness
events, the plant's ground truth and the mocap frames. Times are the recorder's receive times (`log_time`, on
the clock every process shares) and the fault times that `meca hil --json` reports (`applied[].t_ns`, the
same clock). Bounds are the acceptance's own (100 ms, 500 ms); the rest allows for a loaded 2-core machine.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from mcap.reader import make_reader

from onboard import keys
from onboard.config import load_fleet
from onboard.errors import ProtocolError
from onboard.protocol import (
    MissionState,
    RobotCommand,
    RobotStatus,
    decode_mission_state,
    decode_robot_command,
    decode_robot_status,
    decode_signed_mission,
)
from tests.conftest import run_hil

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "deploy" / "models" / "meca_rg.onnx"
FAULTS = REPO / "deploy" / "faults"
FLEET = load_fleet(REPO / "deploy" / "fleet.yaml")
SEED = "6"
MS = 1_000_000
pytestmark = [
    pytest.mark.hil,
    pytest.mark.slow,
    pytest.mark.skipif(not MODEL.exists(), reason="no shipped model in deploy/models yet"),
]


@dataclass
class Flight:
    """The messages of one MCAP flight log that the fault tests look at, each with its log_time [ns]."""

    states: list[tuple[int, MissionState]] = field(default_factory=list)
    cmds: dict[str, list[tuple[int, RobotCommand]]] = field(default_factory=lambda: defaultdict(list))
    statuses: dict[str, list[tuple[int, RobotStatus]]] = field(default_factory=lambda: defaultdict(list))
    truth: list[tuple[int, dict]] = field(default_factory=list)
    alive: list[tuple[int, dict]] = field(default_factory=list)
    estops: list[int] = field(default_factory=list)  # signed e-stops
    stops: list[int] = field(default_factory=list)  # signed stops (the ground's verdict, sent to the agents)
    frames: list[int] = field(default_factory=list)  # mocap frames: their capture time t_ns

    @classmethod
    def read(cls, path: str | Path) -> Flight:
        fleet, f = FLEET.fleet, cls()
        with open(path, "rb") as fh:
            for _schema, channel, msg in make_reader(fh).iter_messages():
                topic, t = channel.topic, msg.log_time
                if channel.message_encoding != "json":
                    continue  # payloads that failed strict decoding, kept raw (the stray command)
                if topic == keys.mission_state(fleet):
                    f.states.append((t, decode_mission_state(msg.data)))
                elif topic == keys.mission(fleet):
                    try:
                        kind = decode_signed_mission(msg.data).command.kind
                        if kind == "estop":
                            f.estops.append(t)
                        elif kind == "stop":
                            f.stops.append(t)
                    except ProtocolError:
                        continue
                elif topic == keys.plant_truth(fleet):
                    f.truth.append((t, json.loads(msg.data)))
                elif topic == keys.mocap(fleet):
                    f.frames.append(msg.publish_time)  # the recorder's publish_time is the message's t_ns
                elif topic.endswith("/alive"):
                    f.alive.append((t, json.loads(msg.data)))
                elif topic.endswith("/cmd"):
                    c = decode_robot_command(msg.data)
                    f.cmds[c.robot_id].append((t, c))
                elif topic.endswith("/status"):
                    s = decode_robot_status(msg.data)
                    f.statuses[s.robot_id].append((t, s))
        return f

    @property
    def running_ns(self) -> int:
        return next(t for t, s in self.states if s.state == "RUNNING")

    @property
    def end_ns(self) -> int:
        """When the mission left RUNNING (its verdict)."""
        start = self.running_ns
        return next(t for t, s in self.states if t > start and s.state != "RUNNING")

    @property
    def final(self) -> MissionState:
        return self.states[-1][1]


def applied(summary: dict, kind: str) -> dict:
    (mission,) = summary["per_mission"]
    return next(a for a in mission["applied"] if a["kind"] == kind)


def moving(c: RobotCommand) -> bool:
    return abs(c.velocity_mps[0]) + abs(c.velocity_mps[1]) > 1e-9


def test_estop_mid_mission_zeroes_every_commanded_speed_within_100_ms(tmp_path):
    s = run_hil(tmp_path, "--missions", "1", "--seed", SEED, "--faults", str(FAULTS / "estop.yaml"))
    f = Flight.read(s["per_mission"][0]["mcap"])
    assert f.estops, "no signed e-stop in the flight log"
    estop = f.estops[0]
    assert 0 <= estop - applied(s, "estop")["t_ns"] < 100 * MS
    # Mid-mission: the mission was RUNNING until the e-stop ended it, and robots were moving just before.
    assert f.running_ns < estop <= f.end_ns
    assert f.final.state == "ABORTED" and "estop" in f.final.reason
    before = [c for cmds in f.cmds.values() for t, c in cmds if estop - 300 * MS <= t < estop]
    assert any(moving(c) for c in before), "no robot was moving when the e-stop came: the test shows nothing"
    for rid in (r.id for r in FLEET.enabled_robots):
        after = [(t, c) for t, c in f.cmds[rid] if t >= estop]
        first_zero = next(t for t, c in after if not moving(c) and c.mode == "estop")
        assert first_zero - estop <= 100 * MS, (
            f"{rid}: first zero command {(first_zero - estop) / MS:.0f} ms late"
        )
        late = [(t - estop) / MS for t, c in after if moving(c) and t > estop + 100 * MS]
        assert not late, f"{rid} still commanded to move this many ms after the e-stop: {late}"
        # The unsigned stray e-stop before it was not obeyed, only counted.
        counted = max(st.auth_rejected + st.malformed for _, st in f.statuses[rid])
        assert counted >= 1, f"{rid} did not count the stray command"


def test_killed_agent_is_flagged_lost_within_500_ms_braked_by_the_plant_and_the_others_fly_on(tmp_path):
    s = run_hil(tmp_path, "--missions", "1", "--seed", SEED, "--faults", str(FAULTS / "kill_agent.yaml"))
    f = Flight.read(s["per_mission"][0]["mcap"])
    kill, dead = applied(s, "kill_agent")["t_ns"], "r2"
    others = [r.id for r in FLEET.enabled_robots if r.id != dead]
    end = f.end_ns
    assert f.running_ns < kill and end - kill >= 1000 * MS, (
        "the mission must run on for a while after the kill"
    )
    # Its last words were sent before the kill (kill -9: no final zero command, no goodbye).
    assert max(m.t_ns for _, m in (*f.cmds[dead], *f.statuses[dead])) <= kill
    # The ground flags it lost: the station's mission state says so within 500 ms, and the recorder saw its
    # liveliness token go.
    flagged = next(t for t, st in f.states if t > kill and st.robots.get(dead) == "lost")
    assert flagged - kill <= 500 * MS, f"flagged lost {(flagged - kill) / MS:.0f} ms after the kill"
    gone = next(t for t, a in f.alive if a["role"] == "robot" and a["id"] == dead and not a["alive"])
    assert 0 <= gone - kill <= 500 * MS
    assert all(st.robots.get(r) != "lost" for t, st in f.states if flagged <= t < end for r in others)
    # The others fly on: commands at the policy rate, mode run, moving, until the mission's end.
    window = (kill + 300 * MS, end - 100 * MS)
    for rid in others:
        cmds = [c for t, c in f.cmds[rid] if window[0] <= t < window[1]]
        expected = (window[1] - window[0]) / (100 * MS)
        assert len(cmds) >= 0.8 * expected, f"{rid}: {len(cmds)} commands, expected about {expected:.0f}"
        assert all(c.mode == "run" for c in cmds) and any(moving(c) for c in cmds), rid
    # The plant brakes the dead robot once its last command is older than the base's timeout (0.3 s), while
    # the others are driven, and it comes to rest.
    truth = [(t, tr["robots"]) for t, tr in f.truth if kill < t < end]
    braking_from = next(t for t, robots in truth if robots[dead]["braking"])
    assert braking_from - kill <= 700 * MS
    settled = [robots for t, robots in truth if t >= kill + 1000 * MS]
    assert settled, "no ground truth recorded after the robot should have stopped"
    for robots in settled:
        vx, vy = robots[dead]["velocity_mps"]
        assert robots[dead]["braking"] and (vx * vx + vy * vy) ** 0.5 < 0.02
        assert sum(not robots[r]["braking"] for r in others) >= len(others) - 1


def test_300_ms_mocap_dropout_holds_every_agent_which_resume_and_the_mission_reaches_a_verdict(tmp_path):
    s = run_hil(tmp_path, "--missions", "1", "--seed", SEED, "--faults", str(FAULTS / "dropout.yaml"))
    f = Flight.read(s["per_mission"][0]["mcap"])
    drop = applied(s, "dropout")["t_ns"]
    # The recorder saw the hole in the mocap stream: frames captured 0.31 s apart (0.3 s of captures lost)
    # once the plant applied the fault.
    around = [t for t in f.frames if drop - 100 * MS <= t <= drop + 800 * MS]
    gap, gap_start, gap_end = max((b - a, a, b) for a, b in zip(around, around[1:], strict=False))
    assert gap >= 300 * MS and drop - 20 * MS <= gap_start <= drop + 150 * MS, (gap / MS, gap_start - drop)
    assert f.running_ns < gap_start and f.end_ns > gap_end, "the dropout must fall inside the mission"
    for rid in (r.id for r in FLEET.enabled_robots):
        # HOLD once the newest frame is older than 3 policy periods (0.3 s): at that deadline, or, when the
        # agent's loop woke late, as soon as the late frame showed the gap. Asserted on the commands (mode hold,
        # zero velocity, sent at once at real-time priority): the agent's status says it too, but at zenoh's
        # default priority and congestion control (drop), and one fresh-clone test run lacked the HOLD status
        # of a hold this short.
        cmds = [(t, c) for t, c in f.cmds[rid] if t > gap_start]
        hold = next(t for t, c in cmds if c.mode == "hold")
        assert not moving(next(c for t, c in cmds if t == hold))
        assert all(c.mode == "run" for t, c in cmds if t < hold), f"{rid} left RUNNING before the hold"
        assert hold - gap_start >= 290 * MS, f"{rid} held {(hold - gap_start) / MS:.0f} ms into the gap"
        assert hold <= gap_end + 200 * MS, f"{rid} held {(hold - gap_end) / MS:.0f} ms after the gap"
        # ... and RUNNING again at the next tick with the fresh frame: the policy drives it again.
        resumed = next(t for t, c in cmds if t > hold and c.mode == "run")
        assert resumed - gap_end <= 350 * MS, f"{rid} resumed {(resumed - gap_end) / MS:.0f} ms after the gap"
        assert any(moving(c) for t, c in cmds if t >= resumed)
        # Until the verdict: the ground sends its stop before it publishes the final mission state, so an
        # agent's STOPPED status can be logged just before end_ns.
        verdict = min([f.end_ns, *(t for t in f.stops if t > f.running_ns)])
        assert all(st.state in ("RUNNING", "HOLD") for t, st in f.statuses[rid] if gap_start < t < verdict)
    # The mission goes on through the dropout and reaches its verdict (success, or the time limit).
    assert any(st.state == "RUNNING" for t, st in f.states if t > gap_end)
    assert f.final.state in ("SUCCEEDED", "TIMED_OUT"), f.final
