"""A long finished flight log is read in two parts at once (`ground.flightlog.parts`): what that gives equals
what one walk over the file gives, field by field, also when the forked child fails, when chunks of either
half are corrupt and when a channel first appears in the second half; a file without a summary is read in
one walk."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from ground.flightlog import parts
from ground.flightlog.flight import read_flight
from ground.flightlog.reader import record_starts, summary_channels
from onboard import keys, protocol
from tests.ground.test_review_decode import FLEET, T0, _commands_and_statuses, _frames, _write


def _flight_messages() -> list[tuple[str, bytes]]:
    """Frames, commands and statuses interleaved; log events; a robot whose topics appear only in the second
    half; a frame that does not decode in each half; a mission state."""
    rng = np.random.default_rng(5)
    frames = _frames(rng, 400)
    frames[30] = frames[30].replace(b'"valid":', b'"valid":1', 1)
    frames[350] = frames[350].replace(b'"seq":', b'"seq":"x', 1)
    others = _commands_and_statuses(rng, 400)
    out: list[tuple[str, bytes]] = []
    for i, f in enumerate(frames):
        out.append((keys.mocap(FLEET), f))
        out += others[2 * i : 2 * i + 2]
        if i % 40 == 3:
            out.append(("/log", json.dumps({"level": 2 + i % 3, "message": f"event {i}"}).encode()))
        if i > 300 and i % 10 == 0:
            cmd = protocol.RobotCommand(i, T0 + i, "r9", 0, (0.1, 0.2), "run")
            out.append((keys.robot_cmd(FLEET, "r9"), protocol.encode(cmd)))
    return out


def _assert_same(a, b) -> None:
    for name in ("metadata", "warnings", "counts", "rejected", "undecodable", "first_log_ns", "last_log_ns"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.complete == b.complete and a.recovery == b.recovery
    assert a.mission_states == b.mission_states and a.mission_commands == b.mission_commands
    assert a.events == b.events
    ma, mb = a.mocap, b.mocap
    assert ma.ids == mb.ids and ma.kinds == mb.kinds
    for name in ("t_ns", "log_ns", "seq", "valid"):
        assert np.array_equal(getattr(ma, name), getattr(mb, name)), name
    assert np.array_equal(ma.pos.view(np.uint64), mb.pos.view(np.uint64))  # bit for bit, NaNs included
    assert list(a.commands) == list(b.commands) and list(a.status) == list(b.status)
    for rid, ca in a.commands.items():
        cb = b.commands[rid]
        for name in ("t_ns", "log_ns", "mode", "velocity"):
            assert np.array_equal(getattr(ca, name), getattr(cb, name)), (rid, name)
    for rid, sa in a.status.items():
        sb = b.status[rid]
        for name in ("t_ns", "log_ns", "state"):
            assert np.array_equal(getattr(sa, name), getattr(sb, name)), (rid, name)
        for name in ("mocap_age_ms", "latency_p99_us"):
            assert np.array_equal(getattr(sa, name), getattr(sb, name), equal_nan=True), (rid, name)
        for name in ("model_sha256", "dropped", "malformed", "auth_rejected"):
            assert getattr(sa, name) == getattr(sb, name), (rid, name)


@pytest.fixture
def two_parts(monkeypatch):
    """Every file of two chunks or more read in two parts, in this (threaded) test process too; the children
    started are listed."""
    started: list[object] = []
    real_start = parts.Forked.start

    def start(call):
        child = real_start(call)
        started.append(child)
        return child

    monkeypatch.setattr(parts, "PARALLEL_MIN_BYTES", 0)
    monkeypatch.setattr(parts, "_fork_ok", lambda: True)
    monkeypatch.setattr(parts.Forked, "start", staticmethod(start))
    return started


def _serial(path: Path, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(parts, "plan", lambda _path: None)
        return read_flight(path)


def test_two_parts_read_what_one_walk_reads_and_a_failed_child_changes_nothing(
    tmp_path, monkeypatch, two_parts
):
    path = tmp_path / "flight.mcap"
    _write(path, _flight_messages())
    serial = _serial(path, monkeypatch)
    assert "r9" in serial.commands and sum(serial.undecodable.values()) == 2  # the test's cases are there
    how = parts.plan(path)
    assert how is not None and keys.robot_cmd(FLEET, "r9") in {c.topic for c in how.channels.values()}
    assert how.split in {off for off, _op in record_starts(path)}
    _assert_same(read_flight(path), serial)
    assert len(two_parts) == 1 and two_parts[0] is not None

    parent, real_read = os.getpid(), parts.read_part

    def fails_in_the_child(*args):
        if os.getpid() != parent:
            raise RuntimeError("the child fails")
        return real_read(*args)

    monkeypatch.setattr(parts, "read_part", fails_in_the_child)
    _assert_same(read_flight(path), serial)  # the second part read here instead
    assert len(two_parts) == 2


def test_corrupt_chunks_in_either_half_give_the_warnings_of_one_walk(tmp_path, monkeypatch, two_parts):
    path = tmp_path / "flight.mcap"
    _write(path, _flight_messages())
    chunks = [off for off, op in record_starts(path) if op == 0x06]
    split = parts.plan(path).split
    first = next(c for c in chunks if c < split and c > chunks[0])
    second = next(c for c in reversed(chunks) if c > split)
    data = bytearray(path.read_bytes())
    for c in (first, second):
        data[c + 9 + 40 + 20] ^= (
            0x5A  # a byte of the compressed records: the chunk fails to inflate or its CRC
        )
    path.write_bytes(bytes(data))
    serial = _serial(path, monkeypatch)
    assert any("skipped 2 corrupt chunks" in w for w in serial.warnings)
    _assert_same(read_flight(path), serial)
    assert two_parts and two_parts[-1] is not None


def test_a_file_without_its_summary_is_read_in_one_walk(tmp_path, monkeypatch, two_parts):
    path = tmp_path / "flight.mcap"
    _write(path, _flight_messages())
    cut = tmp_path / "cut.mcap"
    starts = record_starts(path)
    cut.write_bytes(path.read_bytes()[: starts[len(starts) // 2][0] + 100])  # killed mid-chunk
    assert summary_channels(cut) is None and parts.plan(cut) is None
    flight = read_flight(cut)
    assert not flight.complete and any("the file ends inside a" in w for w in flight.warnings)
    assert not two_parts


def test_only_long_finished_files_in_a_process_without_other_threads_are_split(tmp_path):
    import threading

    path = tmp_path / "flight.mcap"
    _write(path, _flight_messages())
    assert path.stat().st_size < parts.PARALLEL_MIN_BYTES and parts.plan(path) is None
    stop = threading.Event()
    thread = threading.Thread(target=stop.wait)
    thread.start()
    try:
        assert not parts._fork_ok()  # another thread: no fork
    finally:
        stop.set()
        thread.join()
