"""A mocap body's optional heading (`yaw_rad`): it round-trips, a body without it reads as None and encodes to
the bytes frames had before bodies carried it, its range is [-pi, pi], and the committed recording (made
before it existed) still decodes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard import protocol
from onboard.protocol import MocapBody, MocapFrame, RawBody, RawMocapFrame, WireError

# Canonical bytes of frames as they were encoded before bodies had a heading.
OLD_FRAME = (
    b'{"bodies":[{"id":"r1","kind":"robot","position_m":[0.5,-0.25],"valid":true,"velocity_mps":[0.1,0.0]},'
    b'{"id":"o1","kind":"obstacle","position_m":[0.4,0.3],"valid":true,"velocity_mps":null}],'
    b'"seq":3,"source":"bridge:lab:1","t_ns":7,"v":1}'
)
OLD_RAW = b'{"bodies":[{"name":"Robot One","position_m":[1.0,2.0]}],"seq":1,"t_ns":2,"v":1}'
LOG = Path(__file__).resolve().parents[1] / "data" / "flight-demo-v1.mcap"

yaws = st.floats(-math.pi, math.pi, allow_nan=False)


def frame(yaw: float | None) -> MocapFrame:
    bodies = (
        MocapBody("r1", "robot", (0.5, -0.25), (0.1, 0.0), True, yaw),
        MocapBody("o1", "obstacle", (0.4, 0.3), None, True),
    )
    return MocapFrame(3, 7, bodies, source="bridge:lab:1")


def edited(payload: bytes, edit) -> bytes:
    obj = json.loads(payload)
    edit(obj)
    return json.dumps(obj).encode()


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -math.pi / 2, math.pi, -math.pi, 1e-300, -2.5])
def test_a_body_with_a_yaw_round_trips(yaw):
    f = frame(yaw)
    payload = protocol.encode(f)
    assert b'"yaw_rad":' in payload
    got = protocol.decode_mocap_frame(payload)
    assert got == f and got.find("r1").yaw_rad == yaw and got.find("o1").yaw_rad is None
    raw = RawMocapFrame(1, 2, (RawBody("Robot One", (1.0, 2.0), yaw),))
    assert protocol.decode_raw_mocap_frame(protocol.encode(raw)).bodies[0].yaw_rad == yaw


@settings(max_examples=200, deadline=None)
@given(yaws)
def test_any_yaw_in_range_round_trips_exactly(yaw):
    assert protocol.decode_mocap_frame(protocol.encode(frame(yaw))).find("r1").yaw_rad == yaw


def test_a_body_without_a_yaw_reads_as_none_and_encodes_to_the_old_bytes():
    old = protocol.decode_mocap_frame(OLD_FRAME)
    assert [b.yaw_rad for b in old.bodies] == [None, None]
    assert protocol.encode(old) == OLD_FRAME
    assert protocol.encode(frame(None)) == OLD_FRAME  # built in code, left out on the wire
    raw = protocol.decode_raw_mocap_frame(OLD_RAW)
    assert raw.bodies[0].yaw_rad is None and protocol.encode(raw) == OLD_RAW
    assert protocol.encode(RawMocapFrame(1, 2, (RawBody("Robot One", (1.0, 2.0)),))) == OLD_RAW
    # An explicit null is the same as none.
    nulled = edited(OLD_FRAME, lambda o: o["bodies"][0].update(yaw_rad=None))
    assert protocol.encode(protocol.decode_mocap_frame(nulled)) == OLD_FRAME


@pytest.mark.parametrize("bad", [3.2, -3.2, 1e9, "1.0", True, [0.0]])
def test_a_yaw_out_of_range_or_of_the_wrong_type_is_rejected_with_its_path(bad):
    payload = edited(OLD_FRAME, lambda o: o["bodies"][0].update(yaw_rad=bad))
    with pytest.raises(WireError, match=r"\$\.bodies\[0\]\.yaw_rad") as exc:
        protocol.decode_mocap_frame(payload)
    assert exc.value.reason == "malformed"
    raw = edited(OLD_RAW, lambda o: o["bodies"][0].update(yaw_rad=bad))
    with pytest.raises(WireError, match=r"\$\.bodies\[0\]\.yaw_rad"):
        protocol.decode_raw_mocap_frame(raw)
    with pytest.raises(WireError, match="malformed|yaw_rad"):  # the non-JSON literal NaN
        protocol.decode_mocap_frame(OLD_FRAME.replace(b'"valid":true,', b'"valid":true,"yaw_rad":NaN,', 1))
    if isinstance(bad, float):
        with pytest.raises(WireError, match="yaw_rad"):  # a sender is stopped too
            protocol.encode(frame(bad))


def test_the_schemas_make_yaw_optional_and_bound_it():
    for name, cls in (("MocapBody", MocapFrame), ("RawBody", RawMocapFrame)):
        schema = protocol.SCHEMAS[cls.SCHEMA_NAME]
        body = schema["$defs"][name]
        assert "yaw_rad" in body["properties"] and "yaw_rad" not in body.get("required", [])
        validator = jsonschema.Draft202012Validator(schema)
        assert validator.is_valid(json.loads(OLD_FRAME if cls is MocapFrame else OLD_RAW))
    validator = jsonschema.Draft202012Validator(protocol.SCHEMAS[MocapFrame.SCHEMA_NAME])
    assert validator.is_valid(json.loads(protocol.encode(frame(-math.pi))))
    assert not validator.is_valid(json.loads(edited(OLD_FRAME, lambda o: o["bodies"][0].update(yaw_rad=4.0))))


def test_the_committed_recording_decodes_with_no_yaw():
    from mcap.reader import make_reader

    n = 0
    with open(LOG, "rb") as f:
        for schema, _channel, message in make_reader(f).iter_messages():
            name = schema.name if schema is not None else ""
            if name in (MocapFrame.SCHEMA_NAME, RawMocapFrame.SCHEMA_NAME):
                cls = MocapFrame if name == MocapFrame.SCHEMA_NAME else RawMocapFrame
                fr = protocol.decode(cls, message.data)
                assert all(b.yaw_rad is None for b in fr.bodies)
                assert b"yaw_rad" not in protocol.encode(fr)
                n += 1
    assert n > 0
