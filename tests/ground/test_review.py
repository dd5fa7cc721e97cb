"""`meca log review`: the outcome recomputed from recorded frames equals the live verdict of real HIL missions,
contacts, HOLD/ESTOP episodes, truncated and recovered files, the figures and the benchmark log."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from ground.bench_flightlog import synthesize_flight
from ground.flightlog.flight import ReviewError, read_flight
from ground.flightlog.recover import recover
from ground.flightlog.report import format_report
from ground.flightlog.review import review
from ground.mission import SuccessJudge
from ground.recorder import FlightRecorder
from onboard import keys, protocol
from onboard.config import load_mission
from tests.conftest import REPO_ROOT, run_meca_json, wait_until
from tests.ground.conftest import ESTOP_MISSION
from tests.messages import mission_state, robot_status

FLEET = "rtest"


def _plant_contacts(path: Path) -> tuple[dict[str, int], set[frozenset[str]]]:
    """The sim plant's own contact counts and pairs (its last truth message in the file)."""
    last = None
    with path.open("rb") as fh:
        for _s, channel, msg in make_reader(fh).iter_messages():
            if channel.topic.endswith("/plant/truth"):
                last = json.loads(msg.data)
    assert last is not None, f"{path}: no plant truth recorded"
    kinds = ("robot_robot", "robot_obstacle", "robot_target")
    pairs = {frozenset(p.split("|")) for p in last.get("contact_pairs", {})}
    return {k: last["contacts"][k] for k in kinds}, pairs


# --- Real HIL recordings ------------------------------------------------------------------------------------


def test_review_verdict_equals_the_live_verdict_of_every_hil_mission(hil_flights):
    for i, (m, path) in enumerate(zip(hil_flights.missions, hil_flights.mcaps, strict=True)):
        r = review(path)
        v = r.mission
        assert v is not None and v.live is not None, path
        # The live verdict as meca hil's own observer saw it, and as the recorded mission states hold it.
        assert v.live["state"] == m["state"]
        assert (v.live["success_paper"], v.live["success_strict"]) == (
            m["success_paper"],
            m["success_strict"],
        )
        assert (r.outcome, r.outcome_strict) == (m["success_paper"], m["success_strict"]), format_report(r)
        assert v.review_state == m["state"]
        assert v.agree is True and v.disagreements == [], v.disagreements
        # Every RUNNING state (about 10 Hz) and the verdict; the e-stopped mission runs only 0.3 s.
        assert v.live_checks["states"] >= (2 if i == ESTOP_MISSION else 10), v.live_checks
        assert v.live_checks["reproduced"] == v.live_checks["states"], v.live_checks
        assert len(r.robots) == 6 and r.model_sha256 and r.model_sha256_reported == [r.model_sha256]
        for rb in r.robots:  # the states each robot reported, in the state machine's order
            assert "RUNNING" in rb["states"], rb["states"]
            assert rb["states"] == sorted(rb["states"], key=protocol.ROBOT_STATES.index), rb["states"]
        assert r.complete and r.warnings == [], r.warnings
        m = r.mocap
        assert 50.0 < m["rate_hz"] < 101.0 and m["rate_hz"] == pytest.approx((m["frames"] - 1) / m["span_s"])
        assert m["frames_missing"] >= 0 and r.latency_ms_p99 is not None and 0 < r.latency_ms_p99 < 200


def test_review_flags_equal_the_live_judge_on_every_recorded_frame(hil_flights):
    """Frame by frame, independently decoded with onboard.protocol, ground.mission.SuccessJudge (the live
    judge) gives the review's flags and assignment."""
    path = hil_flights.mcaps[0]
    r = review(path)
    judge = SuccessJudge(load_mission(hil_flights.mission_file), [rb["id"] for rb in r.robots])
    by_seq = {int(s): i for i, s in enumerate(r.flight.mocap.seq)}
    fa = r.frames
    checked = succeeded = 0
    with path.open("rb") as fh:
        for _s, _channel, msg in make_reader(fh).iter_messages(topics=[keys.mocap("demo")]):
            frame = protocol.decode_mocap_frame(msg.data)
            i = by_seq[frame.seq]
            live = judge(frame)
            assert live.tracked == fa.tracked[i]
            assert live.success_paper == bool(fa.success_paper[i].all() and fa.tracked[i]), frame.seq
            assert live.success_strict == bool(fa.success_strict[i].all() and fa.tracked[i]), frame.seq
            if live.tracked:
                assert [live.groups[rid] for rid in judge.robot_ids] == [r.targets[g] for g in fa.groups[i]]
                got = np.array([frame.find(rid).position_m for rid in judge.robot_ids])
                assert np.array_equal(got, fa.robots[i])
            checked += 1
            succeeded += live.success_paper
    assert checked == fa.t_s.size > 100


def test_recordings_where_the_plant_saw_contacts_report_them(hil_flights):
    found = 0
    for path in hil_flights.mcaps:
        counts, pairs = _plant_contacts(path)
        r = review(path)
        reviewed = {frozenset((e["a"], e["b"])) for e in r.contact_events}
        if sum(counts.values()) and reviewed & pairs:
            found += 1
            assert sum(r.contacts.values()) == len(r.contact_events) > 0
            assert min(r.min_separation_by_kind_m[k] for k in r.contacts if r.contacts[k]) < 0.0
            assert "contacts  " in format_report(r)
    assert found, "no HIL recording had a contact the plant and the review agree on (crowded arena)"


def test_estop_mission_shows_an_estop_episode_of_every_robot_that_recorded_one(hil_flights):
    path = hil_flights.mcaps[ESTOP_MISSION]
    r = review(path)
    assert r.mission.review_state == r.mission.live["state"] == "ABORTED" and r.mission.agree
    flight = r.flight
    sent = sorted(c.t_ns for _, c in flight.mission_commands if c is not None and c.kind == "estop")
    assert sent
    t_estop = (sent[0] - r.t0_ns) * 1e-9  # when `meca mission estop` sent it
    # The ground station stops recording right after an e-stop: the robots whose estop command (sent at
    # once by the agent) made it into the file must show an ESTOP episode from that command on.
    first_estop = {
        rid: (c.t_ns[c.mode == "estop"][0] - r.t0_ns) * 1e-9
        for rid, c in flight.commands.items()
        if (c.mode == "estop").any()
    }
    assert first_estop, "no robot's estop command was recorded"
    estops = {e["robot"]: e for e in r.episodes if e["state"] == "ESTOP"}
    assert set(first_estop) <= set(estops)
    for rid, e in estops.items():  # (how fast agents react is tests/sim/test_hil.py's business)
        # A robot whose estop command did not make it into the file shows the episode from its ESTOP status.
        sent = first_estop.get(rid)
        assert sent is not None or "ESTOP" in flight.status[rid].state.tolist(), (rid, e)
        assert sent is None or e["start_s"] <= sent + 1e-9, (rid, e, sent)
        assert t_estop - 0.01 <= e["start_s"] <= t_estop + 1.0, (rid, e, t_estop)
        assert e["open"]  # latched until the end of the file


def test_a_truncated_file_is_reviewed_with_a_warning_not_a_traceback(hil_flights, tmp_path):
    full = hil_flights.mcaps[0]
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = review(cut)
    assert not r.complete
    assert any("ends inside" in w for w in r.warnings), r.warnings
    assert 0 < r.mocap["frames"] < review(full).mocap["frames"]
    if r.mission.live is None:  # the cut took the terminal mission state: judged on the frames there are
        assert r.mission.agree is None and r.mission.review_state in ("INCOMPLETE", "SUCCEEDED")
        assert any("no terminal mission state" in n for n in r.mission.notes)
    else:
        assert r.mission.review_state == r.mission.live["state"] and r.mission.agree
    out = subprocess.run(
        [sys.executable, "-m", "onboard", "log", "review", str(cut)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert (
        "Traceback" not in out.stderr and "WARNING" in out.stdout and "INCOMPLETE (truncated)" in out.stdout
    )

    fixed = tmp_path / "fixed.mcap"
    recover(cut, fixed)
    rr = review(fixed)
    assert rr.complete and rr.recovery is not None and rr.mocap["frames"] == r.mocap["frames"]
    assert any("recovered from" in w for w in rr.warnings), rr.warnings


def test_a_corrupt_chunk_is_skipped_with_a_warning(hil_flights, tmp_path):
    data = bytearray(hil_flights.mcaps[0].read_bytes())
    flight = read_flight(hil_flights.mcaps[0])
    # Scribble over the middle of the file's middle chunk (inside its compressed data: the middle of the file
    # may fall between chunks, on message indexes the reader does not need).
    with hil_flights.mcaps[0].open("rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunk = chunks[len(chunks) // 2]
    assert chunk.chunk_length > 1000, chunk
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid : mid + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    r = review(bad)
    assert any("corrupt chunks" in w or "ends inside" in w for w in r.warnings), r.warnings
    assert r.mocap["frames"] < flight.mocap.t_ns.size


def test_the_columns_hold_what_the_protocol_decoder_reads_from_each_message(hil_flights):
    """Every message of a real recording, read with mcap's own reader and decoded one by one with
    onboard.protocol, is in the flight's columns: frame by frame, command by command, status by status."""
    path = hil_flights.mcaps[1]
    flight = read_flight(path)
    assert flight.undecodable == {} and flight.complete
    frames, commands, statuses, states = [], {}, {}, []
    with path.open("rb") as fh:
        for _s, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
            try:
                kind = keys.parse(channel.topic).topic if channel.message_encoding == "json" else None
            except keys.KeyExprError:  # /scene, /log, the recorder's alive channel
                continue
            if kind == keys.MOCAP:
                frames.append((msg.log_time, protocol.decode_mocap_frame(msg.data)))
            elif kind == keys.CMD:
                c = protocol.decode_robot_command(msg.data)
                commands.setdefault(c.robot_id, []).append((msg.log_time, c))
            elif kind == keys.STATUS:
                st = protocol.decode_robot_status(msg.data)
                statuses.setdefault(st.robot_id, []).append((msg.log_time, st))
            elif kind == keys.MISSION_STATE:
                states.append((msg.log_time, protocol.decode_mission_state(msg.data)))
    m = flight.mocap
    frames.sort(key=lambda x: x[1].t_ns)
    assert m.t_ns.tolist() == [f.t_ns for _, f in frames] and m.seq.tolist() == [f.seq for _, f in frames]
    assert m.log_ns.tolist() == [log for log, _ in frames]
    assert m.ids == list(dict.fromkeys(b.id for _, f in frames for b in f.bodies))
    for i, (_, f) in enumerate(frames):
        present = {b.id for b in f.bodies}
        for b in f.bodies:
            j = m.column(b.id)
            assert m.kinds[j] == b.kind and tuple(m.pos[i, j].tolist()) == b.position_m
            assert m.valid[i, j] == b.valid
        absent = [j for j, b in enumerate(m.ids) if b not in present]
        assert np.isnan(m.pos[i, absent]).all() and not m.valid[i, absent].any()
    assert flight.commands.keys() == commands.keys() and flight.status.keys() == statuses.keys()
    for rid, rows in commands.items():
        rows.sort(key=lambda x: x[1].t_ns)
        c = flight.commands[rid]
        assert c.t_ns.tolist() == [x.t_ns for _, x in rows] and c.log_ns.tolist() == [lg for lg, _ in rows]
        assert c.mode.tolist() == [x.mode for _, x in rows]
        assert [tuple(v) for v in c.velocity.tolist()] == [x.velocity_mps for _, x in rows]
    for rid, rows in statuses.items():
        rows.sort(key=lambda x: x[1].t_ns)
        st = flight.status[rid]
        assert st.t_ns.tolist() == [x.t_ns for _, x in rows] and st.state.tolist() == [
            x.state for _, x in rows
        ]
        want_age = [np.nan if x.mocap_age_ms is None else x.mocap_age_ms for _, x in rows]
        assert np.array_equal(st.mocap_age_ms, want_age, equal_nan=True)
        assert st.model_sha256 == {x.model_sha256 for _, x in rows} - {""}
        assert st.dropped == max(x.dropped for _, x in rows)
    assert flight.mission_states == sorted(states, key=lambda x: x[1].t_ns)


def test_review_json_and_plots_from_the_command_line(hil_flights, tmp_path):
    path = hil_flights.mcaps[0]
    png = tmp_path / "fig" / "flight.png"
    out = subprocess.run(
        [sys.executable, "-m", "onboard", "log", "review", str(path), "--json", "--plot", str(png)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    for key in (
        "duration_s",
        "outcome",
        "outcome_strict",
        "robots",
        "min_separation_m",
        "contacts",
        "latency_ms_p99",
        "live",
        "agree",
        "time_to_encircle_s",
        "mocap",
        "episodes",
        "warnings",
    ):
        assert key in data, key
    assert data["outcome"] == hil_flights.missions[0]["success_paper"]
    assert data["plots"] == [str(png), str(png.with_name("flight_timeseries.png"))]
    _assert_figure(png, (7.4, 8.0), contacts=bool(data["contact_events"]))
    _assert_figure(png.with_name("flight_timeseries.png"), (9.5, 10.0), contacts=False)


def _assert_figure(path: Path, size_in: tuple[float, float], contacts: bool) -> None:
    """The PNG has the figure's size at 110 dpi and shows content: many colours, a good share of non-white
    pixels, and the red contact crosses when there are contacts."""
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.shape[:2] == (round(size_in[0] * 110), round(size_in[1] * 110)), img.shape
    rgb = (img[..., :3] * 255).astype(np.uint8)
    non_white = (rgb < 245).any(axis=2).mean()
    colours = np.unique(rgb.reshape(-1, 3) // 16, axis=0).shape[0]
    assert non_white > 0.04 and colours > 30, (non_white, colours)
    if contacts:
        red = (rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
        assert red.sum() > 20, red.sum()


# --- Constructed recordings ---------------------------------------------------------------------------------


def test_two_robots_overlapping_in_a_recorded_flight_are_one_contact_and_a_hold_is_an_episode(
    zenoh_pair, tmp_path
):
    """Frames recorded by the real FlightRecorder: r1 and r2 overlap by 1 cm for 0.2 s; r3 reports HOLD."""
    import zenoh

    path = tmp_path / "contact.mcap"
    rec = FlightRecorder(zenoh_pair.listener, FLEET, path, {}, flush_interval_s=0.1)
    rec.start()
    pubs = {
        k: zenoh_pair.connector.declare_publisher(
            k, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
        )
        for k in (keys.mocap(FLEET), keys.robot_status(FLEET, "r3"), keys.mission_state(FLEET))
    }
    assert wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 10.0)
    t0 = time.time_ns()
    dt = 10_000_000
    for i in range(100):
        t = t0 + i * dt
        gap = -0.01 if 40 <= i < 60 else 0.2
        bodies = (
            protocol.MocapBody("r1", "robot", (0.0, 0.0), velocity_mps=None, valid=True),
            protocol.MocapBody("r2", "robot", (0.1 + gap, 0.0), velocity_mps=None, valid=True),
            protocol.MocapBody("r3", "robot", (0.0, 0.8), velocity_mps=None, valid=True),
            protocol.MocapBody("t1", "target", (-0.8, -0.8), velocity_mps=None, valid=True),
        )
        pubs[keys.mocap(FLEET)].put(protocol.encode(protocol.MocapFrame(i, t, bodies, source="test")))
        if i % 20 == 0:
            state = "HOLD" if 20 <= i < 60 else "RUNNING"
            pubs[keys.robot_status(FLEET, "r3")].put(protocol.encode(robot_status(i, t, "r3", state)))
        if i % 10 == 0:
            st = "TIMED_OUT" if i == 90 else "RUNNING"
            ms = mission_state(i, t, "m1", st, "paper", 0.9, elapsed_s=i * 0.01, reason="test")
            pubs[keys.mission_state(FLEET)].put(protocol.encode(ms))
    assert wait_until(lambda: rec.counts().get(keys.mocap(FLEET), 0) == 100, 10.0)
    rec.close()
    r = review(path)
    assert [(e["kind"], e["a"], e["b"], e["frames"]) for e in r.contact_events] == [
        ("robot_robot", "r1", "r2", 20)
    ]
    ev = r.contact_events[0]
    assert ev["min_gap_m"] == pytest.approx(-0.01, abs=1e-9) and ev["t_s"] == pytest.approx(0.4, abs=1e-6)
    assert r.contacts == {"robot_robot": 1, "robot_obstacle": 0, "robot_target": 0}
    assert r.min_separation_m == pytest.approx(-0.01, abs=1e-9)
    assert [(e["robot"], e["state"]) for e in r.episodes] == [("r3", "HOLD")]
    assert r.episodes[0]["start_s"] == pytest.approx(0.2, abs=1e-6)
    assert r.episodes[0]["end_s"] == pytest.approx(0.6, abs=1e-6)
    assert r.mission.live["state"] == "TIMED_OUT" and r.outcome is False and r.mission.agree is True
    assert any("no status messages from r1" in w for w in r.warnings)


def test_a_file_that_is_not_mcap_is_a_review_error(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ReviewError, match="not an MCAP file"):
        review(bad)
    with pytest.raises(ReviewError, match="no such file"):
        review(tmp_path / "missing.mcap")


@pytest.mark.slow
def test_the_benchmark_flight_is_reviewed_like_its_live_judge_saw_it(tmp_path):
    path = tmp_path / "bench.mcap"
    info = synthesize_flight(path, minutes=0.5, robots=6, targets=2)
    r = review(path)
    assert r.mission.live["state"] == info["live_state"] and r.mission.agree is True, r.mission.disagreements
    assert r.mission.live_checks["reproduced"] == r.mission.live_checks["states"] > 250
    assert [(e["kind"], e["a"], e["b"]) for e in r.contact_events] == [("robot_robot", "r1", "r2")]
    assert [(e["robot"], e["state"]) for e in r.episodes] == [("r5", "HOLD")]
    assert r.mocap["frames"] == info["frames"] and r.mocap["frames_missing"] > 0
    assert "r4" in r.mocap["bodies_lost"]


@pytest.mark.slow
def test_meca_bench_review_reports_the_timings(tmp_path):
    data = run_meca_json("bench", "review", "--minutes", "0.1", "--robots", "6", "--json")
    assert data["cli_rc"] == 0 and data["agree"] is True
    for key in ("read_s", "analyse_s", "report_s", "cli_s", "loadavg", "messages"):
        assert key in data
    assert data["messages"] > 1000 and 0 < data["read_s"] < data["cli_s"]
