"""Wire messages: round trips, every class of rejection, JSON Schemas, mission authentication, keys."""

from __future__ import annotations

import copy
import json

import jsonschema
import numpy as np
import pytest
import zenoh

from onboard import keys, protocol
from onboard.errors import ConfigError, MecaError, ProtocolError
from onboard.protocol import (
    AuthError,
    MissionCommand,
    MissionSigner,
    MissionState,
    MissionVerifier,
    MocapBody,
    MocapFrame,
    RobotCommand,
    RobotStatus,
    SignedMission,
    WireError,
)
from tests.messages import At, mocap_frame

KEY = bytes(range(32))
FLEET = "lab1"
SHA = "ab" * 32
T0 = 1_700_000_000_000_000_000  # [ns]


def frame() -> MocapFrame:
    """Two moving robots, a lost target without velocity, an obstacle."""
    return mocap_frame(
        7,
        T0,
        robots={f"r{i}": At((0.1 * i, -0.2), (0.01, -0.5)) for i in range(2)},
        targets={"t0": At((1.5, 0.0), None, valid=False)},
        obstacles={"o0": (0.0, 0.3)},
    )


def command() -> RobotCommand:
    return RobotCommand(seq=3, t_ns=T0, robot_id="r1", action=4, velocity_mps=(0.0, -0.5), mode="run")


def status() -> RobotStatus:
    return RobotStatus(
        seq=9,
        t_ns=T0,
        robot_id="r1",
        state="RUNNING",
        mocap_age_ms=12.5,
        latency_p50_us=180.0,
        latency_p99_us=420.0,
        dropped=2,
        malformed=1,
        auth_rejected=0,
        model_sha256=SHA,
    )


def mission(seq: int = 1, t_ns: int = T0, kind: str = "start", sender: str = "ground") -> MissionCommand:
    return MissionCommand(
        seq, t_ns, kind, "m-2024.1", FLEET, sender, {"n_robots": 6, "speed": 0.3, "name": "ring"}
    )


MESSAGES = [
    frame(),
    MocapFrame(0, 0, ()),
    command(),
    status(),
    RobotStatus(0, 0, "r2", "IDLE", None, None, None, 0, 0, 0, ""),
    mission(),
    MissionCommand(0, 0, "heartbeat", "m", FLEET, "ground", {}),
    SignedMission(mission(), "0" * 64),
]


def payload_of(obj: object) -> bytes:
    """Raw JSON bytes of an arbitrary object, NaN literals allowed (to build invalid payloads)."""
    return json.dumps(obj, allow_nan=True).encode()


def mutated(msg: object, edit) -> bytes:
    obj = copy.deepcopy(protocol.to_obj(msg))
    edit(obj)
    return payload_of(obj)


def reject(cls: type, payload: object, reason: str = "malformed") -> WireError:
    with pytest.raises(WireError) as info:
        protocol.decode(cls, payload)
    assert info.value.reason == reason, str(info.value)
    return info.value


# --- Round trips --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips_through_encode_and_decode(msg):
    payload = protocol.encode(msg)
    assert protocol.decode(type(msg), payload) == msg
    assert protocol.encode(protocol.decode(type(msg), payload)) == payload


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_encoding_is_compact_sorted_json_with_version(msg):
    payload = protocol.encode(msg)
    obj = json.loads(payload)
    assert obj["v"] == protocol.PROTOCOL_VERSION
    assert payload == json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_every_encoded_message_validates_against_its_json_schema(msg):
    schema = protocol.SCHEMAS[msg.SCHEMA_NAME]
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.Draft202012Validator(schema).validate(json.loads(protocol.encode(msg)))


def test_schemas_cover_every_message_type_and_topic():
    assert set(protocol.SCHEMAS) == set(protocol.MESSAGE_TYPES)
    assert set(protocol.TOPIC_SCHEMAS.values()) <= set(protocol.SCHEMAS)
    for name, schema in protocol.SCHEMAS.items():
        assert schema["title"] == name
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"


def test_decoded_pairs_are_tuples_and_frozen():
    f = protocol.decode_mocap_frame(protocol.encode(frame()))
    assert isinstance(f.bodies, tuple) and isinstance(f.bodies[0].position_m, tuple)
    with pytest.raises(AttributeError):
        f.seq = 8  # type: ignore[misc]
    assert [b.id for b in f.of_kind("robot")] == ["r0", "r1"]
    assert f.find("t0") == f.bodies[2] and f.find("nope") is None


def test_code_may_build_messages_from_numpy_values():
    b = MocapBody("r1", "robot", np.array([0.5, -0.25]), np.float32([0.1, 0.2]), np.bool_(True))
    f = protocol.decode_mocap_frame(protocol.encode(MocapFrame(np.int64(1), np.int64(T0), (b,))))
    assert f.bodies[0].position_m == (0.5, -0.25) and type(f.bodies[0].position_m[0]) is float
    cmd = RobotCommand(np.int64(1), np.int64(T0), "r1", np.int64(2), np.array([-0.5, 0.0]), "run")
    back = protocol.decode_robot_command(protocol.encode(cmd))
    assert back.action == 2 and type(back.action) is int and back.velocity_mps == (-0.5, 0.0)
    m = MissionCommand(np.int64(1), 1, "start", "m", FLEET, "g", {"n": np.int64(3), "x": np.float32(0.5)})
    params = protocol.decode_mission_command(protocol.encode(m)).params
    assert params == {"n": 3, "x": 0.5} and type(params["n"]) is int
    with pytest.raises(ProtocolError, match="id"):
        protocol.encode(MocapFrame(1, 1, (MocapBody(["r1"], "robot", (0.0, 0.0), None, True),)))


def test_encoding_is_canonical_whatever_types_code_gave():
    cmd = RobotCommand(1, 2, "r1", 0, (1, -1), "run")  # ints for the float pair
    payload = protocol.encode(cmd)
    assert b'"velocity_mps":[1.0,-1.0]' in payload
    assert protocol.encode(protocol.decode_robot_command(payload)) == payload


def test_integers_are_accepted_for_float_fields():
    payload = mutated(command(), lambda o: o.update(velocity_mps=[1, -1]))
    assert protocol.decode_robot_command(payload).velocity_mps == (1.0, -1.0)


def test_bytearray_and_memoryview_payloads_decode():
    payload = protocol.encode(frame())
    assert protocol.decode_mocap_frame(bytearray(payload)) == frame()
    assert protocol.decode_mocap_frame(memoryview(payload)) == frame()


def test_an_invalid_message_built_in_code_is_refused_with_its_path():
    with pytest.raises(ProtocolError, match=r"\$\.action"):
        protocol.encode(RobotCommand(1, 1, "r1", 5, (0.0, 0.0), "run"))
    with pytest.raises(ProtocolError, match=r"\$\.bodies\[1\]\.kind"):
        protocol.encode(frame_with_kind("wall"))
    with pytest.raises(ProtocolError, match="duplicate body id"):
        MocapFrame(
            1,
            1,
            (MocapBody("r1", "robot", (0, 0), None, True), MocapBody("r1", "target", (1, 1), None, True)),
        )
    with pytest.raises(WireError) as info:
        MocapFrame(
            1,
            1,
            tuple(MocapBody(f"b{i}", "obstacle", (0, 0), None, True) for i in range(protocol.MAX_BODIES + 1)),
        )
    assert info.value.reason == "oversized"


def frame_with_kind(kind: str) -> MocapFrame:
    return MocapFrame(
        1, 1, (MocapBody("r1", "robot", (0, 0), None, True), MocapBody("t1", kind, (1, 1), None, True))
    )


def test_errors_name_the_field_by_its_path():
    err = reject(MocapFrame, mutated(frame(), lambda o: o["bodies"][2].update(kind="wall")))
    assert "$.bodies[2].kind" in str(err)
    err = reject(MissionState, mutated(state(), lambda o: o["robots"].update(r1="gone")))
    assert "$.robots" in str(err)


@pytest.mark.parametrize("bad", ["r/1", "r1\n", "", "-r", "x" * 65, "r 1"])
def test_a_bad_body_id_is_refused_with_its_place(bad):
    payload = mutated(frame(), lambda o: o["bodies"][1].update(id=bad))
    assert "$.bodies[1].id" in str(reject(MocapFrame, payload))
    if not bad.endswith("\n"):  # the schema's ECMA `$`, run by Python's re, lets a final newline through
        schema = protocol.SCHEMAS[MocapFrame.SCHEMA_NAME]
        assert not jsonschema.Draft202012Validator(schema).is_valid(json.loads(payload))


def state() -> MissionState:
    return MissionState(
        1, T0, "m1", "RUNNING", "paper", 60.0, 1.5, False, False, {"r1": "t1"}, {"r1": "alive"}, 99.0, ""
    )


# --- Rejections ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "payload",
    [b"", b"{", b"not json", b"\xff\xfe{}", b"[]", b"42", b"null", b'"v"', b'{"v":1}garbage', "{}", None, 3],
    ids=repr,
)
def test_garbage_is_malformed(payload):
    for cls in protocol.MESSAGE_TYPES.values():
        reject(cls, payload)


def test_non_utf8_and_utf16_json_is_malformed():
    reject(RobotCommand, protocol.encode(command()).decode().encode("utf-16"))
    reject(RobotCommand, b'{"v":1,"robot_id":"r\xe91"}')


@pytest.mark.parametrize("version", [2, 0, "1", True, 1.0, None])
def test_wrong_protocol_version_is_rejected(version):
    for msg in MESSAGES:
        reject(type(msg), mutated(msg, lambda o, v=version: o.update(v=v)), "version")


def test_missing_version_is_rejected():
    reject(RobotCommand, mutated(command(), lambda o: o.pop("v")), "version")


def test_oversized_payload_is_rejected_before_parsing():
    for cls in protocol.MESSAGE_TYPES.values():
        payload = b'{"v":1,"pad":"' + b"x" * protocol.size_limit(cls) + b'"}'
        reject(cls, payload, "oversized")
    assert protocol.size_limit(MocapFrame) == protocol.MAX_PAYLOAD_BYTES


def test_too_many_bodies_is_oversized():
    body = protocol.to_obj(frame())["bodies"][0]
    bodies = [dict(body, id=f"b{i}") for i in range(protocol.MAX_BODIES + 1)]
    reject(MocapFrame, mutated(frame(), lambda o: o.update(bodies=bodies)), "oversized")


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400", "-1e400"])
def test_non_finite_numbers_are_rejected(literal):
    good = protocol.encode(command()).decode()
    assert '"velocity_mps":[0.0,-0.5]' in good
    reject(RobotCommand, good.replace("[0.0,-0.5]", f"[{literal},-0.5]").encode())
    good_status = protocol.encode(status()).decode()
    reject(RobotStatus, good_status.replace('"latency_p50_us":180.0', f'"latency_p50_us":{literal}').encode())


def test_huge_integers_are_rejected():
    good = protocol.encode(command()).decode()
    reject(RobotCommand, good.replace('"seq":3', '"seq":' + "9" * 5000).encode())  # beyond int parse limit
    reject(RobotCommand, good.replace('"seq":3', f'"seq":{2**63}').encode())
    reject(RobotCommand, good.replace("[0.0,-0.5]", f"[{10**400},0]").encode())  # float() overflows


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("seq", True),
        ("seq", 1.0),
        ("seq", "1"),
        ("seq", -1),
        ("seq", None),
        ("t_ns", -5),
        ("action", 5),
        ("action", -1),
        ("action", False),
        ("velocity_mps", [0.0]),
        ("velocity_mps", [0.0, 0.0, 0.0]),
        ("velocity_mps", [True, 0.0]),
        ("velocity_mps", ["0", 0.0]),
        ("velocity_mps", {"x": 0.0, "y": 0.0}),
        ("velocity_mps", None),
        ("velocity_mps", [1e3, 0.0]),
        ("robot_id", "r/1"),
        ("robot_id", "r*"),
        ("robot_id", "$r"),
        ("robot_id", "#"),
        ("robot_id", ""),
        ("robot_id", "r" * 65),
        ("robot_id", "r1\n"),
        ("robot_id", 1),
        ("mode", "fly"),
        ("mode", "RUN"),
    ],
)
def test_wrong_type_or_out_of_range_command_field_is_rejected(field, value):
    reject(RobotCommand, mutated(command(), lambda o: o.update({field: value})))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("state", "idle"),
        ("mocap_age_ms", -1.0),
        ("latency_p99_us", "fast"),
        ("dropped", -1),
        ("malformed", 0.5),
        ("auth_rejected", True),
        ("model_sha256", "AB" * 32),
        ("model_sha256", "ab" * 31),
    ],
)
def test_wrong_status_field_is_rejected(field, value):
    reject(RobotStatus, mutated(status(), lambda o: o.update({field: value})))


@pytest.mark.parametrize(
    "edit",
    [
        lambda o: o["bodies"][0].update(kind="wall"),
        lambda o: o["bodies"][0].update(valid=1),
        lambda o: o["bodies"][0].update(position_m=[0.0, 2e4]),
        lambda o: o["bodies"][0].pop("velocity_mps"),
        lambda o: o["bodies"][0].update(extra=1),
        lambda o: o["bodies"][1].update(id=o["bodies"][0]["id"]),
        lambda o: o.update(bodies={"r1": {}}),
        lambda o: o.update(bodies=[1, 2]),
        lambda o: o.update(bodies=[[]]),
    ],
    ids=["kind", "valid", "far", "missing", "unknown", "dup-id", "dict", "ints", "lists"],
)
def test_bad_body_is_rejected(edit):
    reject(MocapFrame, mutated(frame(), edit))


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_missing_or_unknown_field_is_rejected(msg):
    optional = {"source"} if type(msg) is MocapFrame else set()  # frames recorded before it lack it
    for field in protocol.to_obj(msg):
        if field != "v" and field not in optional:
            reject(type(msg), mutated(msg, lambda o, f=field: o.pop(f)))
    reject(type(msg), mutated(msg, lambda o: o.update(extra=0)))


def test_a_mocap_frame_names_its_source_and_one_without_it_reads_as_unnamed():
    f = frame()
    assert protocol.decode_mocap_frame(protocol.encode(f)).source == "test"
    old = mutated(f, lambda o: o.pop("source"))  # as recorded before frames had a source
    assert protocol.decode_mocap_frame(old).source == ""
    unnamed = protocol.encode(MocapFrame(f.seq, f.t_ns, f.bodies))
    assert b"source" not in unnamed  # left out: the canonical bytes of older frames are unchanged
    for ok in ("bridge:lab-host.local:4242", "plant"):
        assert protocol.decode_mocap_frame(mutated(f, lambda o, s=ok: o.update(source=s))).source == ok
    for bad in ("bridge host", ":x", "x" * 129, 1):
        assert "$.source" in str(reject(MocapFrame, mutated(f, lambda o, s=bad: o.update(source=s))))


def test_a_duplicate_field_reads_last_wins_and_cannot_alter_a_signed_command():
    good = protocol.encode(command()).decode()
    assert (
        protocol.decode_robot_command(good.replace('"action":4', '"action":4,"action":0').encode()).action
        == 0
    )
    signed = protocol.sign_mission(mission(kind="stop"), KEY)
    doubled = signed.replace(b'"kind":"stop"', b'"kind":"stop","kind":"start"')
    assert protocol.decode_signed_mission(doubled).command.kind == "start"
    assert auth_reason(verifier(), doubled) == "bad_mac"


def test_a_message_of_another_type_is_rejected():
    reject(MocapFrame, protocol.encode(command()))
    reject(RobotCommand, protocol.encode(status()))
    reject(SignedMission, protocol.encode(mission()))


def test_deep_nesting_is_rejected():
    depth = 30_000  # fits the size limit, deeper than the JSON parser's recursion limit
    reject(MocapFrame, b"[" * depth + b"]" * depth)
    nested = b'{"v":1,"seq":1,"t_ns":1,"bodies":' + b"[" * depth + b"]" * depth + b"}"
    reject(MocapFrame, nested)
    reject(MissionCommand, mutated(mission(), lambda o: o["params"].update(deep=[[[[[1]]]]])))


@pytest.mark.parametrize(
    "params",
    [
        {"flag": True},
        {"xs": [1, 2]},
        {"sub": {"a": 1}},
        {"none": None},
        {"bad key": 1},
        {"s": "x" * (protocol.MAX_PARAM_STR_LEN + 1)},
        {"s": "line\nbreak"},
        {f"k{i}": i for i in range(protocol.MAX_PARAMS + 1)},
    ],
    ids=["bool", "list", "dict", "null", "key", "long", "control", "many"],
)
def test_bad_mission_params_are_rejected(params):
    reject(MissionCommand, mutated(mission(), lambda o: o.update(params=params)))


def test_every_rejection_reason_is_a_documented_protocol_error():
    assert issubclass(WireError, ProtocolError) and issubclass(AuthError, WireError)
    assert issubclass(ProtocolError, MecaError)
    assert reject(RobotCommand, b"{}", "version").reason in protocol.DECODE_REASONS


def test_schema_rejects_what_the_decoder_rejects_where_json_schema_can_say_it():
    # Decoder stricter than the schema is fine (NaN, duplicate ids); the schema must not be stricter.
    edits = [
        (command(), lambda o: o.update(action=5)),
        (command(), lambda o: o.update(seq=-1)),
        (command(), lambda o: o.update(seq=True)),
        (command(), lambda o: o.update(robot_id="a/b")),
        (command(), lambda o: o.update(extra=1)),
        (command(), lambda o: o.pop("mode")),
        (command(), lambda o: o.update(v=2)),
        (status(), lambda o: o.update(mocap_age_ms=-1)),
        (frame(), lambda o: o["bodies"][0].update(kind="wall")),
        (frame(), lambda o: o["bodies"][0].update(position_m=[0.0])),
        (mission(), lambda o: o["params"].update(flag=True)),
        (SignedMission(mission(), "0" * 64), lambda o: o.update(mac="XYZ")),
    ]
    for msg, edit in edits:
        payload = mutated(msg, edit)
        reject(type(msg), payload, "malformed" if json.loads(payload)["v"] == 1 else "version")
        validator = jsonschema.Draft202012Validator(protocol.SCHEMAS[msg.SCHEMA_NAME])
        assert not validator.is_valid(json.loads(payload)), payload


# --- Mission authentication ---------------------------------------------------------------------------------


class FakeClock:
    """Wall time [ns] that tests move by hand."""

    def __init__(self, t_ns: int = T0) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns


def verifier(clock: FakeClock | None = None, **kwargs) -> MissionVerifier:
    return MissionVerifier(KEY, 2_000_000_000, clock or FakeClock(), **kwargs)


def auth_reason(v: MissionVerifier, payload: bytes) -> str:
    with pytest.raises(AuthError) as info:
        v.verify(payload)
    return info.value.reason


def test_authentic_mission_is_accepted():
    v = verifier(fleet=FLEET)
    assert v.verify(protocol.sign_mission(mission(), KEY)) == mission()
    assert v.verify(protocol.sign_mission(mission(seq=2, kind="estop"), KEY)).kind == "estop"
    assert v.last_seq("ground") == 2


def test_forged_mission_signed_with_another_key_is_rejected():
    forged = protocol.sign_mission(mission(kind="estop"), b"attacker-key-0123456789abcdefghij")
    assert auth_reason(verifier(), forged) == "bad_mac"


def test_altered_mission_is_rejected():
    signed = protocol.sign_mission(mission(kind="stop"), KEY)
    assert b'"kind":"stop"' in signed
    assert auth_reason(verifier(), signed.replace(b'"kind":"stop"', b'"kind":"start"')) == "bad_mac"
    assert auth_reason(verifier(), signed.replace(b'"n_robots":6', b'"n_robots":7')) == "bad_mac"
    assert auth_reason(verifier(), signed.replace(b'"seq":1', b'"seq":2')) == "bad_mac"


def test_mac_of_one_command_does_not_authenticate_another():
    mac = protocol.mission_mac(mission(seq=1), KEY)
    assert auth_reason(verifier(), protocol.encode(SignedMission(mission(seq=2), mac))) == "bad_mac"


def test_replayed_mission_is_rejected():
    v = verifier()
    first, second = protocol.sign_mission(mission(seq=5), KEY), protocol.sign_mission(mission(seq=6), KEY)
    v.verify(first)
    assert auth_reason(v, first) == "replayed"
    v.verify(second)
    assert auth_reason(v, first) == "replayed"  # older than the last accepted
    assert auth_reason(v, protocol.sign_mission(mission(seq=4), KEY)) == "replayed"


def test_seq_is_tracked_per_sender():
    v = verifier()
    v.verify(protocol.sign_mission(mission(seq=10, sender="ground"), KEY))
    assert v.verify(protocol.sign_mission(mission(seq=3, sender="ground-2"), KEY)).sender == "ground-2"
    assert (v.last_seq("ground"), v.last_seq("ground-2"), v.last_seq("nobody")) == (10, 3, None)


def test_stale_and_future_missions_are_rejected():
    clock = FakeClock()
    v = verifier(clock)
    assert auth_reason(v, protocol.sign_mission(mission(seq=1, t_ns=T0 - 2_000_000_001), KEY)) == "stale"
    assert auth_reason(v, protocol.sign_mission(mission(seq=2, t_ns=T0 + 2_000_000_001), KEY)) == "future"
    v.verify(protocol.sign_mission(mission(seq=3, t_ns=T0 - 1_999_999_999), KEY))  # inside the window
    fresh = protocol.sign_mission(mission(seq=4, t_ns=T0), KEY)
    clock.t_ns += 3_000_000_000  # the same command, delivered 3 s late
    assert auth_reason(v, fresh) == "stale"


def test_rejected_commands_do_not_advance_the_sequence():
    v = verifier()
    assert auth_reason(v, protocol.sign_mission(mission(seq=100, t_ns=T0 - 10**10), KEY)) == "stale"
    assert auth_reason(v, protocol.sign_mission(mission(seq=101), b"x" * 32)) == "bad_mac"
    assert v.last_seq("ground") is None
    assert v.verify(protocol.sign_mission(mission(seq=1), KEY)).seq == 1


def test_command_for_another_fleet_is_rejected():
    other = MissionCommand(1, T0, "estop", "m", "lab2", "ground", {})
    assert auth_reason(verifier(fleet=FLEET), protocol.sign_mission(other, KEY)) == "wrong_fleet"
    assert verifier().verify(protocol.sign_mission(other, KEY)) == other  # no fleet given: not checked


def test_malformed_envelope_is_a_decode_error_not_an_auth_error():
    v = verifier()
    signed = json.loads(protocol.sign_mission(mission(), KEY))
    for bad in [
        dict(signed, mac="zz" * 32),
        dict(signed, mac=signed["mac"].upper()),
        {"v": 1, "payload": {}},
    ]:
        with pytest.raises(WireError) as info:
            v.verify(payload_of(bad))
        assert not isinstance(info.value, AuthError) and info.value.reason == "malformed"
    with pytest.raises(WireError):
        v.verify(protocol.encode(mission()))  # an unsigned command


def test_all_auth_reasons_are_listed():
    mission = "bad_mac replayed stale future wrong_fleet"  # onboard.auth
    robot = "unsigned unknown_robot wrong_robot"  # onboard.robot_auth, besides bad_mac, replayed and stale
    assert set(protocol.AUTH_REASONS) == set(f"{mission} {robot}".split())
    assert set(protocol.AUTH_REASONS).isdisjoint(protocol.DECODE_REASONS)


def test_short_or_non_bytes_key_is_a_config_error():
    with pytest.raises(ConfigError, match="at least 32"):
        MissionVerifier(b"short")
    with pytest.raises(ConfigError, match="bytes"):
        protocol.sign_mission(mission(), "a string key of some length")  # type: ignore[arg-type]


def test_signer_numbers_commands_so_a_restarted_signer_is_still_accepted():
    clock = FakeClock()
    v = verifier(clock)
    first = MissionSigner(KEY, FLEET, clock=clock)
    a, b = v.verify(first.sign("start", "m1")), v.verify(first.sign("heartbeat", "m1"))
    assert b.seq > a.seq and a.t_ns == T0
    clock.t_ns += 1_000_000  # mission control restarts 1 ms later with a fresh signer
    restarted = MissionSigner(KEY, FLEET, clock=clock)
    assert v.verify(restarted.sign("estop", "m1")).kind == "estop"


def test_publish_sends_one_signer_s_commands_from_several_threads_in_seq_order():
    """Two threads (a heartbeat feeder and an operator's commands) share a signer; what reaches `put` is in
    seq order, so a verifier accepts every command. The put yields the thread between sign and send, where a
    caller of sign() and put() apart lets the other thread's later command overtake."""
    import threading
    import time

    v = MissionVerifier(KEY, fleet=FLEET)
    signer = MissionSigner(KEY, FLEET, sender="ground")
    sent: list[bytes] = []

    def put(payload: bytes) -> None:
        time.sleep(0)  # hand the GIL to the other thread
        sent.append(payload)

    def feed(kind: str) -> None:
        for _ in range(300):
            signer.publish(put, kind, "m1")

    threads = [threading.Thread(target=feed, args=(k,)) for k in ("heartbeat", "stop")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(sent) == 600
    assert [v.verify(p).kind for p in sent].count("stop") == 300  # none refused as a replay


# --- Key expressions ----------------------------------------------------------------------------------------


def test_keys_follow_the_documented_layout():
    assert keys.mocap("lab1") == "meca/lab1/mocap"
    assert keys.mission("lab1") == "meca/lab1/mission"
    assert keys.robot_cmd("lab1", "r3") == "meca/lab1/robot/r3/cmd"
    assert keys.robot_status("lab1", "r3") == "meca/lab1/robot/r3/status"
    assert keys.alive("lab1", "agent", "r3") == "meca/lab1/alive/agent/r3"
    assert keys.all_under("lab1") == "meca/lab1/**"


def test_wildcards_include_exactly_the_keys_they_should():
    concrete = {
        "mocap": keys.mocap(FLEET),
        "mission": keys.mission(FLEET),
        "cmd": keys.robot_cmd(FLEET, "r1"),
        "status": keys.robot_status(FLEET, "r1"),
        "alive": keys.alive(FLEET, "agent", "r1"),
    }
    wildcards = {
        keys.all_under(FLEET): set(concrete),
        keys.all_cmd(FLEET): {"cmd"},
        keys.all_status(FLEET): {"status"},
        keys.alive_all(FLEET): {"alive"},
        keys.alive_role(FLEET, "agent"): {"alive"},
        keys.alive_role(FLEET, "ground"): set(),
    }
    for wildcard, expected in wildcards.items():
        wk = zenoh.KeyExpr(wildcard)
        assert {name for name, k in concrete.items() if wk.includes(zenoh.KeyExpr(k))} == expected, wildcard
    assert not zenoh.KeyExpr(keys.all_under(FLEET)).includes(zenoh.KeyExpr(keys.mocap("lab2")))


@pytest.mark.parametrize(
    "bad", ["a/b", "*", "**", "$x", "a#", "a?b", "", " ", "a b", "x" * 65, "r1\n", "-r", None, 3]
)
def test_invalid_ids_are_rejected(bad):
    with pytest.raises(keys.KeyExprError) as info:
        keys.robot_cmd(FLEET, bad)
    assert isinstance(info.value, MecaError) and isinstance(info.value, ValueError)
    with pytest.raises(keys.KeyExprError):
        keys.mocap(bad)
    with pytest.raises(keys.KeyExprError):
        keys.alive(FLEET, bad, "r1")


def test_parse_splits_concrete_keys():
    assert keys.parse(keys.mocap(FLEET)) == keys.ParsedKey(FLEET, "mocap")
    assert keys.parse(keys.robot_status(FLEET, "r7")) == keys.ParsedKey(FLEET, "status", robot_id="r7")
    assert keys.parse(keys.alive(FLEET, "plant", "p0")) == keys.ParsedKey(
        FLEET, "alive", role="plant", node_id="p0"
    )


@pytest.mark.parametrize(
    "bad",
    ["meca", "meca/lab1", "other/lab1/mocap", "meca/lab1/robot/r1", "meca/lab1/robot/*/cmd", "meca/lab1/**"],
)
def test_parse_rejects_foreign_and_wildcard_keys(bad):
    with pytest.raises(keys.KeyExprError):
        keys.parse(bad)


def test_action_range_matches_the_shared_spec():
    from onboard import spec

    assert protocol.N_ACTIONS == spec.N_ACTIONS
    assert protocol.SCHEMAS[RobotCommand.SCHEMA_NAME]["properties"]["action"]["maximum"] == spec.N_ACTIONS - 1


# --- Key order -----------------------------------------------------------------------------------------------


def test_frames_in_any_key_order_decode_alike():
    frame_ = frame()
    payload = protocol.encode(frame_)
    obj = json.loads(payload)
    obj["bodies"] = [dict(reversed(list(b.items()))) for b in obj["bodies"]]
    shuffled = json.dumps(dict(reversed(list(obj.items())))).encode()
    assert shuffled != payload
    assert protocol.decode_mocap_frame(shuffled) == protocol.decode_mocap_frame(payload) == frame_
