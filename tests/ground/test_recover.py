"""`meca log recover`: salvaging MCAP files cut at any byte, corrupt chunks, complete files, and a real recorder
process killed with SIGKILL mid-recording."""

from __future__ import annotations

import json
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import pytest
from mcap.reader import SeekingReader
from mcap.records import Channel
from mcap.writer import CompressionType, Writer

from ground.flightlog.reader import MCAP_MAGIC, Message, ReadState, read_records
from ground.flightlog.recover import RecoverError, recover
from onboard import keys, protocol
from onboard.cli import main as meca
from tests.conftest import free_port, wait_until
from tests.messages import robot_status


class Rec(NamedTuple):
    topic: str
    encoding: str
    schema: str | None
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def read_mcap(path: Path) -> tuple[list[Rec], dict[str, list[dict[str, str]]], Any]:
    """Messages in file order, metadata records by name, and the summary of a COMPLETE MCAP file (the seeking
    reader needs its footer and summary, so this also checks that the file was finished)."""
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None, f"{path} has no summary"
        msgs = [
            Rec(
                ch.topic,
                ch.message_encoding,
                None if schema is None else schema.name,
                m.log_time,
                m.publish_time,
                m.sequence,
                m.data,
            )
            for schema, ch, m in reader.iter_messages(log_time_order=False)
        ]
        meta: dict[str, list[dict[str, str]]] = {}
        for record in reader.iter_metadata():
            meta.setdefault(record.name, []).append(dict(record.metadata))
    return msgs, meta, summary


# --- Files made with the mcap writer, cut anywhere ----------------------------------------------------------


def write_sample(path: Path, n: int = 60, finish: bool = True) -> list[Rec]:
    """A small chunked MCAP file like the recorder's: 2 schemas, 3 channels (one schemaless), metadata,
    flushes every 10 messages; returns the messages written, in order."""
    f = open(path, "wb")  # noqa: SIM115 - left open on purpose when finish is False (a killed writer)
    w = Writer(f, chunk_size=16384, compression=CompressionType.ZSTD)  # a chunk per flush
    w.start(library="test")
    w.add_metadata("fleet", {"fleet": "lab1", "text": "fleet: lab1\n"})
    status = w.register_schema(
        "meca.RobotStatus", "jsonschema", json.dumps(protocol.SCHEMAS["meca.RobotStatus"]).encode()
    )
    frame = w.register_schema(
        "meca.MocapFrame", "jsonschema", json.dumps(protocol.SCHEMAS["meca.MocapFrame"]).encode()
    )
    channels = {
        "meca/lab1/robot/r1/status": (
            w.register_channel("meca/lab1/robot/r1/status", "json", status),
            "meca.RobotStatus",
        ),
        "meca/lab1/mocap": (
            w.register_channel("meca/lab1/mocap", "json", frame, {"rate_hz": "100"}),
            "meca.MocapFrame",
        ),
        "meca/lab1/other": (w.register_channel("meca/lab1/other", "json", 0), None),
    }
    written = []
    for i in range(n):
        topic = list(channels)[i % 3]
        cid, schema = channels[topic]
        t = 1_000_000_000 + i * 10_000_000
        data = json.dumps({"i": i, "t_ns": t, "pad": "x" * (i % 17)}).encode()
        w.add_message(cid, t + 5, data, t, i)
        written.append(Rec(topic, "json", schema, t + 5, t, i, data))
        if i % 10 == 9:
            w.flush()
        if i == n // 2:
            w.add_metadata("mission", {"rho_m": "0.2"})
    if finish:
        w.finish()
        f.close()
    else:
        f.flush()
        f.close()  # no summary, no footer: what a killed recorder leaves after its last flush
    return written


def record_ends(data: bytes) -> list[int]:
    """Offsets just past each top-level record of an MCAP file (framing only)."""
    pos, ends = len(MCAP_MAGIC), []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
        ends.append(pos)
        if opcode == 0x02:  # footer
            break
    return ends


@pytest.mark.slow
def test_recovers_every_message_of_the_complete_chunks_whatever_byte_the_file_ends_at(tmp_path):
    full = tmp_path / "full.mcap"
    written = write_sample(full)
    data = full.read_bytes()
    with open(full, "rb") as f:
        index = SeekingReader(f).get_summary().chunk_indexes
    # Messages per chunk, in file order (the writer fills chunks in order).
    ends = [ci.chunk_start_offset + ci.chunk_length for ci in index]
    assert len(ends) >= 6  # the file has enough chunks for the cuts to mean something
    boundaries = record_ends(data)
    cuts = sorted(
        {
            c
            for b in [len(MCAP_MAGIC), *boundaries]
            for c in range(b - 3, b + 4)
            if len(MCAP_MAGIC) <= c <= len(data)
        }
        | set(range(len(MCAP_MAGIC), len(data), 97))
    )
    cut_file, out = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    previous = 0
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        report = recover(cut_file, out)
        msgs, meta, _ = read_mcap(out)
        complete_chunks = sum(1 for e in ends if e <= cut)
        # Each chunk holds the messages of one flush (10 messages): all of the complete ones are recovered.
        expected = written[: 10 * complete_chunks]
        assert msgs == expected, f"cut at {cut} of {len(data)} bytes"
        assert report.messages == len(expected) >= previous
        previous = report.messages
        last_complete = max(b for b in [len(MCAP_MAGIC), *boundaries] if b <= cut)
        assert report.dropped_bytes == (0 if cut == len(data) else cut - last_complete), f"cut at {cut}"
        assert meta["recovery"][0]["recovered_messages"] == str(len(expected))
        if cut >= boundaries[1]:  # the fleet metadata record is complete
            assert meta["fleet"] == [{"fleet": "lab1", "text": "fleet: lab1\n"}]
    assert previous == len(written)


def test_complete_file_is_copied_with_everything_in_it(tmp_path):
    full, out = tmp_path / "full.mcap", tmp_path / "copy.mcap"
    written = write_sample(full)
    report = recover(full, out)
    msgs, meta, summary = read_mcap(out)
    _, meta_in, summary_in = read_mcap(full)
    assert msgs == written
    assert report.had_footer and report.dropped_bytes == 0 and report.partial_record is None
    assert (report.messages, report.channels, report.schemas, report.metadata) == (60, 3, 2, 2)
    assert {k: v for k, v in meta.items() if k != "recovery"} == meta_in
    assert sorted((s.name, s.encoding, s.data) for s in summary.schemas.values()) == sorted(
        (s.name, s.encoding, s.data) for s in summary_in.schemas.values()
    )
    assert sorted(
        (c.topic, c.message_encoding, tuple(c.metadata.items())) for c in summary.channels.values()
    ) == sorted(
        (c.topic, c.message_encoding, tuple(c.metadata.items())) for c in summary_in.channels.values()
    )
    assert "nothing was lost" in report.summary()


def test_unfinished_file_without_summary_is_completed(tmp_path):
    broken, out = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    written = write_sample(broken, n=45, finish=False)
    with open(broken, "rb") as f, pytest.raises(Exception):  # noqa: B017, PT011 - any error: it is unreadable
        SeekingReader(f).get_summary()
    report = recover(broken, out)
    msgs, _, _ = read_mcap(out)
    assert msgs == written[:40]  # the last 5 messages were never flushed
    assert not report.had_footer and report.partial_record is None
    assert "ends at a record boundary" in report.summary()


def test_corrupt_chunk_is_skipped_and_the_chunks_after_it_are_recovered(tmp_path):
    full, bad, out = tmp_path / "full.mcap", tmp_path / "bad.mcap", tmp_path / "out.mcap"
    written = write_sample(full)
    data = bytearray(full.read_bytes())
    with open(full, "rb") as f:
        second = SeekingReader(f).get_summary().chunk_indexes[1]
    middle = second.chunk_start_offset + second.chunk_length - 8  # inside its compressed records
    data[middle] ^= 0xFF
    bad.write_bytes(bytes(data))
    report = recover(bad, out)
    msgs, _, _ = read_mcap(out)
    assert report.bad_chunks == 1
    assert msgs == written[:10] + written[20:]
    assert "1 corrupt chunks" in report.summary()


def _read(path: Path, by_channel: bool) -> tuple[list[tuple], ReadState]:
    """(topic, log time, publish time, sequence, data) of every message the lenient reader gives, in file
    order (by channel, then file order, with by_channel), and what it found."""
    state = ReadState(size=0)
    buckets: dict[int, list[Message]] | None = {} if by_channel else None
    topics: dict[int, str] = {}
    out = []
    for record in read_records(path, state, buckets):
        if isinstance(record, Message):
            out.append(
                (topics[record.channel_id], *record[2:3], record.publish_time, record.sequence, record.data)
            )
        elif isinstance(record, Channel):
            topics[record.id] = record.topic
    for channel_id, msgs in (buckets or {}).items():
        out += [(topics[channel_id], m.log_time, m.publish_time, m.sequence, m.data) for m in msgs]
    return out, state


def test_the_reader_gives_the_messages_of_the_complete_chunks_whatever_byte_the_file_ends_at(tmp_path):
    full = tmp_path / "full.mcap"
    written = write_sample(full)
    data = full.read_bytes()
    with open(full, "rb") as f:
        ends = [
            ci.chunk_start_offset + ci.chunk_length for ci in SeekingReader(f).get_summary().chunk_indexes
        ]
    boundaries = [len(MCAP_MAGIC), *record_ends(data)]
    cut_file = tmp_path / "cut.mcap"
    for cut in sorted({len(MCAP_MAGIC), len(data), *(b + d for b in boundaries for d in (-1, 0, 1))}):
        if not len(MCAP_MAGIC) <= cut <= len(data):
            continue
        cut_file.write_bytes(data[:cut])
        expected = [(r.topic, r.log_time, r.publish_time, r.sequence, r.data) for r in written]
        expected = expected[: 10 * sum(1 for e in ends if e <= cut)]
        got, state = _read(cut_file, by_channel=False)
        assert got == expected, f"cut at {cut} of {len(data)} bytes"
        grouped, state_b = _read(cut_file, by_channel=True)
        assert grouped == sorted(
            expected, key=lambda m: list(dict.fromkeys(x[0] for x in expected)).index(m[0])
        )
        assert state == state_b
        last_complete = max(b for b in boundaries if b <= cut)
        assert state.dropped_bytes == (0 if cut == len(data) else cut - last_complete), f"cut at {cut}"
        assert (state.partial is None) == (cut in boundaries or cut > boundaries[-1]), f"cut at {cut}"
        assert state.complete == (cut == len(data)) and state.footer == (cut >= boundaries[-1])
        assert (state.damage() is None) == state.complete
    assert state.damage() is None


def test_a_chunk_that_fails_its_crc_is_skipped_by_the_reader_and_by_recover(tmp_path):
    full, bad, out = tmp_path / "full.mcap", tmp_path / "bad.mcap", tmp_path / "out.mcap"
    written = write_sample(full)
    data = bytearray(full.read_bytes())
    with open(full, "rb") as f:
        second = SeekingReader(f).get_summary().chunk_indexes[1]
    # The chunk's uncompressed_crc field (after the opcode, the length and the two time stamps, and the
    # uncompressed size): the records still decompress, only the check can tell.
    crc_at = second.chunk_start_offset + 9 + 8 + 8 + 8
    data[crc_at] ^= 0x01
    bad.write_bytes(bytes(data))
    got, state = _read(bad, by_channel=False)
    kept = written[:10] + written[20:]
    assert got == [(r.topic, r.log_time, r.publish_time, r.sequence, r.data) for r in kept]
    assert (state.bad_chunks, state.bad_records, state.partial) == (1, 0, None) and "CRC" in state.error
    assert not state.complete and "1 corrupt chunks" in state.damage()
    report = recover(bad, out)
    assert report.bad_chunks == 1 and read_mcap(out)[0] == kept


def test_a_file_that_is_not_mcap_is_a_one_line_cli_error(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecoverError, match="not an MCAP file"):
        recover(junk, tmp_path / "out.mcap")
    assert meca(["log", "recover", str(junk), "-o", str(tmp_path / "out.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not an MCAP file" in err
    assert not (tmp_path / "out.mcap").exists() and not (tmp_path / "out.mcap.partial").exists()


def test_cli_reports_recovered_and_lost_and_refuses_to_overwrite(tmp_path, capsys):
    full, cut, out = tmp_path / "full.mcap", tmp_path / "cut.mcap", tmp_path / "out.mcap"
    write_sample(full)
    data = full.read_bytes()
    boundaries = record_ends(data)
    cut.write_bytes(data[: boundaries[len(boundaries) // 2] + 50])
    assert meca(["log", "recover", str(cut), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("recovered ") and "messages on 3 channels" in text
    assert "the last 50 bytes were a partial" in text
    assert meca(["log", "recover", str(cut), "-o", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert meca(["log", "recover", str(cut), "-o", str(out), "--force", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["dropped_bytes"] == 50 and report["had_footer"] is False
    assert sum(report["per_topic"].values()) == report["messages"] > 0


# --- A real recorder process, killed ----------------------------------------------------------------------


def zenoh_listen_config(path: Path, port: int) -> Path:
    """A zenoh config for the recorder process: a peer listening on 127.0.0.1:port only, no scouting."""
    path.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "connect": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    return path


def start_recorder(
    repo_root: Path, tmp_path: Path, output: Path, port: int
) -> tuple[subprocess.Popen, queue.Queue]:
    config = zenoh_listen_config(tmp_path / "recorder.json5", port)
    cmd = [sys.executable, "-m", "onboard.cli", "log", "record", "--fleet", "deploy/fleet.yaml"]
    cmd += ["--mission", "deploy/mission.yaml", "-o", str(output), "--zenoh", str(config)]
    proc = subprocess.Popen(cmd, cwd=repo_root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    return proc, lines


@pytest.mark.slow
def test_sigkilled_recorder_process_loses_nothing_older_than_one_second(repo_root, tmp_path, zenoh_factory):
    import zenoh

    fleet = "demo"  # deploy/fleet.yaml's
    port = free_port()
    broken, fixed = tmp_path / "flight.mcap", tmp_path / "fixed.mcap"
    proc, lines = start_recorder(repo_root, tmp_path, broken, port)
    try:
        line = lines.get(timeout=60)
        assert line.startswith("recording meca/demo/**"), line
        session = zenoh_factory(connect_ports=(port,))
        qos = {"congestion_control": zenoh.CongestionControl.BLOCK, "reliability": zenoh.Reliability.RELIABLE}
        status_pub = session.declare_publisher(keys.robot_status(fleet, "r1"), **qos)
        mocap_pub = session.declare_publisher(keys.mocap(fleet), **qos)
        assert wait_until(
            lambda: status_pub.matching_status.matching and mocap_pub.matching_status.matching, 20
        )
        sent: list[int] = []  # publication time [ns] of status seq i
        period_s, t_start = 0.005, time.monotonic()
        for i in range(100_000):
            t = time.time_ns()
            status_pub.put(protocol.encode(robot_status(i, t, "r1", "RUNNING")))
            if i % 2 == 0:
                body = protocol.MocapBody("r1", "robot", (0.001 * i, 0.0), (0.2, 0.0), valid=True)
                mocap_pub.put(protocol.encode(protocol.MocapFrame(i // 2, t, (body,), source="test")))
            sent.append(t)
            if time.monotonic() - t_start > 4.2:
                break
            time.sleep(max(0.0, t_start + (i + 1) * period_s - time.monotonic()))
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert broken.read_bytes()[-len(MCAP_MAGIC) :] != MCAP_MAGIC  # really unfinished: no footer magic
    report = recover(broken, fixed)
    msgs, meta, _ = read_mcap(fixed)
    got = [
        protocol.decode_robot_status(m.data).seq for m in msgs if m.topic == keys.robot_status(fleet, "r1")
    ]
    must_have = [i for i, t in enumerate(sent) if t < kill_ns - 1_000_000_000]
    assert len(must_have) > 400
    assert got == list(range(len(got)))  # a gap-free prefix, in order
    assert len(got) >= len(must_have), (
        f"lost {len(must_have) - len(got)} messages older than 1 s before the kill"
    )
    frames = [m for m in msgs if m.topic == keys.mocap(fleet)]
    assert len(frames) >= len([i for i in must_have if i % 2 == 0])
    assert {"fleet", "mission", "model", "software", "recorder", "recovery"} <= set(meta)
    assert "recorder_end" not in meta  # it was killed before writing its end record
    assert report.messages == len(msgs)
    print(
        f"\nkill -9: published {len(sent)} statuses, recovered {len(got)}; {len(sent) - len(got)} lost, all "
        f"within {(kill_ns - sent[len(got)]) / 1e9 if len(got) < len(sent) else 0:.3f} s of the kill; "
        f"{report.dropped_bytes} bytes of partial record dropped"
    )
