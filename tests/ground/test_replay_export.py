"""`meca log replay` (recorded messages back onto zenoh with their timing) and `meca log export` (CSV per topic),
on flight logs recorded by real HIL missions."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from ground.export import csv_name, export_csv, flatten
from ground.flightlog.flight import read_flight
from ground.replay import ReplayError, ReplayOptions, replay
from onboard import keys, protocol
from onboard.clock import RealClock
from tests.conftest import REPO_ROOT, wait_until


def test_flatten_keys_lists_of_objects_by_their_id():
    obj = {"bodies": [{"id": "r1", "position_m": [1.0, 2.0], "valid": True}], "seq": 3, "g": {}, "v": None}
    assert flatten(obj) == {
        "bodies.r1.position_m.0": 1.0,
        "bodies.r1.position_m.1": 2.0,
        "bodies.r1.valid": True,
        "seq": 3,
        "g": "",
        "v": None,
    }
    assert csv_name("meca/demo/robot/r1/cmd") == "meca.demo.robot.r1.cmd.csv"
    assert (
        csv_name("/log") == "log.csv"
        and csv_name("meca/demo/mission", True) == "meca.demo.mission.rejected.csv"
    )


def test_export_writes_one_csv_per_topic_with_the_fields_as_columns(hil_flights, tmp_path):
    path = hil_flights.mcaps[0]
    flight = read_flight(path)
    written = export_csv(path, tmp_path / "csv")
    by_topic = {w.topic: w for w in written}
    assert "/scene" not in by_topic
    assert set(by_topic) == set(flight.counts) - {"/scene"}
    for topic, w in by_topic.items():
        assert w.rows == flight.counts[topic], topic
    with open(by_topic[keys.mocap("demo")].path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    first = min(range(len(rows)), key=lambda i: int(rows[i]["publish_time_ns"]))
    assert int(rows[first]["publish_time_ns"]) == flight.mocap.t_ns[0]
    j = flight.mocap.column("r1")
    assert float(rows[first]["bodies.r1.position_m.0"]) == flight.mocap.pos[0, j, 0]
    assert rows[first]["bodies.r1.valid"] in ("true", "false") and rows[first]["bodies.o1.kind"] == "obstacle"
    with open(by_topic[keys.robot_cmd("demo", "r1")].path, newline="") as fh:
        header = next(csv.reader(fh))
    assert header[:3] == ["log_time_ns", "publish_time_ns", "sequence"]
    assert {"mode", "velocity_mps.0", "velocity_mps.1", "t_ns", "robot_id"} <= set(header)


def test_export_reads_a_truncated_file_up_to_its_last_complete_record(hil_flights, tmp_path):
    data = hil_flights.mcaps[1].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    warnings: list[str] = []
    written = export_csv(cut, tmp_path / "csv", topics=["meca/*/mocap"], warnings=warnings)
    assert [w.topic for w in written] == [keys.mocap("demo")] and written[0].rows > 50
    assert written[0].rows == read_flight(cut).counts[keys.mocap("demo")]  # what the review reads of it
    assert any("incomplete" in w for w in warnings), warnings
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "onboard",
            "log",
            "export",
            str(cut),
            "--csv",
            str(tmp_path / "cli"),
            "--json",
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    files = json.loads(out.stdout)["files"]
    assert {f["topic"] for f in files} >= {keys.mocap("demo"), keys.mission_state("demo")}


def _collect(session, fleet: str) -> tuple[list, threading.Lock]:
    got: list[tuple[int, str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            got.append((time.time_ns(), str(sample.key_expr), bytes(sample.payload.to_bytes())))

    session.declare_subscriber(keys.all_under(fleet), on_sample)
    return got, lock


def test_replay_republishes_the_flight_with_its_timing_scaled_by_rate(hil_flights, zenoh_pair):
    path = hil_flights.mcaps[0]
    flight = read_flight(path)
    got, lock = _collect(zenoh_pair.listener, "replay")
    time.sleep(0.3)  # the subscription reaches the publishing peer
    t_start = time.time_ns()
    stats = replay(zenoh_pair.connector, path, ReplayOptions(rate=4.0, fleet="replay"), RealClock())
    t_end = time.time_ns()
    want = {
        keys.MOCAP: flight.counts[keys.mocap("demo")],
        keys.STATUS: sum(n for t, n in flight.counts.items() if t.endswith("/status")),
        keys.MISSION_STATE: flight.counts[keys.mission_state("demo")],
    }
    assert stats.sent == want and stats.skipped == 0
    assert wait_until(lambda: len(got) == sum(want.values()), 5.0), (len(got), want)
    with lock:
        mocap = [(t, protocol.decode_mocap_frame(p)) for t, k, p in got if k == keys.mocap("replay")]
    span_rec = (flight.mocap.log_ns[-1] - flight.mocap.log_ns[0]) * 1e-9
    span_rx = (mocap[-1][0] - mocap[0][0]) * 1e-9
    assert span_rx == pytest.approx(span_rec / 4.0, rel=0.15), (span_rx, span_rec)
    # Same frames in the same order, positions untouched, time stamps moved to the replay time.
    assert [f.seq for _, f in mocap] == flight.mocap.seq.tolist()
    j = flight.mocap.column("r1")
    assert np.array_equal([f.find("r1").position_m for _, f in mocap], flight.mocap.pos[:, j])
    assert all(t_start - 50_000_000 <= f.t_ns <= t_end for _, f in mocap)
    dt_rec = np.diff(flight.mocap.t_ns) / 4.0
    assert np.allclose(np.diff([f.t_ns for _, f in mocap]), dt_rec, atol=1.0)


def test_replay_refuses_a_fleet_whose_robots_are_alive(hil_flights, zenoh_pair):
    token = zenoh_pair.listener.liveliness().declare_token(keys.alive("replay", "robot", "r1"))
    try:
        time.sleep(0.3)
        with pytest.raises(ReplayError, match="live nodes"):
            replay(zenoh_pair.connector, hil_flights.mcaps[0], ReplayOptions(fleet="replay"), RealClock())
    finally:
        token.undeclare()
    with pytest.raises(ReplayError, match="never replayed"):
        ReplayOptions(topics=("mocap", "mission"))


def test_meca_log_replay_from_the_command_line(hil_flights, zenoh_pair, tmp_path):
    conf = tmp_path / "client.json5"
    conf.write_text(
        json.dumps(
            {
                "mode": "peer",
                "connect": {"endpoints": [f"tcp/127.0.0.1:{zenoh_pair.port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    got, lock = _collect(zenoh_pair.listener, "cli")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "onboard",
            "log",
            "replay",
            str(hil_flights.mcaps[0]),
            "--rate",
            "10",
            "--as-fleet",
            "cli",
            "--zenoh",
            str(conf),
            "--topics",
            "mocap,mission_state",
            "--end",
            "1.0",
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "sent" in out.stdout and "onto fleet cli" in out.stdout
    assert wait_until(lambda: len(got) > 50, 3.0), len(got)
    with lock:
        assert {k for _, k, _ in got} == {keys.mocap("cli"), keys.mission_state("cli")}
