"""The flight's columns (`ground.flightlog.columns`) hold exactly what the protocol's decoder reads from each
message, whatever bodies the frames list and in whatever order; what it refuses is counted per topic; and the
analysis' assignment shortcut and group errors follow their definitions frame by frame."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from ground.flightlog.analysis import INHERIT_ROWS, assign_frames, group_errors
from ground.flightlog.flight import read_flight
from onboard import keys, protocol
from sim.task import Assigner

FLEET = "dtest"
T0 = 1_700_000_000_000_000_000


def _write(path: Path, messages: list[tuple[str, bytes]]) -> None:
    """An MCAP file with one json channel per topic, the messages 10 ms apart (log time)."""
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=8192)
        w.start(profile="", library="test")
        schema = w.register_schema("x", "jsonschema", b"{}")
        channels: dict[str, int] = {}
        for i, (topic, payload) in enumerate(messages):
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "json", schema)
            t = T0 + i * 10_000_000
            w.add_message(channels[topic], t, payload, t, i)
        w.finish()


def _frames(rng: np.random.Generator, n: int) -> list[bytes]:
    """Frames with what the protocol allows: long ids, null velocities, lost bodies, numbers in every form
    repr writes (exponents, -0.0, integers), frames whose bodies change (one missing, a new one, another
    order), capture times out of order, and a frame without bodies."""
    ids = ["r1", "robot-with-a-long-id_0123456789", "t1", "o1"]
    kinds = ["robot", "robot", "target", "obstacle"]
    out = []
    for i in range(n):
        order = list(range(4))
        if 100 <= i < 120:
            order = [2, 0, 3, 1]  # the same bodies in another order
        elif 150 <= i < 160:
            order = [0, 2, 3]  # one body missing
        bodies = []
        for j in order:
            x = [rng.normal(), rng.normal() * 1e-6, -0.0, 0.0, 1.5e-9, 3.0, rng.normal() * 1e3][(i + j) % 7]
            vel = None if (i + j) % 3 == 0 else (float(rng.normal()), 0.0)
            valid = (i + j) % 5 != 0
            bodies.append(protocol.MocapBody(ids[j], kinds[j], (float(x), float(rng.normal())), vel, valid))
        if i >= 200:  # a body that joins late
            bodies.append(protocol.MocapBody("t2", "target", (0.5, -0.5), None, True))
        t = T0 + i * 10_000_000 + (30_000_000 if i % 50 == 7 else 0)  # some frames arrive late
        source = "bridge:test:1" if i % 4 else ""  # frames recorded before frames had a source lack it
        out.append(protocol.encode(protocol.MocapFrame(i, t, tuple(bodies), source=source)))
    out.append(protocol.encode(protocol.MocapFrame(n, T0 + n * 10_000_000, ())))
    return out


def _commands_and_statuses(rng: np.random.Generator, n: int) -> list[tuple[str, bytes]]:
    out = []
    for i in range(n):
        rid = ("r1", "robot-with-a-long-id_0123456789")[i % 2]
        v = (float(rng.normal()), [-0.0, 1e-05, 2.0][i % 3])
        mode = protocol.COMMAND_MODES[i % 4]
        t = T0 + 7 * i - (40 if i % 9 == 4 else 0)
        cmd = protocol.RobotCommand(i, t, rid, i % 5, v, mode)
        out.append((keys.robot_cmd(FLEET, rid), protocol.encode(cmd)))
        st = protocol.RobotStatus(
            i,
            t,
            rid,
            protocol.ROBOT_STATES[i % 6],
            None if i % 4 == 0 else float(rng.uniform(0, 50)),
            900.0,
            None if i % 3 == 0 else 2100.5,
            i,
            i % 2,
            0,
            "ab" * 32 if i % 2 else "",
        )
        out.append((keys.robot_status(FLEET, rid), protocol.encode(st)))
    return out


def _by_time(rows: list) -> list:
    return sorted(rows, key=lambda r: r[1].t_ns)  # stable: file order among equal times


def test_the_columns_equal_the_decoded_messages_whatever_bodies_the_frames_list(tmp_path):
    rng = np.random.default_rng(3)
    msgs = [(keys.mocap(FLEET), f) for f in _frames(rng, 300)] + _commands_and_statuses(rng, 200)
    path = tmp_path / "flight.mcap"
    _write(path, msgs)
    flight = read_flight(path)
    assert flight.undecodable == {} and flight.complete

    # The expectations, message by message with the protocol's decoder: (log time, message) in file order.
    logs = [T0 + i * 10_000_000 for i in range(len(msgs))]
    frames = _by_time(
        [(lg, protocol.decode_mocap_frame(p)) for lg, (t, p) in zip(logs, msgs, strict=True) if "mocap" in t]
    )
    m = flight.mocap
    assert m.ids == ["r1", "robot-with-a-long-id_0123456789", "t1", "o1", "t2"]
    assert m.kinds == ["robot", "robot", "target", "obstacle", "target"]
    assert m.t_ns.tolist() == [f.t_ns for _, f in frames] and (np.diff(m.t_ns) >= 0).all()
    assert m.seq.tolist() == [f.seq for _, f in frames] and m.log_ns.tolist() == [lg for lg, _ in frames]
    want_pos = np.full((len(frames), 5, 2), np.nan)
    want_valid = np.zeros((len(frames), 5), dtype=bool)
    for i, (_, f) in enumerate(frames):
        for b in f.bodies:
            want_pos[i, m.ids.index(b.id)] = b.position_m
            want_valid[i, m.ids.index(b.id)] = b.valid
    assert np.array_equal(m.pos.view(np.uint64), want_pos.view(np.uint64))  # bit for bit: -0.0 and NaN too
    assert np.array_equal(m.valid, want_valid)

    cmds: dict[str, list] = {}
    sts: dict[str, list] = {}
    for lg, (topic, payload) in zip(logs, msgs, strict=True):
        if topic.endswith("/cmd"):
            c = protocol.decode_robot_command(payload)
            cmds.setdefault(c.robot_id, []).append((lg, c))
        elif topic.endswith("/status"):
            s = protocol.decode_robot_status(payload)
            sts.setdefault(s.robot_id, []).append((lg, s))
    assert list(flight.commands) == list(cmds) and list(flight.status) == list(sts)
    for rid, rows in cmds.items():
        rows, c = _by_time(rows), flight.commands[rid]
        assert c.t_ns.tolist() == [x.t_ns for _, x in rows] and c.log_ns.tolist() == [lg for lg, _ in rows]
        assert c.mode.tolist() == [x.mode for _, x in rows]
        want = np.array([x.velocity_mps for _, x in rows])
        assert np.array_equal(c.velocity.view(np.uint64), want.view(np.uint64))
    for rid, rows in sts.items():
        rows, s = _by_time(rows), flight.status[rid]
        assert s.t_ns.tolist() == [x.t_ns for _, x in rows] and s.log_ns.tolist() == [lg for lg, _ in rows]
        assert s.state.tolist() == [x.state for _, x in rows]
        nan = float("nan")
        assert np.array_equal(
            s.mocap_age_ms,
            [nan if x.mocap_age_ms is None else x.mocap_age_ms for _, x in rows],
            equal_nan=True,
        )
        assert np.array_equal(
            s.latency_p99_us,
            [nan if x.latency_p99_us is None else x.latency_p99_us for _, x in rows],
            equal_nan=True,
        )
        assert s.model_sha256 == {x.model_sha256 for _, x in rows} - {""}
        assert (s.dropped, s.malformed, s.auth_rejected) == tuple(
            max(getattr(x, k) for _, x in rows) for k in ("dropped", "malformed", "auth_rejected")
        )


def test_valid_json_in_any_layout_is_read_and_what_the_decoder_refuses_is_counted_per_topic(tmp_path):
    rng = np.random.default_rng(5)
    frames = _frames(rng, 40)
    spaced = [json.dumps(json.loads(f)).encode() for f in frames[:5]]  # valid JSON, spaces after , and :
    reordered = []  # valid JSON, compact, each body's keys in reverse order
    for f in frames[5:8]:
        o = json.loads(f)
        o["bodies"] = [dict(reversed(list(b.items()))) for b in o["bodies"]]
        reordered.append(json.dumps(o, separators=(",", ":")).encode())
    bad = [frames[8][:-9], frames[9].replace(b'"position_m":[', b'"position_m":[01', 1), b"{}", b"not json"]
    bad += [frames[10].replace(b'"valid":true', b'"valid":tru', 1)]
    # JSON that json.loads reads but the protocol refuses: an unknown field, two bodies with one id
    o = json.loads(frames[11])
    o["extra"] = 1
    bad.append(json.dumps(o).encode())
    o = json.loads(frames[12])
    o["bodies"] = o["bodies"][:1] * 2
    bad.append(json.dumps(o).encode())
    cmds = [
        protocol.encode(protocol.RobotCommand(i, T0 + i, "r1", 0, (0.5, -0.5), mode="run")) for i in range(6)
    ]
    cmds += [
        json.dumps(json.loads(cmds[0]), indent=1).encode(),
        cmds[1].replace(b"0.5", b"+0.5", 1),
        b"[1, 2",
    ]
    state = protocol.MissionState(
        1, T0, "m1", "RUNNING", "paper", 10.0, 0.5, False, False, {}, {}, None, "running"
    )
    states = [protocol.encode(state), protocol.encode(state).replace(b'"paper"', b'"papers"', 1)]
    msgs = [(keys.mocap(FLEET), f) for f in frames[13:] + spaced + reordered + bad]
    msgs += [(keys.robot_cmd(FLEET, "r1"), c) for c in cmds]
    msgs += [(keys.mission_state(FLEET), s) for s in states]
    path = tmp_path / "mixed.mcap"
    _write(path, msgs)
    flight = read_flight(path)
    assert flight.undecodable == {
        keys.mocap(FLEET): len(bad),
        keys.robot_cmd(FLEET, "r1"): 2,
        keys.mission_state(FLEET): 1,
    }
    assert sum("could not be decoded" in w for w in flight.warnings) == 3
    assert flight.counts[keys.mocap(FLEET)] == len(frames) - 13 + len(spaced) + len(reordered) + len(bad)
    # The spaced and reordered frames are the frames they were made of.
    by_seq = {int(s): i for i, s in enumerate(flight.mocap.seq)}
    for f in [*frames[:8], *frames[13:]]:
        frame = protocol.decode_mocap_frame(f)
        i = by_seq[frame.seq]
        for b in frame.bodies:
            assert tuple(flight.mocap.pos[i, flight.mocap.column(b.id)].tolist()) == b.position_m
    assert flight.commands["r1"].t_ns.size == 7 and [s.seq for _, s in flight.mission_states] == [1]


def test_the_assignment_shortcut_equals_the_assigner_on_every_frame():
    rng = np.random.default_rng(11)
    f, n, k = 3000, 10, 2
    tp = np.cumsum(rng.normal(0.0, 0.002, (f, k, 2)), axis=0) + np.array([[0.8, 0.0], [-0.8, 0.0]])
    rp = tp[:, np.arange(n) % k] + np.cumsum(rng.normal(0.0, 0.01, (f, n, 2)), axis=0) * 0.3
    rp[1000:1100] = rp[999]  # a still stretch, then a jump
    rp[1100] += 0.5
    assigner = Assigner(n, k)
    dist = np.hypot(rp[:, :, None, 0] - tp[:, None, :, 0], rp[:, :, None, 1] - tp[:, None, :, 1])
    got = assign_frames(assigner, rp, tp, dist)
    want = np.concatenate([assigner(rp[s : s + 500], tp[s : s + 500]) for s in range(0, f, 500)])
    assert assigner.n_label_vectors >= INHERIT_ROWS  # the shortcut ran
    assert np.array_equal(got, want)


def test_group_errors_follow_their_definition_frame_by_frame():
    rng = np.random.default_rng(13)
    f, n, k, rho = 400, 7, 2, 0.4
    tp = rng.uniform(-1, 1, (f, k, 2))
    rp = rng.uniform(-1, 1, (f, n, 2))
    groups = rng.integers(-1, k, (f, n))
    rad_mean, rad_max, spc_mean, spc_max = group_errors(rp, tp, groups, rho)
    for i in range(f):
        for c in range(k):
            mem = np.flatnonzero(groups[i] == c)
            rel = rp[i, mem] - tp[i, c]
            err = np.abs(np.hypot(rel[:, 0], rel[:, 1]) - rho)
            if mem.size == 0:
                assert np.isnan(rad_mean[i, c]) and np.isnan(rad_max[i, c])
                continue
            assert rad_mean[i, c] == pytest.approx(err.mean()) and rad_max[i, c] == pytest.approx(err.max())
            if mem.size < 2:
                assert np.isnan(spc_mean[i, c])
                continue
            order = mem[np.argsort(np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2 * np.pi))]
            ring = rp[i, order]
            gaps = np.hypot(*(np.roll(ring, -1, axis=0) - ring).T)
            serr = np.abs(gaps - 2 * rho * np.sin(np.pi / mem.size))
            assert spc_mean[i, c] == pytest.approx(serr.mean()) and spc_max[i, c] == pytest.approx(serr.max())
