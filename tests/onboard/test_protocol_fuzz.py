"""Property tests of every wire decoder: whatever the bytes, a decoder returns a valid message or raises a
ProtocolError (WireError with a documented reason), never anything else.

Per message type, at least 10,000 payloads: valid messages mutated 40 times each (byte flips, truncation,
inserted tokens such as NaN / 1e999 / deep brackets, and structural edits: wrong types, huge numbers, missing
and extra fields, nesting), plus random bytes, random JSON, and objects with the right fields but random
values.
Hypothesis runs derandomized without an example database, so CI sees the same examples every run.
"""

from __future__ import annotations

import copy
import hashlib
import hmac
import json
import random
import string

import jsonschema
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard import protocol
from onboard.errors import ProtocolError
from onboard.protocol import (
    MissionCommand,
    MissionState,
    MissionVerifier,
    MocapBody,
    MocapFrame,
    RawBody,
    RawMocapFrame,
    RobotCommand,
    RobotStatus,
    SignedMission,
    WireError,
)

pytestmark = pytest.mark.slow

KEY = b"fuzz-key-0123456789abcdef0123456"
MUTATION_EXAMPLES = 250
MUTATIONS_PER_EXAMPLE = 40  # 250 x 40 = 10,000 mutated payloads per type
RANDOM_EXAMPLES = 500
MIN_PAYLOADS_PER_TYPE = 10_000


def fuzz_settings(max_examples: int) -> settings:
    return settings(
        max_examples=max_examples,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


# --- Valid messages -----------------------------------------------------------------------------------------

_ALNUM = string.ascii_letters + string.digits
ids = st.builds(lambda a, b: a + b, st.sampled_from(_ALNUM), st.text(_ALNUM + "_-", max_size=7))
t_ns = st.integers(0, protocol.MAX_UINT)
seqs = st.integers(0, protocol.MAX_UINT)


def pair(limit: float) -> st.SearchStrategy[tuple[float, float]]:
    f = st.floats(-limit, limit, allow_nan=False, allow_infinity=False)
    return st.tuples(f, f)


bodies = st.builds(
    MocapBody,
    ids,
    st.sampled_from(protocol.BODY_KINDS),
    pair(protocol.POSITION_LIMIT_M),
    st.none() | pair(protocol.VELOCITY_LIMIT_MPS),
    st.booleans(),
)
frames = st.builds(MocapFrame, seqs, t_ns, st.lists(bodies, max_size=16, unique_by=lambda b: b.id).map(tuple))
commands = st.builds(
    RobotCommand,
    seqs,
    t_ns,
    ids,
    st.integers(0, protocol.N_ACTIONS - 1),
    pair(protocol.VELOCITY_LIMIT_MPS),
    st.sampled_from(protocol.COMMAND_MODES),
)
durations = st.none() | st.floats(0, protocol.DURATION_LIMIT, allow_nan=False)
counts = st.integers(0, protocol.MAX_UINT)
statuses = st.builds(
    RobotStatus,
    seqs,
    t_ns,
    ids,
    st.sampled_from(protocol.ROBOT_STATES),
    durations,
    durations,
    durations,
    counts,
    counts,
    counts,
    st.just("") | st.binary(min_size=8, max_size=8).map(lambda b: hashlib.sha256(b).hexdigest()),
)
param_values = (
    st.integers(-protocol.MAX_UINT, protocol.MAX_UINT)
    | st.floats(-1e300, 1e300, allow_nan=False)
    | st.text(string.printable.strip() + " ", max_size=20)
)
missions = st.builds(
    MissionCommand,
    seqs,
    t_ns,
    st.sampled_from(protocol.MISSION_KINDS),
    ids,
    ids,
    ids,
    st.dictionaries(ids, param_values, max_size=6),
)
signed = st.builds(lambda m: SignedMission(m, protocol.mission_mac(m, KEY)), missions)
body_names = st.text(
    st.characters(min_codepoint=0x20, max_codepoint=0x24FF, blacklist_categories=("Cs", "Cc", "Zl", "Zp")),
    min_size=1,
    max_size=12,
).filter(lambda s: s.isprintable() and s == s.strip())
raw_frames = st.builds(
    RawMocapFrame,
    seqs,
    t_ns,
    st.lists(
        st.builds(RawBody, body_names, pair(protocol.POSITION_LIMIT_M)),
        max_size=16,
        unique_by=lambda b: b.name,
    ).map(tuple),
)
mission_states = st.builds(
    MissionState,
    seqs,
    t_ns,
    st.just("") | ids,
    st.sampled_from(protocol.MISSION_STATES),
    st.sampled_from(protocol.SUCCESS_CRITERIA),
    st.floats(0, 1e6, allow_nan=False),
    durations,
    st.booleans(),
    st.booleans(),
    st.dictionaries(ids, ids, max_size=8),
    st.dictionaries(ids, st.sampled_from(protocol.ROSTER_HEALTH), max_size=8),
    durations,
    st.text(string.printable.strip() + " ", max_size=30),
)

VALID = {
    MocapFrame: frames,
    RobotCommand: commands,
    RobotStatus: statuses,
    MissionCommand: missions,
    SignedMission: signed,
    RawMocapFrame: raw_frames,
    MissionState: mission_states,
}

# --- Mutations ----------------------------------------------------------------------------------------------

NASTY_VALUES = [
    None,
    True,
    False,
    0,
    -1,
    1,
    4,
    5,
    2**63,
    -(2**63) - 1,
    10**30,
    10**400,
    1.5,
    -0.0,
    1e308,
    5e-324,
    float("nan"),
    float("inf"),
    -float("inf"),
    "",
    "x",
    "r/1",
    "*",
    "NaN",
    "\ud800",
    "\x00",
    [],
    [1],
    [1.0, 2.0],
    [1.0, 2.0, 3.0],
    [True, False],
    {},
    {"a": 1},
    {"v": 1},
    [[[[[[[[[[]]]]]]]]]],
]
NASTY_TOKENS = [
    b"NaN",
    b"Infinity",
    b"-Infinity",
    b"1e999",
    b"-1e999",
    b"9" * 400,
    b"[" * 200,
    b"{" * 200,
    b'{"a":' * 200,
    b"\x00",
    b"\xff",
    b"\xc3",
    b'"',
    b"\\",
    b"\\u0000",
    b"\\ud800",
    b",",
    b":",
    b"}",
    b"]",
    b"true",
    b"null",
    b" ",
    b'"v":2,',
    b'"v":1,',
]


def _nodes(obj: object, path: tuple = ()) -> list[tuple]:
    """Paths to every value inside a JSON object."""
    out = [path]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _nodes(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _nodes(v, (*path, i))
    return out


def structural_mutation(obj: dict, rng: random.Random) -> bytes:
    obj = copy.deepcopy(obj)
    for _ in range(rng.randint(1, 3)):
        path = rng.choice(_nodes(obj))
        if not path:
            continue
        parent = obj
        for p in path[:-1]:
            parent = parent[p]
        last = path[-1]
        op = rng.random()
        if op < 0.55:
            parent[last] = copy.deepcopy(rng.choice(NASTY_VALUES))
        elif op < 0.7 and isinstance(parent, dict):
            del parent[last]
        elif op < 0.8 and isinstance(parent, dict):
            parent[rng.choice(["extra", "V", "seq ", str(last) + "_"])] = 0
        elif op < 0.9:
            parent[last] = [parent[last]]  # one level deeper
        else:
            depth = rng.choice([50, 1000, 5000])
            parent[last] = json.loads("[" * 50 + "]" * 50) if depth == 50 else {"deep": None, "depth": depth}
    data = json.dumps(obj, allow_nan=True).encode()
    if b'"depth"' in data:  # too deep for json.dumps itself: splice the brackets in as bytes
        data = data.replace(b'{"deep": null, "depth": 1000}', b"[" * 1000 + b"]" * 1000)
        data = data.replace(b'{"deep": null, "depth": 5000}', b"[" * 5000 + b"]" * 5000)
    return data


def byte_mutation(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        op = rng.random()
        i = rng.randrange(len(b) + 1)
        if op < 0.2:
            del b[i:]
        elif op < 0.45 and b:
            b[min(i, len(b) - 1)] = rng.randrange(256)
        elif op < 0.75:
            b[i:i] = rng.choice(NASTY_TOKENS)
        elif op < 0.9:
            del b[i : i + rng.randint(1, 8)]
        else:
            j = rng.randrange(len(b) + 1)
            b[i:i] = b[min(i, j) : max(i, j)][:4096]
    return bytes(b)


def mutations(msg: object, seed: int) -> list[tuple[str, bytes]]:
    rng = random.Random(seed)
    data, obj = protocol.encode(msg), protocol.to_obj(msg)
    out = []
    for _ in range(MUTATIONS_PER_EXAMPLE):
        if rng.random() < 0.5:
            out.append(("bytes", byte_mutation(data, rng)))
        else:
            out.append(("struct", structural_mutation(obj, rng)))
    return out


# --- Checks -------------------------------------------------------------------------------------------------

VALIDATORS = {name: jsonschema.Draft202012Validator(s) for name, s in protocol.SCHEMAS.items()}


def decode_or_reject(cls: type, payload: bytes) -> object | None:
    """The decoded message, or None for a rejection; any exception other than WireError fails the test."""
    try:
        msg = protocol.decode(cls, payload)
    except WireError as exc:
        assert exc.reason in protocol.DECODE_REASONS, exc.reason
        return None
    except ProtocolError as exc:  # pragma: no cover - a failure report
        raise AssertionError(f"ProtocolError without reason: {exc!r}") from exc
    assert type(msg) is cls
    # What the decoder accepts, the schema accepts, and it survives a round trip.
    assert VALIDATORS[cls.SCHEMA_NAME].is_valid(json.loads(payload)), payload[:200]
    assert protocol.decode(cls, protocol.encode(msg)) == msg
    return msg


def run_mutation_fuzz(cls: type) -> int:
    n = 0

    @fuzz_settings(MUTATION_EXAMPLES)
    @given(msg=VALID[cls], seed=st.integers(0, 2**32 - 1))
    def check(msg, seed):
        nonlocal n
        assert decode_or_reject(cls, protocol.encode(msg)) == msg
        for _, payload in mutations(msg, seed):
            decode_or_reject(cls, payload)
            n += 1

    check()
    return n


def test_mocap_frame_decoder_survives_mutated_frames():
    assert run_mutation_fuzz(MocapFrame) >= MIN_PAYLOADS_PER_TYPE


def test_robot_command_decoder_survives_mutated_commands():
    assert run_mutation_fuzz(RobotCommand) >= MIN_PAYLOADS_PER_TYPE


def test_robot_status_decoder_survives_mutated_statuses():
    assert run_mutation_fuzz(RobotStatus) >= MIN_PAYLOADS_PER_TYPE


def test_mission_command_decoder_survives_mutated_commands():
    assert run_mutation_fuzz(MissionCommand) >= MIN_PAYLOADS_PER_TYPE


def test_signed_mission_decoder_survives_mutated_envelopes():
    assert run_mutation_fuzz(SignedMission) >= MIN_PAYLOADS_PER_TYPE


def test_raw_mocap_frame_decoder_survives_mutated_frames():
    assert run_mutation_fuzz(RawMocapFrame) >= MIN_PAYLOADS_PER_TYPE


def test_mission_state_decoder_survives_mutated_states():
    assert run_mutation_fuzz(MissionState) >= MIN_PAYLOADS_PER_TYPE


def _resign(envelope: dict) -> bytes:
    """Give a (possibly mutated) payload a correct MAC, so the verifier gets past the MAC check."""
    payload = envelope.get("payload") if isinstance(envelope, dict) else None
    canon = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()
    mac = hmac.new(KEY, protocol.MAC_DOMAIN + canon, hashlib.sha256).hexdigest()
    return json.dumps({**envelope, "mac": mac}, allow_nan=True).encode()


def test_mission_verifier_accepts_only_authentic_unaltered_commands():
    n = 0

    @fuzz_settings(MUTATION_EXAMPLES)
    @given(cmd=missions, seed=st.integers(0, 2**32 - 1))
    def check(cmd, seed):
        nonlocal n
        rng = random.Random(seed)
        original = protocol.sign_mission(cmd, KEY)
        obj = protocol.to_obj(SignedMission(cmd, protocol.mission_mac(cmd, KEY)))
        for _ in range(MUTATIONS_PER_EXAMPLE):
            resigned = rng.random() < 0.5
            payload = structural_mutation(obj, rng) if resigned else byte_mutation(original, rng)
            if resigned:
                try:
                    payload = _resign(json.loads(payload))
                except RecursionError:  # too deep for this helper's json.loads: send it unsigned
                    resigned = False
            v = MissionVerifier(KEY, 10**9, clock=lambda: cmd.t_ns)
            try:
                got = v.verify(payload)
            except WireError as exc:
                assert exc.reason in protocol.DECODE_REASONS + protocol.AUTH_REASONS
            else:
                # Without the key, no edit of the bytes changes what the agent acts on.
                if not resigned:
                    assert got == cmd
            n += 1

    check()
    assert n >= MIN_PAYLOADS_PER_TYPE


@fuzz_settings(RANDOM_EXAMPLES)
@given(payload=st.binary(max_size=600))
def test_random_bytes_are_rejected_by_every_decoder(payload):
    for cls in VALID:
        decode_or_reject(cls, payload)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=8,
)


@fuzz_settings(150)
@given(value=json_values)
def test_random_json_is_rejected_by_every_decoder(value):
    payload = json.dumps(value, allow_nan=True).encode()
    for cls in VALID:
        decode_or_reject(cls, payload)


def random_json(rng: random.Random, depth: int = 0) -> object:
    """A random JSON value, mostly from NASTY_VALUES (cheaper than a recursive hypothesis strategy)."""
    r = rng.random()
    if depth < 3 and r < 0.1:
        return [random_json(rng, depth + 1) for _ in range(rng.randint(0, 3))]
    if depth < 3 and r < 0.2:
        return {
            rng.choice(["a", "v", "id", ""]): random_json(rng, depth + 1) for _ in range(rng.randint(0, 3))
        }
    if r < 0.3:
        return rng.uniform(-1e5, 1e5)
    return copy.deepcopy(rng.choice(NASTY_VALUES))


TEMPLATES = {
    cls: protocol.to_obj(msg)
    for cls, msg in [
        (MocapFrame, MocapFrame(1, 1, (MocapBody("r1", "robot", (0.0, 0.0), None, True),))),
        (RobotCommand, RobotCommand(1, 1, "r1", 0, (0.0, 0.0), "run")),
        (RobotStatus, RobotStatus(1, 1, "r1", "IDLE", None, None, None, 0, 0, 0, "")),
        (MissionCommand, MissionCommand(1, 1, "start", "m", "f", "ground", {})),
        (SignedMission, SignedMission(MissionCommand(1, 1, "start", "m", "f", "ground", {}), "0" * 64)),
        (RawMocapFrame, RawMocapFrame(1, 1, (RawBody("r1", (0.0, 0.0)),))),
        (
            MissionState,
            MissionState(1, 1, "m", "RUNNING", "paper", 5.0, None, False, False, {"r1": "t1"}, {}, None, ""),
        ),
    ]
}


@fuzz_settings(RANDOM_EXAMPLES)
@given(seed=st.integers(0, 2**32 - 1))
def test_right_fields_with_random_values_never_crash_a_decoder(seed):
    rng = random.Random(seed)
    for cls, template in TEMPLATES.items():
        for _ in range(4):
            obj = copy.deepcopy(template)
            for k in obj:  # random values in some fields, the rest stay valid
                if k != "v" and rng.random() < 0.5:
                    obj[k] = random_json(rng)
            if cls in (MocapFrame, RawMocapFrame) and rng.random() < 0.5:
                obj["bodies"] = [{k: random_json(rng) for k in template["bodies"][0]}]
            decode_or_reject(cls, json.dumps(obj, allow_nan=True).encode())
