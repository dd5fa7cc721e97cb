"""Post-flight review of an MCAP flight log (`meca log review`): the mission outcome recomputed with sim.task and
checked against the live verdict, distances and contacts, mocap health, command latency, HOLD/ESTOP episodes.

Reading (`read_flight`): the file is walked record by record (mcap's record classes, no summary needed), each
chunk decompressed once and its messages located through the message index records that follow it (walked
one by one where those are missing, e.g. at the end of a truncated file); every message is decoded once into
numpy arrays over time. A file whose recorder was killed (no footer, a partial last record) is read up to its
last complete record, with a warning saying what is missing; a corrupt chunk is skipped with a warning.
Messages on the json channels passed strict decoding when they were recorded (the recorder keeps rejected
payloads on separate octet-stream channels), so mocap frames, commands and statuses in the canonical encoding
of `onboard.protocol.encode` are read with array operations over batches of messages (`_decode_frames`,
`_parse_messages`: every fixed byte compared, ids, numbers and flags read; numbers exactly as json.loads reads
them), mission states with a regular expression; a message that differs in any way from that layout goes
through `json.loads` (and is counted as undecodable when that fails too). Every change of mission state, the
live verdict among them, is decoded strictly with `onboard.protocol.decode_mission_state`.

Times: every `*_s` time in the review is seconds since the mission started RUNNING (negative before it; the
first mocap frame when no mission ran), on the recording's clock; `duration_s` is the span of the recording.

Outcome (`Review.outcome`, `outcome_strict`): per recorded mocap frame, the assignment (`sim.task.Assigner`)
and both success criteria (`sim.task.success_per_target`) with the mission's rho and D_thred: the same code
`ground.mission.SuccessJudge` runs live, over all frames at once. Within the mission's window (RUNNING until
the live terminal state, or the end of the file) the mission's criterion either never holds (failure), holds
longer than the longest interval between two live checks plus SAMPLING_SLACK_S (success: the live judge checks
the newest frame once per policy period, later when the ground station's loop runs late, which the spacing of
the recorded mission states shows; any check sees such a success), or holds only for shorter moments
("transient"): whether a check sees those depends on its phase, so the review takes the live verdict there and
says so. The other criterion is read, as live, on the frame the mission succeeded on. The live verdict is the
first terminal MissionState on `keys.mission_state` (`onboard.protocol.decode_mission_state`); every
disagreement is listed. Each RUNNING MissionState's flags are also checked against the frames the live judge
may have judged for it (`live_checks`).

Command latency (`latency_ms`): recorder receive time of a `run` command minus the capture time of the newest
mocap frame the recorder had received when the agent sent the command (the command's t_ns): sensing to command
on the network, including the agent's wait for its 10 Hz tick. `transport_ms`: the command's receive time
minus its own t_ns (the network alone). Contacts: surface gap (centre distance minus both radii from the
recorded fleet and mission metadata) below 0 in a mocap frame, valid bodies only; one event per run of frames.
HOLD and ESTOP episodes come from the robots' RobotStatus state changes (5 Hz), refined by their commands'
modes (10 Hz, and sent at once on an e-stop): times are known to about 0.1 s.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
import os
import re
import struct
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata

from onboard import keys, protocol, spec
from onboard.errors import MecaError
from onboard.spec import B_MIN
from sim.task import Assigner, success_per_target

SAMPLING_SLACK_S = 0.03  # a live check comes every policy period plus up to one 10 ms loop and one frame late
STALE_FRAME_PERIODS = 3  # ground.mission.STALE_FRAME_PERIODS: the live judge ignores older frames
TERMINAL_STATES = ("SUCCEEDED", "ABORTED", "TIMED_OUT")  # ground.mission.TERMINAL
STOPPED_STATES = ("HOLD", "ESTOP")  # robot states reported as episodes
_RECORD_HEAD = struct.Struct("<BQ")  # MCAP record: opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # Message record: channel id, sequence, log time, publish time
_OP_MESSAGE, _OP_CHANNEL = int(Opcode.MESSAGE), int(Opcode.CHANNEL)
_OP_CHUNK, _OP_FOOTER, _OP_MESSAGE_INDEX = int(Opcode.CHUNK), int(Opcode.FOOTER), int(Opcode.MESSAGE_INDEX)
_FAST_BATCH = 2048  # mission states per regular-expression pass
_NUM = rb"(-?[0-9][0-9.eE+-]*)"
_OPT = rb"(null|" + _NUM[1:-1] + rb")"
# The canonical JSON of onboard.protocol.encode (keys sorted, compact); anything else takes the json path.
_MISSION_STATE = re.compile(
    rb'^\{"criterion":"(paper|strict)","elapsed_s":' + _OPT + rb',"groups":\{[^{}]*\},"mission_id":"([^"]*)",'
    rb'"mocap_rate_hz":(?:null|-?[0-9][0-9.eE+-]*),"reason":"(?:[^"\\]|\\.)*","robots":\{[^{}]*\},'
    rb'"seq":([0-9]+),"state":"([A-Z_]+)","success_paper":(true|false),"success_strict":(true|false),'
    rb'"t_ns":([0-9]+),"time_limit_s":' + _NUM + rb',"v":1\}$',
    re.M,
)
_ASSIGN_CELLS = 4_000_000  # label-table rows x frames per Assigner call (bounds its temporary matrix)
_ASSIGN_BUDGET = 5_000_000  # label-table rows x frames above which only the frames that matter are assigned
_SUCCESS_CHUNK = 2048  # frames per success_per_target call
_INHERIT_ROWS = 64  # label tables from this many rows on are searched on every _INHERIT_STRIDE-th frame only
_INHERIT_STRIDE = 40  # (`_assign`); the frames between take that assignment where it provably wins there too
_INHERIT_SLACK_M = 1e-9  # [m] above the rounding of the assignment costs (about 1e-14 m)


_STREAM_ERRORS: tuple[type[BaseException], ...] = (McapError, struct.error, ValueError, EOFError, MemoryError)
with contextlib.suppress(ImportError):
    import zstandard

    _STREAM_ERRORS = (*_STREAM_ERRORS, zstandard.ZstdError)


class ReviewError(MecaError):
    """The file is not a flight log that can be reviewed (not MCAP, unreadable, or no mocap frames)."""


# --- Reading ------------------------------------------------------------------------------------------------


@dataclass
class MocapSeries:
    """Every mocap frame of the flight, sorted by capture time. E bodies, F frames.

    ids, kinds (E,); t_ns (F,) capture time [ns]; log_ns (F,) recorder receive time [ns]; seq (F,);
    pos (F, E, 2) [m, world frame], NaN where the frame lacks the body; valid (F, E) the body was in the frame
    and tracked (a body the tracker lost repeats its last pose with valid false).
    """

    ids: list[str]
    kinds: list[str]
    t_ns: np.ndarray
    log_ns: np.ndarray
    seq: np.ndarray
    pos: np.ndarray
    valid: np.ndarray

    def column(self, body_id: str) -> int | None:
        try:
            return self.ids.index(body_id)
        except ValueError:
            return None


@dataclass
class CommandSeries:
    """One robot's commands, sorted by send time: t_ns (send) and log_ns (receive) [ns], mode (str array),
    velocity (n, 2) [m/s]."""

    t_ns: np.ndarray
    log_ns: np.ndarray
    mode: np.ndarray
    velocity: np.ndarray


@dataclass
class StatusSeries:
    """One robot's status heartbeats, sorted by send time: t_ns, log_ns [ns], state (str array), mocap_age_ms,
    latency_p99_us (NaN where unknown), and the model digests it reported."""

    t_ns: np.ndarray
    log_ns: np.ndarray
    state: np.ndarray
    mocap_age_ms: np.ndarray
    latency_p99_us: np.ndarray
    model_sha256: set[str]
    dropped: int
    malformed: int
    auth_rejected: int


@dataclass(frozen=True)
class StateRecord:
    """A MissionState read by the fast path: the fields the review uses (a protocol.MissionState, strictly
    decoded, stands for every change of state; these records fill in the 10 Hz states in between)."""

    seq: int
    t_ns: int
    mission_id: str
    state: str
    criterion: str
    time_limit_s: float
    elapsed_s: float | None
    success_paper: bool
    success_strict: bool
    reason: str = ""


@dataclass
class Flight:
    """What `read_flight` decoded from one file (see the module docstring)."""

    path: Path
    metadata: dict[str, dict[str, str]]
    warnings: list[str]
    counts: dict[str, int]  # messages per topic (json channels)
    rejected: dict[str, int]  # payloads kept raw per topic (failed strict decoding when recorded)
    undecodable: dict[str, int]  # json messages this reader could not use, per topic
    first_log_ns: int | None
    last_log_ns: int | None
    complete: bool  # the file has its footer (the recorder finished it)
    recovery: dict[str, Any] | None  # what recover() reported, when the file had to be salvaged first
    mocap: MocapSeries | None
    commands: dict[str, CommandSeries]
    status: dict[str, StatusSeries]
    mission_states: list[tuple[int, protocol.MissionState | StateRecord]]  # (log_ns, state), by t_ns
    mission_commands: list[tuple[int, protocol.MissionCommand | None]]  # None: not a signed envelope
    events: list[tuple[int, str, str]]  # /log: (log_ns, level name, message)

    @property
    def fleet(self) -> str | None:
        return self.metadata.get("recorder", {}).get("fleet") or self.metadata.get("fleet", {}).get("fleet")


# --- Canonical mocap frames, decoded with array operations ---------------------------------------------------
#
# A recorded mocap frame is the canonical JSON of onboard.protocol.encode (sorted keys, no spaces), so every
# byte of it is either fixed or part of an id, a number, a kind or a flag. `_decode_frames` finds the '{' of each
# body and the frame's tail, then compares the fixed bytes and measures the variable ones, eight bytes at a time
# (64-bit words over the buffer, byte-parallel tests), for all frames of a batch at once. A frame whose bytes
# differ in any way from that layout is left to json.loads. Positions are read as json.loads reads them
# (`_numbers`). Velocities are not read (the review does not use them), only bracketed: null, or '[' and ']'
# around text that starts like a number and ends with a digit (a frame with a malformed number inside a velocity
# passes here; the recorder's strict decoding has refused such a frame when it recorded it).

_PAD = 96  # zero bytes after a decoded buffer, so that word reads near its end stay inside it
_ALL = np.uint64(2**64 - 1)
_HIGH = np.uint64(0x8080808080808080)  # the top bit of every byte: the flag of the byte tests below
_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_KEEP = np.array([(1 << (8 * k)) - 1 for k in range(8)] + [2**64 - 1], dtype=np.uint64)  # the low k bytes
_FRAME_BATCH = 2048  # frames per `_decode_frames` call (its arrays stay in the CPU caches)
_MESSAGE_BATCH = 8192  # messages per `_parse_messages` call


def _zero(y: np.ndarray) -> np.ndarray:
    """0x80 in every zero byte of the words y, exactly (no carries between bytes)."""
    return ~(((y & _LOW7) + _LOW7) | y | _LOW7)


def _eq(x: np.ndarray, byte: int) -> np.ndarray:
    return _zero(x ^ np.uint64(byte * 0x0101010101010101))


def _ge(x: np.ndarray, byte: int) -> np.ndarray:
    """0x80 in every byte >= byte (1 <= byte <= 0x80), for ASCII bytes."""
    return ((x | _HIGH) - np.uint64(byte * 0x0101010101010101)) & _HIGH


def _digit(x: np.ndarray) -> np.ndarray:
    return _ge(x, 48) & ~_ge(x, 58) & ~x  # ~x: ASCII bytes only


def _first(flags: np.ndarray) -> np.ndarray:
    """(m, w) words of byte flags -> the index of each row's first flagged byte, 8 w where there is none."""
    w = flags.shape[1]
    low = flags & (~flags + np.uint64(1))  # the lowest set bit: a power of two, exact as a float
    byte = (np.frexp(low.astype(np.float64))[1] - 8) // 8
    out = np.full(flags.shape[0], 8 * w)
    for k in range(w - 1, -1, -1):  # column by column: numpy reduces a short last axis slowly
        out = np.where(low[:, k] != 0, byte[:, k] + 8 * k, out)
    return out


def _all(flags: np.ndarray) -> np.ndarray:
    """Row-wise and of an (m, w) bool array."""
    out = flags[:, 0].copy()
    for k in range(1, flags.shape[1]):
        out &= flags[:, k]
    return out


def _keep(words: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(m, w) words with only the first n[i] bytes of each row (the others zero)."""
    return words & _KEEP[np.clip(n[:, None] - 8 * np.arange(words.shape[1]), 0, 8)]


def _words(view: np.ndarray, at: np.ndarray, w: int) -> np.ndarray:
    """The w words (8 w bytes) at each offset at: (m, w) uint64."""
    out = np.empty((at.size, w), dtype=np.uint64)
    for k in range(w):
        out[:, k] = view[at + 8 * k]
    return out


class _Literal:
    """Fixed bytes, compared a word at a time at many offsets."""

    def __init__(self, text: bytes) -> None:
        self.size = len(text)
        self.words = np.frombuffer(text + bytes(-len(text) % 8), "<u8").copy()
        self.keep = _KEEP[np.clip(len(text) - 8 * np.arange(self.words.size), 0, 8)]

    def at(self, view: np.ndarray, pos: np.ndarray) -> np.ndarray:
        ok = (view[pos] & self.keep[0]) == self.words[0]
        for k in range(1, self.words.size):
            ok &= (view[pos + 8 * k] & self.keep[k]) == self.words[k]
        return ok


_HEAD = _Literal(b'{"bodies":[')
_ID_OPEN = _Literal(b'{"id":"')
_KIND_OPEN = _Literal(b'","kind":"')
_KINDS = [_Literal(k.encode() + b'","position_m":[') for k in protocol.BODY_KINDS]
_VALID = _Literal(b'],"valid":')
_TRUE = _Literal(b'true,"velocity_mps":')
_FALSE = _Literal(b'false,"velocity_mps":')
_NULL = _Literal(b"null}")
_SEQ = _Literal(b'],"seq":')
_T_NS = _Literal(b',"t_ns":')
_END = _Literal(b',"v":1}')
_POW10 = np.array([10**i for i in range(20)], dtype=np.uint64)


def _uint_before(a: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The JSON unsigned integer between a ':' and a[stop] -> (int64 value, its first byte, ok): 1 to 19 digits,
    no leading zero, below 2**63."""
    g = a[(stop - 20)[:, None] + np.arange(20)]
    colon = g == 58
    n = np.where(colon.any(axis=1), colon[:, ::-1].argmax(axis=1), 0)  # the bytes after the last ':'
    cols = np.arange(20)[None, :]
    inside = cols >= (20 - n)[:, None]
    d = g - np.uint8(48)  # non-digits wrap around to >= 10
    ok = (n >= 1) & ((d < 10) | ~inside).all(axis=1)
    ok &= (g[np.arange(g.shape[0]), np.clip(20 - n, 0, 19)] != 48) | (n == 1)
    value = (np.where(inside & ok[:, None], d, 0).astype(np.uint64) * _POW10[19 - cols]).sum(
        axis=1, dtype=np.uint64
    )
    ok &= value < np.uint64(2**63)
    return np.where(ok, value, 0).astype(np.int64), stop - n, ok


# Numbers: the text becomes an integer mantissa by byte-parallel arithmetic (fast_float's eight-digit step), then
# mantissa / 10**k in x87 extended precision (64-bit significand): one correct rounding of the exact value. Its
# rounding to float64 is the correct one (what float() gives) unless the extended result lies exactly halfway
# between two doubles: rounding is monotonic, and those midpoints are representable in 64 bits, so the exact
# value and its extended rounding lie on the same side of every other midpoint. Halfway results, exponents, more
# than 19 digits, and platforms without that long double go through json.loads, one by one.
_LONG = (
    np.dtype(np.longdouble).itemsize == 16
    and np.finfo(np.longdouble).nmant == 63
    and np.longdouble(1) + np.longdouble(2.0**-63) != np.longdouble(1)  # the FPU rounds to 64 bits
)
_P10_LD = np.array([np.ldexp(np.longdouble(5**k), k) for k in range(23)], dtype=np.longdouble)  # exact
_P10_F8 = np.array([10.0**k for k in range(23)])  # exact
_ZEROS = np.uint64(0x3030303030303030)  # '00000000'
_BYTE = np.uint64(0xFF)


def _eight_digits(v: np.ndarray) -> np.ndarray:
    """Words of 8 ASCII digits, the first in the low byte -> their values (three multiply-shift steps)."""
    v = ((v & np.uint64(0x0F0F0F0F0F0F0F0F)) * np.uint64(2561)) >> np.uint64(8)
    v = ((v & np.uint64(0x00FF00FF00FF00FF)) * np.uint64(6553601)) >> np.uint64(16)
    return ((v & np.uint64(0x0000FFFF0000FFFF)) * np.uint64(42949672960001)) >> np.uint64(32)


def _digits_value(s: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(m, 3) words of ASCII digits, '0' after the first n[i] -> the integer of those n[i] digits (uint64; exact
    below 10**19)."""
    g = _eight_digits(s)
    n = np.maximum(n, 1)
    value = g[:, 0] * _POW10[np.clip(n - 8, 0, 19)] // _POW10[np.clip(8 - n, 0, 19)]
    value += g[:, 1] * _POW10[np.clip(n - 16, 0, 19)] // _POW10[np.clip(16 - n, 0, 19)]
    return value + g[:, 2] // _POW10[np.clip(24 - n, 0, 19)]


def _numbers(words: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The JSON numbers whose text is the first n[i] <= 23 bytes of words (m, 3) -> (float64 values, ok): what
    json.loads gives, where ok; the other rows (other forms, and text that is no JSON number) are left to
    `_number_texts`. Fast form: -?(0|[1-9][0-9]*)(.[0-9]+)?, the '.' within the first 8 bytes."""
    m, w = words.shape
    keep = _KEEP[np.clip(n[:, None] - 8 * np.arange(w), 0, 8)]
    w0 = words[:, 0] & keep[:, 0]
    neg = (w0 & _BYTE) == 45
    dots = _eq(w0, 46) & keep[:, 0]  # 0x80 on each '.' of the first word
    dot = _first(dots[:, None])
    has_dot = dot < 8
    # '-' and '.' become '0' (a leading zero; a zero digit, taken out below), and '0's follow the text.
    s = words.copy()
    s[:, 0] ^= (dots >> np.uint64(7)) * np.uint64(0x2E ^ 0x30) + neg.astype(np.uint64) * np.uint64(
        0x2D ^ 0x30
    )
    s = (s & keep) | (_ZEROS & ~keep)
    digit = _digit(s)
    ok = (n >= 1 + neg) & (n <= 23) & ((dots & (dots - np.uint64(1))) == 0)  # one '.' at most
    for k in range(w):
        ok &= digit[:, k] == _HIGH
    ok &= has_dot | (n <= 8)
    ok &= ~has_dot | ((dot >= neg + 1) & (dot <= n - 2))  # digits before and after the '.'
    lead = (w0 >> (neg.astype(np.uint64) * np.uint64(8))) & _BYTE
    ok &= (lead != 48) | (dot == neg + 1) | (n == neg + 1)  # no leading zero
    over = _KEEP[np.clip(n - 19, 0, 8)]  # beyond 19 bytes, those in front must be '0': no uint64 overflow
    ok &= (s[:, 0] & over) == (_ZEROS & over)
    mant = _digits_value(s, n)
    frac = np.clip(np.where(has_dot, n - 1 - dot, 0), 0, 22)  # decimals (up to 21)
    p = _POW10[np.minimum(frac, 17)]
    # The '.' stood for a zero digit: m' = I 10**(frac+1) + F, the mantissa I 10**frac + F. With 18 decimals or
    # more, I = m' // 10**(frac+1) is 0 (m' < 10**19).
    mant -= np.where(has_dot & (frac <= 17), np.uint64(9) * (mant // (p * np.uint64(10))) * p, np.uint64(0))
    if _LONG:
        x = mant.astype(np.longdouble) / _P10_LD[frac]
        ok &= (x.view(np.uint64)[::2] & np.uint64(0x7FF)) != np.uint64(0x400)  # a midpoint of two doubles
        v = x.astype(np.float64)
    else:  # both exact in float64: one correct rounding
        ok &= mant < np.uint64(2**53)
        v = mant.astype(np.float64) / _P10_F8[frac]
    return np.where(neg & (has_dot | (v != 0)), -v, v), ok  # json.loads reads '-0' as the integer 0


def _number_texts(raw: bytes, lo: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """json.loads of each number text raw[lo:lo + n] -> (float64 values, ok: it is a JSON number)."""
    v = np.zeros(lo.size)
    ok = np.zeros(lo.size, dtype=bool)
    for i, (s, k) in enumerate(zip(lo.tolist(), n.tolist(), strict=True)):
        try:
            x = json.loads(raw[s : s + k])
        except ValueError:
            continue
        if type(x) in (int, float):
            with contextlib.suppress(OverflowError):
                v[i], ok[i] = float(x), True
    return v, ok


def _uint_at(view: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The JSON unsigned integer at each pos -> (int64 value, its length, ok): 1 to 19 digits, no leading zero,
    below 2**63."""
    w = _words(view, pos, 3)
    n = _first(_HIGH & ~_digit(w))
    keep = _KEEP[np.clip(n[:, None] - 8 * np.arange(3), 0, 8)]
    value = _digits_value((w & keep) | (_ZEROS & ~keep), n)
    ok = (n >= 1) & (n <= 19) & (((w[:, 0] & _BYTE) != 48) | (n == 1)) & (value < np.uint64(2**63))
    return np.where(ok, value, 0).astype(np.int64), n, ok


def _number_at(
    raw: bytes, view: np.ndarray, pos: np.ndarray, ok: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The JSON number at each pos, ended by ',', ']' or '}' -> (float64 value, its length, ok)."""
    w = _words(view, pos, 3)
    n = np.minimum(_first(_eq(w, 44) | _eq(w, 93) | _eq(w, 125)), 23)
    v, good = _numbers(w, n)
    slow = np.flatnonzero(~good & ok)
    if slow.size:  # other forms of numbers, and text that is none
        v[slow], good[slow] = _number_texts(raw, pos[slow], n[slow])
    return v, n, good


def _string_at(view: np.ndarray, pos: np.ndarray, words: int) -> tuple[np.ndarray, np.ndarray]:
    """The text up to the next '"' at each pos (at most 8 words - 1 bytes) -> ((m, words) words, zero after the
    text; its length)."""
    w = _words(view, pos, words)
    n = _first(_eq(w, 34))
    return _keep(w, n), n


def _id_chars(w: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The n[i] bytes of words w are an id (onboard.keys.ID_RE)."""
    alnum = (_ge(w, 48) & ~_ge(w, 58)) | (_ge(w, 65) & ~_ge(w, 91)) | (_ge(w, 97) & ~_ge(w, 123))
    alnum &= ~w  # ASCII only
    allowed = alnum | _eq(w, 95) | _eq(w, 45) | ~_HIGH | ~_keep(np.full_like(w, _ALL), n)
    return (n >= 1) & (n <= 64) & _all(allowed == _ALL) & ((alnum[:, 0] & np.uint64(0x80)) != 0)


def _texts(w: np.ndarray) -> np.ndarray:
    """(m, k) words of zero-padded text -> an S(8 k) array."""
    return np.ascontiguousarray(w).view(np.uint8).reshape(w.shape[0], -1).view(f"S{8 * w.shape[1]}")[:, 0]


def _parse_messages(
    raw: bytes, starts: np.ndarray, ends: np.ndarray, layout: Sequence[Any]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Messages raw[starts[i]:ends[i]] (raw followed by _PAD zero bytes) of one canonical layout, parsed field
    by field for all of them at once -> (the fields by name, bool mask of the messages that match the layout
    exactly). Layout items: a _Literal, or (kind, name[, choices]) with kind uint, num, opt (a number or
    null: NaN), id, hex (lower-case hex, up to 64 digits), enum (one of the choices, up to the next '"')."""
    a = np.frombuffer(raw, np.uint8)
    view = np.ndarray((a.size - 7,), dtype="<u8", buffer=a, strides=(1,))
    pos = starts.copy()
    ok = np.ones(starts.size, dtype=bool)
    out: dict[str, np.ndarray] = {}
    for item in layout:
        if isinstance(item, _Literal):
            ok &= item.at(view, pos)
            pos = pos + item.size
        elif item[0] == "uint":
            out[item[1]], n, good = _uint_at(view, pos)
            ok &= good
            pos = pos + n
        elif item[0] in ("num", "opt"):
            null = _NULL4.at(view, pos) if item[0] == "opt" else np.zeros(pos.size, dtype=bool)
            v, n, good = _number_at(raw, view, pos, ok & ~null)
            out[item[1]] = np.where(null, np.nan, v)
            ok &= null | good
            pos = pos + np.where(null, 4, n)
        elif item[0] in ("id", "hex"):
            w, n = _string_at(view, pos, 2 if item[0] == "id" else 9)
            if item[0] == "id" and n.size and n.max() >= 16:
                w, n = _string_at(view, pos, 9)
            if item[0] == "id":
                ok &= _id_chars(w, n)
            else:
                hexdig = (
                    (_digit(w) | (_ge(w, 97) & ~_ge(w, 103) & ~w)) | ~_HIGH | ~_keep(np.full_like(w, _ALL), n)
                )
                ok &= (n <= 64) & _all(hexdig == _ALL)
            out[item[1]] = _texts(w)
            pos = pos + n
        else:  # enum
            code = np.full(pos.size, -1)
            size = np.zeros(pos.size, dtype=np.int64)
            for c, word in enumerate(item[2]):
                hit = _Literal(word.encode() + b'"').at(view, pos)
                code[hit], size[hit] = c, len(word)
            out[item[1]] = code
            ok &= code >= 0
            pos = pos + size
        pos = np.where(ok & (pos <= ends), pos, starts)  # a message that does not match stays in its bytes
    return out, ok & (pos == ends)


_NULL4 = _Literal(b"null")
_COMMAND_LAYOUT = (
    _Literal(b'{"action":'),
    ("uint", "action"),
    _Literal(b',"mode":"'),
    ("enum", "mode", protocol.COMMAND_MODES),
    _Literal(b'","robot_id":"'),
    ("id", "robot_id"),
    _Literal(b'","seq":'),
    ("uint", "seq"),
    _Literal(b',"t_ns":'),
    ("uint", "t_ns"),
    _Literal(b',"v":1,"velocity_mps":['),
    ("num", "vx"),
    _Literal(b","),
    ("num", "vy"),
    _Literal(b"]}"),
)
_STATUS_LAYOUT = (
    _Literal(b'{"auth_rejected":'),
    ("uint", "auth_rejected"),
    _Literal(b',"dropped":'),
    ("uint", "dropped"),
    _Literal(b',"latency_p50_us":'),
    ("opt", "latency_p50_us"),
    _Literal(b',"latency_p99_us":'),
    ("opt", "latency_p99_us"),
    _Literal(b',"malformed":'),
    ("uint", "malformed"),
    _Literal(b',"mocap_age_ms":'),
    ("opt", "mocap_age_ms"),
    _Literal(b',"model_sha256":"'),
    ("hex", "model_sha256"),
    _Literal(b'","robot_id":"'),
    ("id", "robot_id"),
    _Literal(b'","seq":'),
    ("uint", "seq"),
    _Literal(b',"state":"'),
    ("enum", "state", protocol.ROBOT_STATES),
    _Literal(b'","t_ns":'),
    ("uint", "t_ns"),
    _Literal(b',"v":1}'),
)


def _joined(items: Sequence[tuple[int, bytes]]) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray]:
    """Payloads joined with one byte between them and _PAD zero bytes after -> (bytes, starts, ends, log_ns)."""
    times, payloads = zip(*items, strict=True) if items else ((), ())
    lens = np.fromiter(map(len, payloads), np.int64, len(payloads))
    starts = np.cumsum(lens + 1) - lens - 1
    logs = np.fromiter(times, np.int64, len(times))
    return b"\n".join(payloads) + bytes(_PAD), starts, starts + lens, logs


@dataclass
class _MocapBatch:
    """Mocap frames decoded together: per frame t_ns, log_ns [ns], seq and its number of bodies; the batch's body
    ids and kinds in first-seen order; per body its index in those, position (m, 2) [m] and valid."""

    t_ns: np.ndarray
    log_ns: np.ndarray
    seq: np.ndarray
    counts: np.ndarray
    ids: list[str]
    kinds: list[str]
    body: np.ndarray
    xy: np.ndarray
    valid: np.ndarray


def _decode_frames(
    raw: bytes, starts: np.ndarray, ends: np.ndarray, logs: np.ndarray
) -> tuple[_MocapBatch | None, np.ndarray]:
    """The MocapFrames raw[starts[i]:ends[i]] (raw followed by _PAD zero bytes) that have the canonical layout,
    and the bool mask of those frames (the others are for json.loads)."""
    f = starts.size
    a = np.frombuffer(raw, np.uint8)
    view = np.ndarray((a.size - 7,), dtype="<u8", buffer=a, strides=(1,))  # view[i]: the 8 bytes from a[i]
    brace = np.flatnonzero(a == 123)  # '{': a frame's own and one per body
    if f == 0 or brace.size == 0:
        return None, np.zeros(f, dtype=bool)
    # The tail, read back from the end: ],"seq":S,"t_ns":T,"v":1}
    ok = (ends - starts >= 36) & _END.at(view, ends - _END.size) & _HEAD.at(view, starts)
    t_ns, t_at, ok_t = _uint_before(a, ends - _END.size)
    ok &= ok_t & _T_NS.at(view, t_at - _T_NS.size)
    seq, s_at, ok_s = _uint_before(a, t_at - _T_NS.size)
    tail = s_at - _SEQ.size  # the ']' after the last body
    ok &= ok_s & _SEQ.at(view, tail)
    ba, bb = np.searchsorted(brace, starts), np.searchsorted(brace, tail)
    ok &= (bb > ba) & (brace[np.minimum(ba, brace.size - 1)] == starts)
    n = np.where(ok, bb - ba - 1, 0)
    ok &= (n > 0) | (tail == starts + _HEAD.size)
    # Bodies: {"id":"ID","kind":"KIND","position_m":[X,Y],"valid":B,"velocity_mps":V}, each up to the next '{'
    m = int(n.sum())
    frame = np.repeat(np.arange(f), n)
    j = np.arange(m) - np.repeat(np.cumsum(n) - n, n)
    bi = ba[frame] + 1 + j
    b = brace[bi]
    last = j == n[frame] - 1
    be = np.where(last, tail[frame] - 1, brace[np.minimum(bi + 1, brace.size - 1)] - 2)  # the body's '}'
    good = _ID_OPEN.at(view, b) & (a[be] == 125) & (last | (a[be + 1] == 44))
    good &= (j > 0) | (b == starts[frame] + _HEAD.size)
    nw = 2  # words for an id (ids up to 15 bytes; else 8 words, as onboard.keys.ID_RE allows 64 bytes)
    idw = _words(view, b + 7, nw)
    id_len = _first(_eq(idw, 34))
    if m and id_len.max() >= 8 * nw:
        nw = 8
        idw = _words(view, b + 7, nw)
        id_len = _first(_eq(idw, 34))
    idw = _keep(idw, id_len)
    good &= (id_len >= 1) & (id_len <= 64)
    first, body = _distinct(idw, n)  # the id bytes are checked once per distinct id
    good &= _id_chars(idw[first], id_len[first])[body]
    e1 = b + 7 + id_len
    good &= _KIND_OPEN.at(view, e1)
    k0 = e1 + _KIND_OPEN.size
    kind = np.full(m, -1)
    p0 = np.zeros(m, dtype=np.int64)
    for code, lit in enumerate(_KINDS):
        sel = np.flatnonzero(a[k0] == ord(protocol.BODY_KINDS[code][0]))
        sel = sel[lit.at(view, k0[sel])]
        kind[sel] = code
        p0[sel] = k0[sel] + lit.size
    good &= kind >= 0
    # position: X up to the first ',', Y up to the first ']', at most 23 bytes each
    xw = _words(view, p0, 3)
    nx = np.minimum(_first(_eq(xw, 44)), 23)
    y0 = p0 + nx + 1
    yw = _words(view, y0, 3)
    ny = np.minimum(_first(_eq(yw, 93)), 23)
    lo, k = np.concatenate([p0, y0]), np.concatenate([nx, ny])  # x then y, in one pass
    v, ok_v = _numbers(np.concatenate([xw, yw]), k)
    slow = np.flatnonzero(~ok_v & np.concatenate([good, good]))
    if slow.size:  # other forms of numbers, and text that is none (that frame is for the json path)
        v[slow], ok_v[slow] = _number_texts(raw, lo[slow], k[slow])
    xy = v.reshape(2, m).T
    good &= ok_v[:m] & ok_v[m:] & (a[p0 + nx] == 44) & (a[y0 + ny] == 93)
    p_end = y0 + ny
    good &= _VALID.at(view, p_end)
    t0 = p_end + _VALID.size
    is_true = _TRUE.at(view, t0)
    v1 = t0 + np.where(is_true, _TRUE.size, _FALSE.size)
    good &= is_true | _FALSE.at(view, t0)
    null = (be == v1 + 4) & _NULL.at(view, v1)
    # "[vx,vy]": not read (the review does not use velocities); bracketed, a number's first and last byte inside
    pair = ~null & (a[v1] == 91) & (a[be - 1] == 93) & (be - v1 >= 5) & (be - v1 <= 50)
    c0, c1, c_end = a[v1 + 1], a[v1 + 2], a[be - 2]
    digit = (c0 >= 48) & (c0 <= 57)
    pair &= (digit | ((c0 == 45) & (c1 >= 48) & (c1 <= 57))) & (c_end >= 48) & (c_end <= 57)
    good &= null | pair
    ok[frame[~good]] = False
    if not ok.any():
        return None, ok
    keep = ok[frame]
    xy = xy[keep]
    counts, kinds, idw = n[ok], kind[keep], idw[keep]
    if not keep.all():  # the distinct ids of the frames taken
        first, body = _distinct(idw, counts)
    names = _texts(idw[first])
    batch = _MocapBatch(
        t_ns=t_ns[ok],
        log_ns=logs[ok],
        seq=seq[ok],
        counts=counts,
        ids=[x.decode() for x in names.tolist()],
        kinds=[protocol.BODY_KINDS[kinds[i]] for i in first.tolist()],
        body=body,
        xy=xy,
        valid=is_true[keep],
    )
    return batch, ok


def _distinct(keys: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, w) id words of the bodies of frames of counts bodies each -> (the first body of each distinct id, in
    first-seen order; each body's index in those)."""
    n0 = int(counts[0]) if counts.size else 0
    same = n0 > 0 and (counts == n0).all() and len(set(_texts(keys[:n0]).tolist())) == n0
    if same and (keys.reshape(-1, n0 * keys.shape[1]) == keys[:n0].reshape(-1)).all():
        return np.arange(n0), np.tile(np.arange(n0), counts.size)  # the common case: the same bodies
    if keys.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    _, first, inv = np.unique(_texts(keys), return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty(first.size, dtype=np.int64)
    rank[order] = np.arange(first.size)
    return first[order], rank[inv.reshape(-1)]


@functools.lru_cache(maxsize=4096)
def _topic_kind(topic: str) -> str | None:
    """What a channel carries: "log", a keys topic (keys.MOCAP, ...) or None."""
    if topic == "/log":
        return "log"
    try:
        return keys.parse(topic).topic
    except keys.KeyExprError:
        return None


_LOG_LEVELS = {0: "unknown", 1: "debug", 2: "info", 3: "warning", 4: "error", 5: "fatal"}


class _Collector:
    """Buckets the stream's messages by channel (chunks parsed here, not by the mcap package: the review
    reads a 10-minute log in seconds), then decodes each topic's messages in one loop (`finish`)."""

    def __init__(self) -> None:
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.counts: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.undecodable: dict[str, int] = {}
        self.first_log: int | None = None
        self.last_log: int | None = None
        self.footer = False
        self.data_end = False
        self.orphans = 0  # messages of a channel never defined
        self.bad_chunks = 0  # chunks that did not decompress or parse
        self.bad_records = 0
        self._buckets: dict[int, list[tuple[int, bytes]]] = {}
        self._counted: dict[int, int] = {}  # messages of topics the review does not decode, per channel
        # mocap frames: those `_decode_frames` read, by batch; those json.loads read: ((t_ns, log_ns, seq),
        # [(id, kind, x, y, valid)])
        self._mocap_batches: list[_MocapBatch] = []
        self._mocap_slow: list[tuple[tuple[int, int, int], list[tuple]]] = []
        self.commands: dict[str, list[tuple]] = {}  # json path: robot -> (t_ns, log_ns, mode, vx, vy)
        self._cmd_batches: list[tuple[np.ndarray, dict]] = []  # fast path: (log_ns, fields)
        self.status: dict[str, list[tuple]] = {}  # json path: robot -> (t_ns, log_ns, state, age, p99)
        self._status_batches: list[tuple[np.ndarray, dict]] = []  # fast path: (log_ns, fields)
        self._status_arrays: dict[str, list[tuple[np.ndarray, ...]]] = {}
        self.status_extra: dict[str, dict[str, Any]] = {}
        self.mission_states: list[tuple[int, protocol.MissionState | StateRecord]] = []
        self.mission_commands: list[tuple[int, protocol.MissionCommand | None]] = []
        self.events: list[tuple[int, str, str]] = []

    @staticmethod
    def _kind(channel: Channel) -> str | None:
        return _topic_kind(channel.topic)

    def add(self, record: Any) -> None:
        if isinstance(record, Chunk):
            self.add_chunk(record, None)
        elif isinstance(record, Message):
            self._buckets.setdefault(record.channel_id, []).append((record.log_time, record.data))
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Footer):
            self.footer = True
        elif isinstance(record, DataEnd):
            self.data_end = True
        # Schemas, indexes and statistics carry nothing the review needs.

    def add_chunk(self, chunk: Chunk, indexes: list[bytes] | None) -> None:
        """A chunk and the contents of the message index records that follow it (None when they may be
        incomplete, e.g. at the end of a truncated file): with them, messages are located from the index
        (vectorized) and those of topics the review does not decode are only counted."""
        try:
            buf = _decompress(chunk)
        except _STREAM_ERRORS:
            self.bad_chunks += 1
            return
        if not indexes or not self._indexed(buf, indexes):
            self._walk(buf, 0, len(buf))

    def _indexed(self, buf: bytes, indexes: list[bytes]) -> bool:
        a = np.frombuffer(buf, np.uint8)
        per_channel = []
        for raw in indexes:
            channel, nbytes = _INDEX_HEAD.unpack_from(raw, 0)
            entries = np.frombuffer(raw, dtype="<u8", count=nbytes // 8, offset=6).reshape(-1, 2)
            offs = entries[:, 1].astype(np.int64)
            if offs.size and (offs.min() < 0 or offs.max() + 31 > a.size):
                return False
            per_channel.append((channel, entries[:, 0].astype(np.int64), offs))
        offs = np.concatenate([o for _, _, o in per_channel]) if per_channel else np.zeros(0, np.int64)
        if offs.size == 0:
            return False
        if not np.all(a[offs] == _OP_MESSAGE):
            return False  # the index does not point at message records: walk the chunk instead
        lengths = a[offs[:, None] + np.arange(1, 9)].copy().view("<u8")[:, 0].astype(np.int64)
        ends = offs + 9 + lengths
        if ends.max() > a.size:
            return False
        # Records between the messages (the channels and schemas the chunk defines) are walked first.
        order = np.argsort(offs, kind="stable")
        so, se = offs[order], ends[order]
        gaps = np.flatnonzero(so[1:] > se[:-1])
        if so[0] > 0:
            self._walk(buf, 0, int(so[0]))
        for g in gaps.tolist():
            self._walk(buf, int(se[g]), int(so[g + 1]))
        if se[-1] < a.size:
            self._walk(buf, int(se[-1]), a.size)
        logs_all = np.concatenate([logs for _, logs, _ in per_channel])
        lo, hi = int(logs_all.min()), int(logs_all.max())
        self.first_log = lo if self.first_log is None else min(self.first_log, lo)
        self.last_log = hi if self.last_log is None else max(self.last_log, hi)
        at = 0
        for channel, logs, o in per_channel:
            m = o.size
            e = ends[at : at + m]
            at += m
            if m == 0:
                continue
            ch = self.channels.get(channel)
            if ch is not None and ch.message_encoding == "json" and self._kind(ch) not in _DECODED:
                self._counted[channel] = self._counted.get(channel, 0) + m  # not decoded: counted only
                continue
            payloads = [buf[x:y] for x, y in zip((o + 31).tolist(), e.tolist(), strict=True)]
            self._buckets.setdefault(channel, []).extend(zip(logs.tolist(), payloads, strict=True))
        return True

    def _walk(self, buf: bytes, start: int, stop: int) -> None:
        """The records of buf[start:stop], one by one."""
        buckets = self._buckets
        head, msg = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
        off, end = start, stop
        while off + 9 <= end:
            opcode, length = head(buf, off)
            body = off + 9
            off = body + length
            if off > end:
                self.bad_chunks += 1
                break
            if opcode == _OP_MESSAGE:
                channel, _seq, log, _pub = msg(buf, body)
                bucket = buckets.get(channel)
                if bucket is None:
                    bucket = buckets[channel] = []
                bucket.append((log, buf[body + 22 : off]))
            elif opcode == _OP_CHANNEL:
                ch = Channel.read(ReadDataStream(io.BytesIO(buf[body:off])))
                self.channels[ch.id] = ch

    def finish(self) -> None:
        """Decode every bucket (messages of channels never defined are counted as orphans)."""
        for channel_id, n in self._counted.items():
            topic = self.channels[channel_id].topic
            self.counts[topic] = self.counts.get(topic, 0) + n
        for channel_id, items in self._buckets.items():
            channel = self.channels.get(channel_id)
            if channel is None:
                self.orphans += len(items)
                continue
            if items:
                lo = min(items)[0]
                hi = max(items)[0]
                self.first_log = lo if self.first_log is None else min(self.first_log, lo)
                self.last_log = hi if self.last_log is None else max(self.last_log, hi)
            topic = channel.topic
            kind = self._kind(channel)
            if channel.message_encoding != "json":
                self.rejected[topic] = self.rejected.get(topic, 0) + len(items)
                if kind == keys.MISSION:
                    self.mission_commands += [(log, None) for log, _ in items]
                continue
            self.counts[topic] = self.counts.get(topic, 0) + len(items)
            decode = {
                keys.MOCAP: self._mocap,
                keys.CMD: self._command,
                keys.STATUS: self._status,
                keys.MISSION_STATE: self._mission_state,
                keys.MISSION: self._mission,
                "log": self._log,
            }.get(kind)
            if decode is None:
                continue
            fast = {
                keys.MOCAP: self._mocap_fast,
                keys.CMD: self._command_fast,
                keys.STATUS: self._status_fast,
                keys.MISSION_STATE: self._mission_state_fast,
            }
            if kind in fast:
                items = fast[kind](items)  # what the fast path could not take goes the json way
            bad = 0
            for log, data in items:
                try:
                    decode(data, log)
                except (ValueError, KeyError, TypeError, IndexError, protocol.WireError):
                    bad += 1
            if bad:
                self.undecodable[topic] = self.undecodable.get(topic, 0) + bad
        self._buckets.clear()

    def _mocap(self, data: bytes, log: int) -> None:
        o = json.loads(data)
        bodies = o["bodies"]
        stamps = (int(o["t_ns"]), log, int(o["seq"]))
        rows = [
            (b["id"], b["kind"], float(b["position_m"][0]), float(b["position_m"][1]), b["valid"] is True)
            for b in bodies
        ]
        self._mocap_slow.append((stamps, rows))

    def _mocap_fast(self, items: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        """Canonical frames by `_decode_frames`, in batches; the frames it does not take are returned for the
        json path."""
        rest: list[tuple[int, bytes]] = []
        for s in range(0, len(items), _FRAME_BATCH):
            part = items[s : s + _FRAME_BATCH]
            raw, starts, ends, logs = _joined(part)
            batch, taken = _decode_frames(raw, starts, ends, logs)
            if batch is not None:
                self._mocap_batches.append(batch)
            rest += [part[i] for i in np.flatnonzero(~taken).tolist()]
        return rest

    def _layout_fast(
        self, items: list[tuple[int, bytes]], layout: Sequence[Any], into: list[tuple[np.ndarray, dict]]
    ) -> list[tuple[int, bytes]]:
        """Canonical messages by `_parse_messages` (appended to into as (log_ns, fields)); the others are
        returned for the json path."""
        rest: list[tuple[int, bytes]] = []
        for s in range(0, len(items), _MESSAGE_BATCH):
            part = items[s : s + _MESSAGE_BATCH]
            raw, starts, ends, logs = _joined(part)
            fields, ok = _parse_messages(raw, starts, ends, layout)
            if ok.any():
                into.append((logs[ok], {k: v[ok] for k, v in fields.items()}))
            rest += [part[i] for i in np.flatnonzero(~ok).tolist()]
        return rest

    def _command_fast(self, items: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        return self._layout_fast(items, _COMMAND_LAYOUT, self._cmd_batches)

    def _status_fast(self, items: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        return self._layout_fast(items, _STATUS_LAYOUT, self._status_batches)

    def _command(self, data: bytes, log: int) -> None:
        o = json.loads(data)
        v = o["velocity_mps"]
        self.commands.setdefault(o["robot_id"], []).append(
            (int(o["t_ns"]), log, str(o["mode"]), float(v[0]), float(v[1]))
        )

    def _mission_state(self, data: bytes, log: int) -> None:
        self.mission_states.append((log, protocol.decode_mission_state(data)))

    def _mission_state_fast(self, items: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        """Canonical mission states by a regular expression; each change of state or mission id (the live
        verdict among them) is decoded strictly with onboard.protocol and replaces the fast record."""
        rest: list[tuple[int, bytes]] = []
        prev: tuple[str, str] | None = None
        for s in range(0, len(items), _FAST_BATCH):
            part = items[s : s + _FAST_BATCH]
            found = _MISSION_STATE.findall(b"\n".join([d for _, d in part]))
            if len(found) != len(part):
                rest += part
                continue
            for (log, data), (crit, elapsed, mid, seq, state, sp, ss, t, limit) in zip(
                part, found, strict=True
            ):
                key = (mid.decode(), state.decode())
                if key != prev:
                    prev = key
                    try:
                        self.mission_states.append((log, protocol.decode_mission_state(data)))
                    except protocol.WireError:
                        self.undecodable["mission_state"] = self.undecodable.get("mission_state", 0) + 1
                    continue
                self.mission_states.append(
                    (
                        log,
                        StateRecord(
                            int(seq),
                            int(t),
                            key[0],
                            key[1],
                            crit.decode(),
                            float(limit),
                            None if elapsed == b"null" else float(elapsed),
                            sp == b"true",
                            ss == b"true",
                        ),
                    )
                )
        return rest

    def _mission(self, data: bytes, log: int) -> None:
        try:
            self.mission_commands.append((log, protocol.decode_signed_mission(data).command))
        except protocol.WireError:
            self.mission_commands.append((log, None))  # e.g. an unsigned command from a stray process

    def _log(self, data: bytes, log: int) -> None:
        o = json.loads(data)
        self.events.append((log, _LOG_LEVELS.get(o.get("level"), "unknown"), str(o.get("message"))))

    def _status(self, data: bytes, log: int) -> None:
        o = json.loads(data)
        age, lat = o["mocap_age_ms"], o["latency_p99_us"]
        self._add_status(
            str(o["robot_id"]),
            int(o["t_ns"]),
            log,
            str(o["state"]),
            math.nan if age is None else float(age),
            math.nan if lat is None else float(lat),
            str(o["model_sha256"]),
            int(o["dropped"]),
            int(o["malformed"]),
            int(o["auth_rejected"]),
        )

    def _add_status(
        self,
        rid: str,
        t_ns: int,
        log: int,
        state: str,
        age: float,
        p99: float,
        sha: str,
        dropped: int,
        malformed: int,
        auth: int,
    ) -> None:
        self.status.setdefault(rid, []).append((t_ns, log, state, age, p99))
        extra = self.status_extra.get(rid)
        if extra is None:
            extra = self.status_extra[rid] = {"sha": set(), "dropped": 0, "malformed": 0, "auth": 0}
        extra["sha"].add(sha)
        extra["dropped"] = max(extra["dropped"], dropped)
        extra["malformed"] = max(extra["malformed"], malformed)
        extra["auth"] = max(extra["auth"], auth)

    # --- Arrays ---

    def mocap_series(self) -> MocapSeries | None:
        batches = list(self._mocap_batches)
        if self._mocap_slow:  # the frames json.loads read, as one more batch
            rows = [r for _, rs in self._mocap_slow for r in rs]
            names = {r[0]: r[1] for r in reversed(rows)}  # id -> kind where first seen
            index = {b: i for i, b in enumerate(dict.fromkeys(r[0] for r in rows))}
            batches.append(
                _MocapBatch(
                    t_ns=np.array([st[0] for st, _ in self._mocap_slow], dtype=np.int64),
                    log_ns=np.array([st[1] for st, _ in self._mocap_slow], dtype=np.int64),
                    seq=np.array([st[2] for st, _ in self._mocap_slow], dtype=np.int64),
                    counts=np.array([len(rs) for _, rs in self._mocap_slow], dtype=np.int64),
                    ids=list(index),
                    kinds=[names[b] for b in index],
                    body=np.array([index[r[0]] for r in rows], dtype=np.int64),
                    xy=np.array([(r[2], r[3]) for r in rows], dtype=np.float64).reshape(-1, 2),
                    valid=np.array([r[4] for r in rows], dtype=bool),
                )
            )
        if not batches:
            return None
        # Columns in first-seen order (the frames' body order): robots, targets, obstacles.
        column: dict[str, int] = {}
        kinds: list[str] = []
        for bt in batches:
            for b, k in zip(bt.ids, bt.kinds, strict=True):
                if b not in column:
                    column[b] = len(column)
                    kinds.append(k)
        t_ns = np.concatenate([bt.t_ns for bt in batches])
        f, e = t_ns.size, len(column)
        counts = np.concatenate([bt.counts for bt in batches])
        frame = np.repeat(np.arange(f), counts)
        cols = np.concatenate(
            [np.array([column[b] for b in bt.ids], dtype=np.int64)[bt.body] for bt in batches]
        )
        pos = np.full((f, e, 2), np.nan)
        valid = np.zeros((f, e), dtype=bool)
        pos[frame, cols] = np.concatenate([bt.xy for bt in batches])
        valid[frame, cols] = np.concatenate([bt.valid for bt in batches])
        order = np.argsort(t_ns, kind="stable")
        return MocapSeries(
            ids=list(column),
            kinds=kinds,
            t_ns=t_ns[order],
            log_ns=np.concatenate([bt.log_ns for bt in batches])[order],
            seq=np.concatenate([bt.seq for bt in batches])[order],
            pos=pos[order],
            valid=valid[order],
        )

    def command_series(self) -> dict[str, CommandSeries]:
        parts: dict[str, list[tuple[np.ndarray, ...]]] = {}
        modes = np.array(protocol.COMMAND_MODES)
        for log, f in self._cmd_batches:
            ids, inv = np.unique(f["robot_id"], return_inverse=True)
            v = np.stack([f["vx"], f["vy"]], axis=1)
            mode = modes[f["mode"]]
            for j, rid in enumerate(ids.tolist()):
                m = inv.reshape(-1) == j
                parts.setdefault(rid.decode(), []).append((f["t_ns"][m], log[m], mode[m], v[m]))
        for rid, rows in self.commands.items():
            parts.setdefault(rid, []).append(
                (
                    np.array([r[0] for r in rows], dtype=np.int64),
                    np.array([r[1] for r in rows], dtype=np.int64),
                    np.array([r[2] for r in rows], dtype=str),
                    np.array([(r[3], r[4]) for r in rows], dtype=np.float64).reshape(-1, 2),
                )
            )
        out = {}
        for rid, ps in parts.items():
            t = np.concatenate([p[0] for p in ps])
            order = np.argsort(t, kind="stable")
            out[rid] = CommandSeries(
                t_ns=t[order],
                log_ns=np.concatenate([p[1] for p in ps])[order],
                mode=np.concatenate([p[2] for p in ps])[order],
                velocity=np.concatenate([p[3] for p in ps])[order],
            )
        return out

    def status_series(self) -> dict[str, StatusSeries]:
        states = np.array(protocol.ROBOT_STATES)
        for log, f in self._status_batches:  # into the json path's per-robot form, a robot at a time
            ids, inv = np.unique(f["robot_id"], return_inverse=True)
            t, age, p99 = f["t_ns"], f["mocap_age_ms"], f["latency_p99_us"]
            counters = np.stack([f["dropped"], f["malformed"], f["auth_rejected"]], axis=1)
            state = states[f["state"]]
            for j, rid_b in enumerate(ids.tolist()):
                m = inv.reshape(-1) == j
                rid = rid_b.decode()
                self._status_arrays.setdefault(rid, []).append((t[m], log[m], state[m], age[m], p99[m]))
                extra = self.status_extra.setdefault(
                    rid, {"sha": set(), "dropped": 0, "malformed": 0, "auth": 0}
                )
                extra["sha"] |= {x.decode() for x in np.unique(f["model_sha256"][m]).tolist()}
                mx = counters[m].max(axis=0)
                extra["dropped"] = max(extra["dropped"], int(mx[0]))
                extra["malformed"] = max(extra["malformed"], int(mx[1]))
                extra["auth"] = max(extra["auth"], int(mx[2]))
        self._status_batches.clear()
        for rid, rows in self.status.items():
            self._status_arrays.setdefault(rid, []).append(
                (
                    np.array([r[0] for r in rows], dtype=np.int64),
                    np.array([r[1] for r in rows], dtype=np.int64),
                    np.array([r[2] for r in rows], dtype=str),
                    np.array([r[3] for r in rows], dtype=np.float64),
                    np.array([r[4] for r in rows], dtype=np.float64),
                )
            )
        self.status.clear()
        out = {}
        for rid, parts in self._status_arrays.items():
            t = np.concatenate([p[0] for p in parts])
            order = np.argsort(t, kind="stable")
            extra = self.status_extra[rid]
            out[rid] = StatusSeries(
                t_ns=t[order],
                log_ns=np.concatenate([p[1] for p in parts])[order],
                state=np.concatenate([p[2] for p in parts])[order],
                mocap_age_ms=np.concatenate([p[3] for p in parts])[order],
                latency_p99_us=np.concatenate([p[4] for p in parts])[order],
                model_sha256=extra["sha"] - {""},
                dropped=extra["dropped"],
                malformed=extra["malformed"],
                auth_rejected=extra["auth"],
            )
        self._status_arrays.clear()
        return out


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return chunk.data
    raise ValueError(f"unsupported chunk compression {chunk.compression!r}")


_INDEX_HEAD = struct.Struct("<HI")  # MessageIndex: channel id, bytes of (log time, offset) entries
_DECODED = (keys.MOCAP, keys.CMD, keys.STATUS, keys.MISSION_STATE, keys.MISSION, "log")  # topics read
_CHUNK_HEAD = struct.Struct(
    "<QQQII"
)  # Chunk: message start and end time, uncompressed size and crc, len(compr.)
_U64 = struct.Struct("<Q")
_PARSED = {
    int(Opcode.CHANNEL): Channel.read,
    int(Opcode.METADATA): Metadata.read,
    int(Opcode.MESSAGE): None,  # Message.read needs the record length
    int(Opcode.FOOTER): Footer.read,
    int(Opcode.DATA_END): DataEnd.read,
}


@dataclass
class _StreamEnd:
    """How the read ended: at byte `at` of `size`, inside a partial record (its name) or not; the last error."""

    size: int
    at: int
    partial: str | None = None
    error: str | None = None


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


def _stream(path: Path, collector: _Collector) -> _StreamEnd:
    """Read the file record by record (no index needed; message indexes, chunk indexes and statistics are
    skipped), hand the records to collector, then decode. Stops at the first record the file ends inside of;
    a record that does not parse is counted and skipped."""
    import mmap

    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            off = 8  # after the magic
            end = _StreamEnd(size, off)
            head = _RECORD_HEAD.unpack_from
            pending: tuple[Chunk, list[bytes]] | None = None  # a chunk waits for its message indexes
            while off < size:
                if off + 9 > size:
                    end.partial = "record header"
                    break
                opcode, length = head(buf, off)
                body = off + 9
                stop = body + length
                if stop > size:
                    end.partial = _opname(opcode)
                    break
                if opcode == _OP_MESSAGE_INDEX and pending is not None:
                    pending[1].append(bytes(buf[body:stop]))
                    off = end.at = stop
                    continue
                if pending is not None:  # the record after a chunk's indexes: they are complete
                    collector.add_chunk(*pending)
                    pending = None
                try:
                    if opcode == _OP_CHUNK:
                        t0, t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(buf, body)
                        p = body + 32
                        compression = bytes(buf[p : p + clen]).decode()
                        (dlen,) = _U64.unpack_from(buf, p + clen)
                        data = bytes(buf[p + clen + 8 : p + clen + 8 + dlen])
                        pending = (Chunk(compression, data, t1, t0, crc, usize), [])
                    elif opcode in _PARSED:
                        stream = ReadDataStream(io.BytesIO(buf[body:stop]))
                        reader = _PARSED[opcode]
                        collector.add(Message.read(stream, length) if reader is None else reader(stream))
                except _STREAM_ERRORS as exc:
                    collector.bad_records += 1
                    end.error = f"{_opname(opcode)} record at byte {off}: {type(exc).__name__} {exc}".strip()
                off = stop
                end.at = off
                if opcode == _OP_FOOTER:
                    break
            if pending is not None:  # the file ends after a chunk: its indexes may be cut, walk it
                collector.add_chunk(pending[0], None)
        finally:
            buf.close()
    collector.finish()
    return end


def read_flight(path: str | os.PathLike[str]) -> Flight:
    """Decode a flight log (complete, recovered or truncated) into a Flight; never raises for a truncated file.

    Raises ReviewError when the file is missing, is not MCAP, or holds no message at all.
    """
    path = Path(path)
    if not path.is_file():
        raise ReviewError(f"{path}: no such file")
    with open(path, "rb") as fh:
        magic = fh.read(8)
    if magic != b"\x89MCAP0\r\n":
        raise ReviewError(f"{path}: not an MCAP file (bad magic)")
    warnings: list[str] = []
    col = _Collector()
    end = _stream(path, col)
    if end.partial is not None:
        warnings.append(
            f"the file ends inside a {end.partial} record (byte {end.at} of {end.size}): its recorder was "
            "killed or the file was cut; reviewed everything before it (up to the recorder's flush interval "
            "of data at the end is missing; `meca log recover` writes a complete copy)"
        )
    elif not col.footer:
        warnings.append("the file has no footer (its recorder did not finish it): reviewed what is there")
    if col.bad_chunks or col.bad_records:
        warnings.append(
            f"skipped {col.bad_chunks} corrupt chunks and {col.bad_records} unreadable records"
            + (f" (last: {end.error})" if end.error else "")
        )
    if col.orphans:
        warnings.append(f"skipped {col.orphans} messages of channels the file never defines")
    recovery = None
    if "recovery" in col.metadata:
        rec = col.metadata["recovery"]
        recovery = dict(rec)
        if rec.get("had_footer") == "false":
            warnings.append(
                f"this file was recovered from {rec.get('source')}: {rec.get('dropped_bytes', '?')} bytes "
                f"at the end of the original were lost ({rec.get('partial_record') or 'no partial record'})"
            )
    if "recorder_end" not in col.metadata:
        warnings.append(
            "no recorder_end metadata: the recorder did not stop cleanly (the end may be missing)"
        )
    if not col.counts and not col.rejected:
        raise ReviewError(f"{path}: no messages in the file ({end.size} bytes)")
    for topic, n in sorted(col.undecodable.items()):
        warnings.append(f"{n} messages on {topic} could not be decoded and were skipped")
    return Flight(
        path=path,
        metadata=col.metadata,
        warnings=warnings,
        counts=col.counts,
        rejected=col.rejected,
        undecodable=col.undecodable,
        first_log_ns=col.first_log,
        last_log_ns=col.last_log,
        complete=col.footer and end.partial is None and not (col.bad_chunks or col.bad_records),
        recovery=recovery,
        mocap=col.mocap_series(),
        commands=col.command_series(),
        status=col.status_series(),
        mission_states=sorted(col.mission_states, key=lambda s: s[1].t_ns),
        mission_commands=col.mission_commands,
        events=col.events,
    )


def is_complete(path: str | os.PathLike[str]) -> bool:
    """The file ends with an MCAP footer and magic (its writer finished it)."""
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as fh:
            SeekingReader(fh).get_summary()
    except (*_STREAM_ERRORS, OSError, StopIteration):
        return False
    return True


@contextlib.contextmanager
def readable_copy(path: str | os.PathLike[str], warnings: list[str]) -> Iterator[Path]:
    """The file itself when it is complete, else a complete copy made by `ground.recorder.recover` in a
    temporary folder (removed afterwards); what recover reports is appended to warnings."""
    from ground.recorder import recover

    path = Path(path)
    if not path.is_file():
        raise ReviewError(f"{path}: no such file")
    if is_complete(path):
        yield path
        return
    with tempfile.TemporaryDirectory(prefix="meca-log-") as tmp:
        fixed = Path(tmp) / "recovered.mcap"
        try:
            report = recover(path, fixed)
        except MecaError as exc:
            raise ReviewError(f"{path}: cannot be read or salvaged: {exc}") from None
        warnings.append(f"{path} is incomplete (its recorder did not finish it): read a recovered copy")
        warnings.extend(report.summary().splitlines()[1:])
        yield fixed


# --- Flight configuration from the metadata -----------------------------------------------------------------


@dataclass(frozen=True)
class Setup:
    """What the review needs from the fleet and mission metadata (paper defaults where it is missing)."""

    robot_ids: tuple[str, ...]
    target_ids: tuple[str, ...]
    obstacle_ids: tuple[str, ...]
    radii_m: Mapping[str, float]
    obstacle_pos_m: Mapping[str, tuple[float, float]]
    rho_m: float
    d_thred_m: float
    criterion: str
    time_limit_s: float | None
    policy_period_s: float
    arena_m: tuple[tuple[float, float], tuple[float, float]] | None
    model_sha256: str


def _json_field(record: Mapping[str, str], key: str, default: Any = None) -> Any:
    value = record.get(key)
    if value is None:
        return default
    try:
        return json.loads(value)
    except ValueError:
        return value


def flight_setup(flight: Flight, warnings: list[str]) -> Setup:
    """Robots, targets, obstacles, radii and the task parameters of the flight, from its metadata records (the
    recorder's `config_metadata`), falling back to the bodies' kinds in the mocap frames and the paper's values."""
    fleet_md = flight.metadata.get("fleet", {})
    mission_md = flight.metadata.get("mission", {})
    kinds = dict(zip(flight.mocap.ids, flight.mocap.kinds, strict=True)) if flight.mocap else {}
    radii: dict[str, float] = {}
    robots_cfg = _json_field(fleet_md, "robots") or []
    robot_ids = tuple(r["id"] for r in robots_cfg if r.get("enabled", True))
    radii.update({r["id"]: float(r.get("radius_m", spec.ROBOT_RADIUS_M)) for r in robots_cfg})
    if not robot_ids:
        robot_ids = tuple(b for b, k in kinds.items() if k == "robot")
        if fleet_md == {}:
            warnings.append("no fleet metadata: robots are the mocap bodies of kind robot, radius 0.05 m")
    targets_cfg = _json_field(mission_md, "targets") or []
    obstacles_cfg = _json_field(mission_md, "obstacles") or []
    target_ids = tuple(t["id"] for t in targets_cfg)
    radii.update({t["id"]: float(t.get("radius_m", spec.TARGET_RADIUS_M)) for t in targets_cfg})
    obstacle_pos = {o["id"]: (float(o["position_m"][0]), float(o["position_m"][1])) for o in obstacles_cfg}
    radii.update({o["id"]: float(o.get("radius_m", spec.OBSTACLE_RADIUS_M)) for o in obstacles_cfg})
    if not mission_md:
        warnings.append(
            "no mission metadata: targets and obstacles are the mocap bodies of those kinds, with the paper's "
            f"radii, rho {spec.RHO_M} m and D_thred {spec.D_THRED_M} m"
        )
        target_ids = tuple(b for b, k in kinds.items() if k == "target")
    obstacle_ids = tuple(obstacle_pos) or tuple(b for b, k in kinds.items() if k == "obstacle")
    defaults = {
        "robot": spec.ROBOT_RADIUS_M,
        "target": spec.TARGET_RADIUS_M,
        "obstacle": spec.OBSTACLE_RADIUS_M,
    }
    for b, k in kinds.items():
        radii.setdefault(b, defaults.get(k, spec.ROBOT_RADIUS_M))
    arena = _json_field(mission_md, "arena")
    rate = float(_json_field(mission_md, "policy_rate_hz", 1.0 / spec.DT_S))
    limit = _json_field(mission_md, "time_limit_s")
    return Setup(
        robot_ids=robot_ids,
        target_ids=target_ids,
        obstacle_ids=obstacle_ids,
        radii_m=radii,
        obstacle_pos_m=obstacle_pos,
        rho_m=float(_json_field(mission_md, "rho_m", spec.RHO_M)),
        d_thred_m=float(_json_field(mission_md, "d_thred_m", spec.D_THRED_M)),
        criterion=str(mission_md.get("success", "paper")),
        time_limit_s=None if limit is None else float(limit),
        policy_period_s=1.0 / rate,
        arena_m=None if not arena else (tuple(arena["x_m"]), tuple(arena["y_m"])),
        model_sha256=flight.metadata.get("model", {}).get("sha256", ""),
    )


# --- Per-frame analysis -------------------------------------------------------------------------------------


@dataclass
class FrameAnalysis:
    """Arrays over the F mocap frames (see Setup for N robots, K targets, L obstacles).

    robots (F, N, 2), targets (F, K, 2), obstacles (F, L, 2) [m], NaN where absent; tracked (F,): every robot
    and target in the frame and valid (what SuccessJudge needs); groups (F, N) target index (-1 untracked);
    success_paper, success_strict (F, K) per target; radius_err_m (F, K): mean |dist - rho| of the group;
    radius_err_max_m (F, K); spacing_err_m (F, K): mean |gap - d| over the group's cyclic neighbours around
    its target (the strict criterion's spacing), spacing_err_max_m (F, K); gap_rr (F, P) surface gaps [m] of
    the robot pairs `pairs` (P, 2); gap_rt (F, N, K); gap_ro (F, N, L).

    Success is exact on every frame. The assignment runs on every tracked frame unless its label table times
    the frames exceeds _ASSIGN_BUDGET (10 robots on 2 targets: 912 rows); then it runs on every frame where
    some target has at least B robots within rho + D_thred (the only frames where success is possible) and
    once per policy period, and is held in between for the group errors (`groups_every_frame` False).
    """

    t_s: np.ndarray
    robots: np.ndarray
    targets: np.ndarray
    obstacles: np.ndarray
    robot_valid: np.ndarray
    tracked: np.ndarray
    groups: np.ndarray
    success_paper: np.ndarray
    success_strict: np.ndarray
    radius_err_m: np.ndarray
    radius_err_max_m: np.ndarray
    spacing_err_m: np.ndarray
    spacing_err_max_m: np.ndarray
    pairs: np.ndarray
    gap_rr: np.ndarray
    gap_rt: np.ndarray
    gap_ro: np.ndarray
    groups_every_frame: bool = True  # False: assigned on candidate frames and per policy period, held between


def _columns(mocap: MocapSeries, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Positions (F, n, 2) and valid flags (F, n) of these bodies (NaN / False where a body is never seen)."""
    f = mocap.t_ns.shape[0]
    pos = np.full((f, len(ids), 2), np.nan)
    ok = np.zeros((f, len(ids)), dtype=bool)
    for j, b in enumerate(ids):
        c = mocap.column(b)
        if c is not None:
            pos[:, j] = mocap.pos[:, c]
            ok[:, j] = mocap.valid[:, c]
    return pos, ok


def analyse_frames(mocap: MocapSeries, setup: Setup, t0_ns: int) -> FrameAnalysis:
    """Assignment, success, group errors and surface gaps on every frame, vectorized over frames."""
    rp, r_ok = _columns(mocap, setup.robot_ids)
    tp, t_ok = _columns(mocap, setup.target_ids)
    op, o_ok = _columns(mocap, setup.obstacle_ids)
    for j, o in enumerate(setup.obstacle_ids):  # static: from the mission where the frames lack them
        if not o_ok[:, j].any() and o in setup.obstacle_pos_m:
            op[:, j] = setup.obstacle_pos_m[o]
            o_ok[:, j] = True
    f, n, k = rp.shape[0], rp.shape[1], tp.shape[1]
    tracked = r_ok.all(axis=1) & t_ok.all(axis=1) & (n > 0) & (k > 0)
    groups = np.full((f, n), -1, dtype=np.int64)
    sp = np.zeros((f, k), dtype=bool)
    ss = np.zeros((f, k), dtype=bool)
    exact = True
    idx = np.flatnonzero(tracked)
    assigner = None
    if idx.size and k > 0:
        try:
            assigner = Assigner(n, k)
        except ValueError:
            assigner = None  # fewer robots than k groups of B: no assignment (and no success) exists
    if assigner is not None:
        # A target can only be encircled (either criterion) on a frame where at least B robots are within
        # rho + D_thred of it: on the other frames success is false whatever the assignment.
        dist = np.hypot(
            rp[:, :, None, 0] - tp[:, None, :, 0], rp[:, :, None, 1] - tp[:, None, :, 1]
        )  # (F, N, K)
        near = dist <= setup.rho_m + setup.d_thred_m
        candidate = tracked & ((near.sum(axis=1) >= B_MIN).any(axis=1))
        rows = assigner.n_label_vectors if assigner.uses_table else 1
        assign = tracked
        if rows * idx.size > _ASSIGN_BUDGET:
            # A big label table (e.g. 912 rows for 10 robots on 2 targets): assign exactly on the candidate
            # frames and once per policy period (as the live judge does), and hold the assignment in between
            # for the group errors.
            per = max(1, round(setup.policy_period_s / max(np.median(np.diff(mocap.t_ns)) * 1e-9, 1e-6)))
            tick = np.zeros(f, dtype=bool)
            tick[::per] = True
            assign = tracked & (candidate | tick)
            exact = bool(assign.sum() == idx.size)
        sel_all = np.flatnonzero(assign)
        groups[sel_all] = _assign(assigner, rp[sel_all], tp[sel_all], dist[sel_all])
        if not exact:  # hold the last assignment over the frames in between (tracked frames only)
            last = np.maximum.accumulate(np.where(assign, np.arange(f), -1))
            fill = tracked & ~assign & (last >= 0)
            groups[fill] = groups[last[fill]]
        cand = np.flatnonzero(candidate)
        for s in range(0, cand.size, _SUCCESS_CHUNK):
            sel = cand[s : s + _SUCCESS_CHUNK]
            g = groups[sel]
            sp[sel] = success_per_target(rp[sel], tp[sel], g, "paper", setup.rho_m, setup.d_thred_m)
            ss[sel] = success_per_target(rp[sel], tp[sel], g, "strict", setup.rho_m, setup.d_thred_m)
    rad_mean, rad_max, spc_mean, spc_max = _group_errors(rp, tp, groups, setup.rho_m)

    radius = np.array([setup.radii_m.get(r, spec.ROBOT_RADIUS_M) for r in setup.robot_ids])
    t_rad = np.array([setup.radii_m.get(t, spec.TARGET_RADIUS_M) for t in setup.target_ids])
    o_rad = np.array([setup.radii_m.get(o, spec.OBSTACLE_RADIUS_M) for o in setup.obstacle_ids])
    # Gaps only between tracked bodies. Computed body-major ((pairs, F) rows, x and y apart: contiguous), and
    # kept so: the arrays below are transposed views, (F, ...) as documented, whose columns are contiguous.
    (rx, ry), (tx, ty), (ox, oy) = (
        (np.where(ok, pos[..., 0], np.nan).T.copy(), np.where(ok, pos[..., 1], np.nan).T.copy())
        for pos, ok in ((rp, r_ok), (tp, t_ok), (op, o_ok))
    )
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.intp).reshape(-1, 2)
    a, b = pairs[:, 0], pairs[:, 1]
    gap_rr = (np.hypot(rx[a] - rx[b], ry[a] - ry[b]) - (radius[a] + radius[b])[:, None]).T
    gap_rt = (
        np.hypot(rx[:, None] - tx[None], ry[:, None] - ty[None])
        - (radius[:, None] + t_rad[None, :])[..., None]
    ).transpose(2, 0, 1)
    gap_ro = (
        np.hypot(rx[:, None] - ox[None], ry[:, None] - oy[None])
        - (radius[:, None] + o_rad[None, :])[..., None]
    ).transpose(2, 0, 1)
    return FrameAnalysis(
        t_s=(mocap.t_ns - t0_ns) * 1e-9,
        robots=rp,
        targets=tp,
        obstacles=op,
        robot_valid=r_ok,
        tracked=tracked,
        groups=groups,
        success_paper=sp,
        success_strict=ss,
        radius_err_m=rad_mean,
        radius_err_max_m=rad_max,
        spacing_err_m=spc_mean,
        spacing_err_max_m=spc_max,
        pairs=pairs,
        gap_rr=gap_rr,
        gap_rt=gap_rt,
        gap_ro=gap_ro,
        groups_every_frame=exact,
    )


def _assign(assigner: Assigner, rp: np.ndarray, tp: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The assignment `sim.task.Assigner` makes on each of these frames: (B, N) target index per robot.
    rp (B, N, 2), tp (B, K, 2) [m]; dist (B, N, K) [m] their distances.

    With a big label table (10 robots on 2 targets: 912 rows) the Assigner runs on every _INHERIT_STRIDE-th
    frame (the reference) and on the frames where the following bound does not decide. A labelling's cost is
    the sum over robots of the distance to its target: from the reference to a later frame it changes by at
    most delta = sum_i max_k |d_ik(frame) - d_ik(reference)|, so a reference labelling that is cheaper than any
    other by more than 2 delta is still the cheapest there, by more than the costs' rounding (the slack): the
    Assigner would pick it. Same result as assigning every frame; ties are left to the Assigner.
    """
    rows = assigner.n_label_vectors if assigner.uses_table else 1
    step = max(64, _ASSIGN_CELLS // max(rows, 1))

    def direct(idx: np.ndarray) -> np.ndarray:
        out = np.empty((idx.size, rp.shape[1]), dtype=np.int64)
        for s in range(0, idx.size, step):
            out[s : s + step] = assigner(rp[idx[s : s + step]], tp[idx[s : s + step]])
        return out

    b, n = rp.shape[0], rp.shape[1]
    if rows < _INHERIT_ROWS or b <= _INHERIT_STRIDE:
        return direct(np.arange(b))
    k = tp.shape[1]
    refs = np.arange(0, b, _INHERIT_STRIDE)
    groups = np.empty((b, n), dtype=np.int64)
    groups[refs] = direct(refs)
    table = assigner.table  # (rows, N): every feasible labelling
    one_hot = np.zeros((rows, n * k))
    one_hot[np.arange(rows)[:, None], np.arange(n) * k + table] = 1.0
    margin = np.zeros(refs.size)
    for s in range(0, refs.size, step):
        cost = dist[refs[s : s + step]].reshape(-1, n * k) @ one_hot.T  # (refs, rows) [m]
        two = np.partition(cost, 1, axis=1)
        ok = (table[cost.argmin(axis=1)] == groups[refs[s : s + step]]).all(axis=1)
        margin[s : s + step] = np.where(ok, two[:, 1] - two[:, 0], 0.0)
    ref = np.arange(b) // _INHERIT_STRIDE
    change = np.abs(dist - dist[refs][ref])
    delta = (
        change.max(axis=2).sum(axis=1) if k > 2 else np.maximum(change[..., 0], change[..., -1]).sum(axis=1)
    )
    inherit = margin[ref] > 2.0 * delta + _INHERIT_SLACK_M
    inherit[refs] = False
    groups[inherit] = groups[refs][ref[inherit]]
    rest = np.flatnonzero(~inherit)
    rest = rest[rest % _INHERIT_STRIDE != 0]
    if rest.size:
        groups[rest] = direct(rest)
    return groups


def _robot_sum(x: np.ndarray) -> np.ndarray:
    """Row sums of an (F, N) array, robot after robot: the order (and rounding) of numpy's sum over the middle
    axis of an (F, N, K) array."""
    acc = x[:, 0].copy()
    for i in range(1, x.shape[1]):
        acc += x[:, i]
    return acc


def _group_errors(
    rp: np.ndarray, tp: np.ndarray, groups: np.ndarray, rho: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame and group: mean and max |dist to target - rho|, and mean and max |gap - d| between cyclic
    neighbours sorted by angle around the target (d = 2 rho sin(pi / n), eq. (1)). NaN where untracked.
    (x and y apart and a group at a time: (F, N) arrays, not (F, N, 2) or (F, N, K).)"""
    f, n = groups.shape
    k = tp.shape[1]
    nan = np.full((f, k), np.nan)
    if f == 0 or n == 0 or k == 0:
        return nan, nan.copy(), nan.copy(), nan.copy()
    ok = groups >= 0
    g = np.where(ok, groups, 0)
    rx, ry = rp[..., 0], rp[..., 1]
    relx = rx - np.take_along_axis(tp[..., 0], g, axis=1)
    rely = ry - np.take_along_axis(tp[..., 1], g, axis=1)
    err = np.abs(np.hypot(relx, rely) - rho)  # (F, N) [m]
    member = [(g == c) & ok for c in range(k)]
    size = np.stack([m.sum(axis=1) for m in member], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rad_mean = np.where(size > 0, np.stack([_robot_sum(err * m) for m in member], axis=1) / size, np.nan)
        rad_max = np.where(
            size > 0, np.stack([np.where(m, err, -np.inf).max(axis=1) for m in member], axis=1), np.nan
        )
    # Sort the robots by (group, angle around the own target); each one's successor is the next robot of the
    # same group in that order, the group's first robot after its last.
    angle = np.mod(np.arctan2(rely, relx), 2.0 * np.pi) / (2.0 * np.pi)  # [0, 1)
    order = np.argsort(np.where(ok, g + angle, np.inf), axis=1)
    gs = np.take_along_axis(np.where(ok, g, -1), order, axis=1)
    px = np.take_along_axis(rx, order, axis=1)
    py = np.take_along_axis(ry, order, axis=1)
    j = np.arange(n)
    starts = np.concatenate([np.ones((f, 1), bool), gs[:, 1:] != gs[:, :-1]], axis=1)
    first = np.maximum.accumulate(np.where(starts, j, 0), axis=1)
    same_next = np.concatenate([gs[:, 1:] == gs[:, :-1], np.zeros((f, 1), bool)], axis=1)
    succ = np.where(same_next, j + 1, first)
    gap = np.hypot(np.take_along_axis(px, succ, axis=1) - px, np.take_along_axis(py, succ, axis=1) - py)
    gsize = np.take_along_axis(size, np.maximum(gs, 0), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        d_k = 2.0 * rho * np.sin(np.pi / np.maximum(gsize, 1))
    serr = np.abs(gap - d_k)
    smember = [(gs == c) for c in range(k)]
    with np.errstate(invalid="ignore", divide="ignore"):
        spc_mean = np.where(
            size > 1, np.stack([_robot_sum(serr * m) for m in smember], axis=1) / size, np.nan
        )
        spc_max = np.where(
            size > 1, np.stack([np.where(m, serr, -np.inf).max(axis=1) for m in smember], axis=1), np.nan
        )
    return rad_mean, rad_max, spc_mean, spc_max


# --- Missions and verdicts ----------------------------------------------------------------------------------


@dataclass
class MissionWindow:
    """One mission of the file: its id, when it ran [ns, recording clock] and its live verdict."""

    mission_id: str
    start_ns: int | None
    end_ns: int | None  # the live terminal transition; None when the file ends first
    criterion: str
    time_limit_s: float | None
    live: protocol.MissionState | None  # the first terminal MissionState
    states: list[protocol.MissionState]


def mission_windows(flight: Flight, setup: Setup) -> list[MissionWindow]:
    """The missions of the file from the MissionState messages (or, without them, from the signed start/stop
    commands), in order."""
    by_id: dict[str, list[protocol.MissionState]] = {}
    for _log, st in flight.mission_states:
        if st.mission_id:
            by_id.setdefault(st.mission_id, []).append(st)
    out = []
    for mid, states in by_id.items():
        start = end = None
        live = None
        for st in states:
            if start is None and st.state == "RUNNING":
                start = st.t_ns - round((st.elapsed_s or 0.0) * 1e9)
            if st.state in TERMINAL_STATES:
                live = st
                if start is not None and st.elapsed_s is not None:
                    end = start + round(st.elapsed_s * 1e9)
                else:
                    end = st.t_ns
                break
        out.append(MissionWindow(mid, start, end, states[0].criterion, states[0].time_limit_s, live, states))
    if out:
        return out
    # No mission state (e.g. `meca log record` beside a `meca mission start`): the signed commands.
    start = end = None
    mid = ""
    for _log, cmd in sorted(
        ((lg, c) for lg, c in flight.mission_commands if c is not None), key=lambda x: x[1].t_ns
    ):
        if cmd.kind == "start" and start is None:
            start, mid = cmd.t_ns, cmd.mission_id
        elif cmd.kind in ("stop", "estop") and start is not None and end is None and cmd.mission_id == mid:
            end = cmd.t_ns
    if start is not None:
        return [MissionWindow(mid, start, end, setup.criterion, setup.time_limit_s, None, [])]
    return []


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges of the True runs of a 1-D bool array."""
    if mask.size == 0:
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


@dataclass
class Verdict:
    """The review's outcome of one mission and how it compares with the live one (module docstring)."""

    mission_id: str
    criterion: str
    start_s: float | None
    end_s: float | None
    review_state: str  # SUCCEEDED, TIMED_OUT, ABORTED, INCOMPLETE (the file ends first), NOT_RUN
    outcome: bool | None  # paper success, as the live verdict defines it
    outcome_strict: bool | None
    support: str  # for the mission's criterion: sustained, transient or none
    first_success_s: float | None  # first frame meeting the mission's criterion
    success_frame: int | None  # the frame the mission succeeded on (review's choice)
    longest_success_s: float
    time_to_encircle_s: dict[str, dict[str, float | None]]
    live: dict[str, Any] | None
    agree: bool | None
    disagreements: list[str]
    notes: list[str]
    live_checks: dict[str, int]


def judge_mission(w: MissionWindow, fa: FrameAnalysis, setup: Setup, t0_ns: int) -> Verdict:
    """Recompute the mission's outcome from the frames inside its window and compare it with the live one."""
    crit = w.criterion if w.criterion in protocol.SUCCESS_CRITERIA else "paper"
    other = "strict" if crit == "paper" else "paper"
    flags = {
        "paper": fa.success_paper.all(axis=1) & fa.tracked,
        "strict": fa.success_strict.all(axis=1) & fa.tracked,
    }
    per_target = {"paper": fa.success_paper, "strict": fa.success_strict}
    t_ns = np.round(fa.t_s * 1e9).astype(np.int64) + t0_ns
    live = w.live
    notes: list[str] = []
    dis: list[str] = []

    def rel(ns: int | None) -> float | None:
        return None if ns is None else (ns - t0_ns) * 1e-9

    if w.start_ns is None:
        return Verdict(
            w.mission_id,
            crit,
            None,
            rel(w.end_ns),
            "NOT_RUN",
            False,
            False,
            "none",
            None,
            None,
            0.0,
            {},
            _live_dict(live),
            None if live is None else (live.state != "SUCCEEDED"),
            [],
            ["the mission never ran (no RUNNING state)"],
            {},
        )
    lo = int(np.searchsorted(t_ns, w.start_ns, "left"))
    end = w.end_ns if w.end_ns is not None else (int(t_ns[-1]) if t_ns.size else w.start_ns)
    hi = int(np.searchsorted(t_ns, end, "right"))
    period = setup.policy_period_s
    ok = flags[crit][lo:hi]
    runs = _runs(ok)
    stop_t = np.append(fa.t_s[lo:hi], fa.t_s[hi - 1] if hi > lo else 0.0)  # a run lasts until the next frame
    durations = [
        float(stop_t[b] - stop_t[a]) if b < hi - lo else float(stop_t[b - 1] - stop_t[a]) for a, b in runs
    ]
    longest = max(durations, default=0.0)
    # A success that outlasts the longest interval between two live checks cannot have been missed. The checks
    # run once per policy period, later when the ground station's loop is starved (a loaded machine): the
    # mission states are published from the same loop, so their spacing shows the intervals that occurred.
    running = np.array([st.t_ns for st in w.states if st.state == "RUNNING"], dtype=np.int64)
    gaps = np.diff(running) * 1e-9 if running.size > 1 else np.zeros(0)
    need = max(period, float(gaps.max()) if gaps.size else 0.0) + SAMPLING_SLACK_S
    support = "none" if not runs else ("sustained" if longest >= need else "transient")
    first = lo + runs[0][0] if runs else None
    live_success = None if live is None else live.state == "SUCCEEDED"
    if support == "sustained":
        review_ok = True
    elif support == "none":
        review_ok = False
    else:
        review_ok = live_success if live_success is not None else True
        notes.append(
            f"the {crit} criterion held only for moments shorter than the live judge's check interval (longest "
            f"{longest * 1e3:.0f} ms, checks up to {(need - SAMPLING_SLACK_S) * 1e3:.0f} ms apart): a check "
            f"may or may not see them, so the review follows the live judge here"
            + ("" if live_success is not None else " (no live verdict: counted as success)")
        )
    # The frame the mission succeeded on: the live judge's (the newest frame at its success, for which a
    # frame meeting the criterion within SAMPLING_SLACK_S before it stands in), else the first success frame.
    frame = None
    ambiguous = False
    if review_ok and runs:
        if live_success and w.end_ns is not None:
            cand = np.flatnonzero(ok & (t_ns[lo:hi] >= w.end_ns - round((SAMPLING_SLACK_S + period) * 1e9)))
            if cand.size:
                frame = lo + int(cand[-1])
                vals = set(flags[other][lo + cand].tolist())
                ambiguous = len(vals) > 1
        if frame is None:
            frame = first
    other_ok = bool(flags[other][frame]) if frame is not None else False
    if ambiguous and live is not None:
        live_other = live.success_paper if other == "paper" else live.success_strict
        notes.append(
            f"the {other} criterion changes between the frames the live judge may have used at its success: "
            f"the review follows the live flag ({live_other})"
        )
        other_ok = bool(live_other)
    outcome = {crit: bool(review_ok), other: bool(review_ok and other_ok)}
    # Review state
    if review_ok:
        state = "SUCCEEDED"
    elif live is not None and live.state in ("ABORTED", "TIMED_OUT"):
        state = live.state
    elif w.end_ns is None:
        state = "INCOMPLETE"
        notes.append("the file ends before the mission did (no terminal mission state)")
    else:
        state = "ABORTED"
    # Agreement
    agree = None
    if live is not None:
        if support == "sustained" and not live_success:
            dis.append(
                f"the {crit} criterion held for {longest:.2f} s from t={fa.t_s[first]:.2f} s in the recorded "
                f"frames, but the live verdict is {live.state} ({live.reason})"
            )
        if support == "none" and live_success:
            dis.append(
                f"live {live.state} at t={rel(w.end_ns):.2f} s, but no recorded frame of the mission meets the "
                f"{crit} criterion"
            )
        live_other = bool(live_success and (live.success_paper if other == "paper" else live.success_strict))
        if review_ok == live_success and outcome[other] != live_other:
            dis.append(
                f"on the frame the mission succeeded on, the {other} criterion is {outcome[other]} in the "
                f"review but {live_other} live"
            )
        agree = not dis
        if live_success and first is not None and w.end_ns is not None:
            lead = (w.end_ns - t_ns[first]) * 1e-9
            if lead > period + SAMPLING_SLACK_S:
                notes.append(
                    f"the recorded frames first meet the {crit} criterion {lead:.2f} s before the live judge "
                    f"saw it (it checks the newest frame once per {period:g} s)"
                )
    elif w.mission_id or w.start_ns is not None:
        notes.append("no terminal mission state in the file: there is no live verdict to compare with")
    # Time to encircle each target: the first frame of the window where its group meets each criterion.
    tte: dict[str, dict[str, float | None]] = {}
    for c in ("paper", "strict"):
        tte[c] = {}
        for kk, tid in enumerate(setup.target_ids):
            hit = np.flatnonzero(per_target[c][lo:hi, kk] & fa.tracked[lo:hi])
            tte[c][tid] = None if not hit.size else round(float(fa.t_s[lo + hit[0]] - rel(w.start_ns)), 3)
    return Verdict(
        mission_id=w.mission_id,
        criterion=crit,
        start_s=rel(w.start_ns),
        end_s=rel(w.end_ns),
        review_state=state,
        outcome=outcome["paper"],
        outcome_strict=outcome["strict"],
        support=support,
        first_success_s=None if first is None else float(fa.t_s[first]),
        success_frame=frame,
        longest_success_s=longest,
        time_to_encircle_s=tte,
        live=_live_dict(live),
        agree=agree,
        disagreements=dis,
        notes=notes,
        live_checks=_live_checks(w, fa, t_ns, period),
    )


def _live_dict(st: protocol.MissionState | None) -> dict[str, Any] | None:
    if st is None:
        return None
    ok = st.state == "SUCCEEDED"
    return {
        "state": st.state,
        "success_paper": bool(ok and st.success_paper),
        "success_strict": bool(ok and st.success_strict),
        "elapsed_s": st.elapsed_s,
        "criterion": st.criterion,
        "reason": st.reason,
    }


def _live_checks(w: MissionWindow, fa: FrameAnalysis, t_ns: np.ndarray, period: float) -> dict[str, int]:
    """Each RUNNING (or first terminal) MissionState's (paper, strict) flags against the review's flags on the
    frames the live judge may have judged for it (captured within STALE_FRAME_PERIODS policy periods before it,
    ground.mission): `reproduced` when one of them has both flags (or, with none, both false: the live judge
    then had no fresh frame)."""
    states = [st for st in w.states if st.state == "RUNNING" or st is w.live]
    if not states:
        return {"states": 0, "reproduced": 0}
    paper = fa.success_paper.all(axis=1) & fa.tracked
    strict = fa.success_strict.all(axis=1) & fa.tracked
    code = paper.astype(np.int64) * 2 + strict  # 0..3
    cum = np.zeros((4, code.size + 1), dtype=np.int64)
    for c in range(4):
        cum[c, 1:] = np.cumsum(code == c)
    st_t = np.array([st.t_ns for st in states], dtype=np.int64)
    want = np.array([int(st.success_paper) * 2 + int(st.success_strict) for st in states], dtype=np.int64)
    span = round((STALE_FRAME_PERIODS * period + SAMPLING_SLACK_S) * 1e9)
    a = np.searchsorted(t_ns, st_t - span, "left")
    b = np.searchsorted(t_ns, st_t, "right")
    hits = cum[want, b] - cum[want, a]
    ok = np.where(a == b, want == 0, hits > 0)
    return {"states": len(states), "reproduced": int(ok.sum())}


# --- The review ---------------------------------------------------------------------------------------------


@dataclass
class Review:
    """Everything `meca log review` reports (`to_json` for scripts, `format_report` for people).

    `frames` (FrameAnalysis) and `flight` stay in memory for the plots and are not part of the JSON.
    """

    file: str
    duration_s: float
    fleet: str | None
    model_sha256: str
    model_sha256_reported: list[str]
    robots: list[dict[str, Any]]
    targets: list[str]
    obstacles: list[str]
    criterion: str
    rho_m: float
    d_thred_m: float
    t0_ns: int
    mission: Verdict | None
    missions: list[Verdict]
    group_errors: dict[str, Any]
    min_separation_m: float | None
    min_separation_by_kind_m: dict[str, float | None]
    closest: dict[str, dict[str, Any] | None]
    contacts: dict[str, int]
    contact_events: list[dict[str, Any]]
    mocap: dict[str, Any]
    latency_ms_p50: float | None
    latency_ms_p99: float | None
    transport_ms_p99: float | None
    episodes: list[dict[str, Any]]
    topics: dict[str, int]
    rejected: dict[str, int]
    events: list[dict[str, Any]]
    warnings: list[str]
    recovery: dict[str, Any] | None
    complete: bool
    review_s: float = 0.0
    frames: FrameAnalysis | None = field(default=None, repr=False)
    flight: Flight | None = field(default=None, repr=False)
    setup: Setup | None = field(default=None, repr=False)

    @property
    def outcome(self) -> bool | None:
        return None if self.mission is None else self.mission.outcome

    @property
    def outcome_strict(self) -> bool | None:
        return None if self.mission is None else self.mission.outcome_strict

    def to_json(self) -> dict[str, Any]:
        """The review as plain JSON data (the `--json` output)."""
        m = self.mission
        out: dict[str, Any] = {
            "file": self.file,
            "duration_s": round(self.duration_s, 3),
            "fleet": self.fleet,
            "model_sha256": self.model_sha256,
            "model_sha256_reported": self.model_sha256_reported,
            "mission_id": None if m is None else m.mission_id,
            "criterion": self.criterion,
            "outcome": self.outcome,
            "outcome_strict": self.outcome_strict,
            "review_state": None if m is None else m.review_state,
            "live": None if m is None else m.live,
            "agree": None if m is None else m.agree,
            "disagreements": [] if m is None else m.disagreements,
            "notes": [] if m is None else m.notes,
            "mission_start_s": None if m is None else m.start_s,
            "mission_end_s": None if m is None else m.end_s,
            "first_success_s": None if m is None else m.first_success_s,
            "time_to_encircle_s": {} if m is None else m.time_to_encircle_s,
            "live_checks": {} if m is None else m.live_checks,
            "robots": self.robots,
            "targets": self.targets,
            "obstacles": self.obstacles,
            "rho_m": self.rho_m,
            "d_thred_m": self.d_thred_m,
            "group_errors": self.group_errors,
            "min_separation_m": self.min_separation_m,
            "min_separation_by_kind_m": self.min_separation_by_kind_m,
            "closest": self.closest,
            "contacts": self.contacts,
            "contact_events": self.contact_events,
            "mocap": self.mocap,
            "latency_ms_p50": self.latency_ms_p50,
            "latency_ms_p99": self.latency_ms_p99,
            "transport_ms_p99": self.transport_ms_p99,
            "episodes": self.episodes,
            "topics": self.topics,
            "rejected": self.rejected,
            "events": self.events,
            "warnings": self.warnings,
            "complete": self.complete,
            "recovery": self.recovery,
            "missions": [_verdict_json(v) for v in self.missions],
            "assignment_every_frame": None if self.frames is None else self.frames.groups_every_frame,
            "review_s": round(self.review_s, 3),
        }
        return _finite(out)


def _verdict_json(v: Verdict) -> dict[str, Any]:
    d = asdict(v)
    d.pop("success_frame")
    return d


def _finite(obj: Any) -> Any:
    """JSON-safe: numpy scalars to Python, NaN and inf to None, floats rounded to 6 digits."""
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        x = float(obj)
        return round(x, 6) if math.isfinite(x) else None
    return obj


def _pct(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


def _nanmin(x: np.ndarray) -> float | None:
    return float(np.nanmin(x)) if x.size and np.isfinite(x).any() else None


def _column_min(gap: np.ndarray) -> np.ndarray:
    """`_nanmin` of each column of an (F, ...) array (NaN where it is None): the smallest value but NaN, where
    the column has a finite one. Minima are exact in any order, so a `_nanmin` over these equals one over the
    columns' values."""
    if gap.shape[0] == 0:
        return np.full(gap.shape[1:], np.nan)
    low = np.where(np.isnan(gap), np.inf, gap).min(axis=0)
    return np.where(np.isfinite(gap).any(axis=0), low, np.nan)


def _nanmax(x: np.ndarray) -> float | None:
    return float(np.nanmax(x)) if x.size and np.isfinite(x).any() else None


def _contact_events(
    fa: FrameAnalysis, setup: Setup, window: tuple[float, float] | None
) -> list[dict[str, Any]]:
    """One event per run of frames in which a pair of bodies overlaps (gap < 0)."""
    events = []
    rid, tid, oid = setup.robot_ids, setup.target_ids, setup.obstacle_ids
    columns: list[tuple[str, str, str, np.ndarray, int]] = []
    for p, (i, j) in enumerate(fa.pairs):
        columns.append(("robot_robot", rid[i], rid[j], fa.gap_rr[:, p], i))
    for i in range(len(rid)):
        columns += [("robot_target", rid[i], tid[k], fa.gap_rt[:, i, k], i) for k in range(len(tid))]
        columns += [("robot_obstacle", rid[i], oid[k], fa.gap_ro[:, i, k], i) for k in range(len(oid))]
    for kind, a, b, gap, i in columns:
        hit = gap < 0.0
        if not hit.any():
            continue
        for s, e in _runs(hit):
            worst = s + int(np.argmin(gap[s:e]))
            t = float(fa.t_s[s])
            events.append(
                {
                    "kind": kind,
                    "a": a,
                    "b": b,
                    "t_s": t,
                    "duration_s": float(fa.t_s[e - 1] - fa.t_s[s]),
                    "frames": e - s,
                    "min_gap_m": float(gap[worst]),
                    "position_m": [float(v) for v in fa.robots[worst, i]],
                    "in_mission": bool(window is not None and window[0] <= t <= window[1]),
                }
            )
    events.sort(key=lambda ev: ev["t_s"])
    return events


def _closest(gap: np.ndarray, fa: FrameAnalysis, names: Iterable[tuple[str, str]]) -> dict[str, Any] | None:
    """Where a (F, M) gap array reaches its minimum: the two bodies, time and gap."""
    if gap.size == 0 or not np.isfinite(gap).any():
        return None
    flat = int(np.nanargmin(gap))
    f, m = divmod(flat, gap.shape[1])
    a, b = list(names)[m]
    return {"a": a, "b": b, "t_s": float(fa.t_s[f]), "gap_m": float(gap[f, m])}


def _mocap_health(mocap: MocapSeries, setup: Setup, t0_ns: int) -> dict[str, Any]:
    t = mocap.t_ns
    n = t.size
    span = (t[-1] - t[0]) * 1e-9 if n > 1 else 0.0
    dseq = np.diff(mocap.seq)
    dt = np.diff(t) * 1e-9
    nominal = float(np.median(dt)) if dt.size else None
    gaps = np.flatnonzero(dseq > 1)
    bodies = {}
    for j, b in enumerate(mocap.ids):
        present = ~np.isnan(mocap.pos[:, j, 0])
        lost = ~mocap.valid[:, j]
        runs = _runs(lost)
        longest = max(((t[min(e, n - 1)] - t[s]) * 1e-9 for s, e in runs), default=0.0)
        if lost.any():
            bodies[b] = {
                "absent_frames": int((~present).sum()),
                "invalid_frames": int((present & lost).sum()),
                "episodes": len(runs),
                "longest_s": float(longest),
                "first_s": float((t[runs[0][0]] - t0_ns) * 1e-9),
            }
    stalls = np.flatnonzero(dt > 2.5 * nominal) if nominal else np.array([], dtype=int)
    missing_bodies = [b for b in (*setup.robot_ids, *setup.target_ids) if b not in mocap.ids]
    return {
        "frames": int(n),
        "span_s": float(span),
        "rate_hz": (n - 1) / span if span > 0 else None,
        "nominal_period_ms": None if nominal is None else nominal * 1e3,
        "seq_gaps": int(gaps.size),
        "frames_missing": int((dseq[gaps] - 1).sum()) if gaps.size else 0,
        "seq_out_of_order": int((dseq <= 0).sum()),
        "longest_gap_s": float(dt.max()) if dt.size else None,
        "longest_gap_at_s": float((t[int(np.argmax(dt))] - t0_ns) * 1e-9) if dt.size else None,
        "stalls": int(stalls.size),  # intervals over 2.5 nominal periods
        "recv_delay_ms_p50": _pct((mocap.log_ns - mocap.t_ns) * 1e-6, 50),
        "recv_delay_ms_p99": _pct((mocap.log_ns - mocap.t_ns) * 1e-6, 99),
        "bodies_lost": bodies,
        "bodies_never_seen": missing_bodies,
    }


def _received(mocap: MocapSeries) -> tuple[np.ndarray, np.ndarray]:
    """Receive times of the frames [ns], sorted, and the newest capture time received by each [ns]."""
    order = np.argsort(mocap.log_ns, kind="stable")
    return mocap.log_ns[order], np.maximum.accumulate(mocap.t_ns[order])


def command_latencies(
    flight: Flight, rid: str, received: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One robot's command latencies (module docstring): (t_ns of the run commands, mocap-to-command [ms]),
    (t_ns of every command, transport [ms]). received: `_received(flight.mocap)`, when already computed."""
    cmd = flight.commands.get(rid)
    mocap = flight.mocap
    if cmd is None or mocap is None or cmd.t_ns.size == 0:
        empty = np.zeros(0)
        return empty.astype(np.int64), empty, empty.astype(np.int64), empty
    run = cmd.mode == "run"
    recv, newest = received if received is not None else _received(mocap)
    j = np.searchsorted(recv, cmd.t_ns[run], "right") - 1
    has = j >= 0
    lat = (cmd.log_ns[run][has] - newest[j[has]]) * 1e-6
    return cmd.t_ns[run][has], lat, cmd.t_ns, (cmd.log_ns - cmd.t_ns) * 1e-6


def _latencies(flight: Flight, rid: str, received: tuple[np.ndarray, np.ndarray]) -> dict[str, Any]:
    """Command latency of one robot: mocap-to-command and transport percentiles [ms]."""
    cmd = flight.commands.get(rid)
    out: dict[str, Any] = {"commands": 0 if cmd is None else int(cmd.t_ns.size)}
    _, lat, _, trans = command_latencies(flight, rid, received)
    if cmd is None or trans.size == 0:
        return out | {"latency_ms": None, "transport_ms": None}
    return out | {
        "latency_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "max": _nanmax(lat), "n": int(lat.size)},
        "transport_ms": {"p50": _pct(trans, 50), "p99": _pct(trans, 99)},
        "modes": {m: int((cmd.mode == m).sum()) for m in sorted(set(cmd.mode.tolist()))},
    }


_STATES = ("IDLE", "ARMED", "RUNNING", "HOLD", "STOPPED", "ESTOP")  # onboard.protocol.ROBOT_STATES
_CODE = {st: i for i, st in enumerate(_STATES)}
_HOLD_MODE = -1  # command mode "hold" before it is resolved


def _state_timeline(flight: Flight, rid: str) -> list[tuple[int, str]]:
    """A robot's state over time [ns]: its status reports, refined by its commands (10 Hz, and sent at once
    on a stop or e-stop, so an e-stop shows before the next status). Mode "hold" is sent in IDLE, ARMED and
    HOLD: it counts as HOLD only after a RUNNING or HOLD status. ESTOP is latched (onboard.state): nothing
    after the first ESTOP counts."""
    t_parts, code_parts, src_parts = [], [], []
    st = flight.status.get(rid)
    if st is not None and st.t_ns.size:
        t_parts.append(st.t_ns)
        code_parts.append(np.array([_CODE.get(x, -2) for x in st.state.tolist()], dtype=np.int64))
        src_parts.append(np.zeros(st.t_ns.size, dtype=np.int8))
    cmd = flight.commands.get(rid)
    if cmd is not None and cmd.t_ns.size:
        modes = {
            "run": _CODE["RUNNING"],
            "stop": _CODE["STOPPED"],
            "estop": _CODE["ESTOP"],
            "hold": _HOLD_MODE,
        }
        uniq, inv = np.unique(cmd.mode, return_inverse=True)
        t_parts.append(cmd.t_ns)
        code_parts.append(
            np.array([modes.get(m, -2) for m in uniq.tolist()], dtype=np.int64)[inv.reshape(-1)]
        )
        src_parts.append(np.ones(cmd.t_ns.size, dtype=np.int8))
    if not t_parts:
        return []
    t = np.concatenate(t_parts)
    code = np.concatenate(code_parts)
    src = np.concatenate(src_parts)
    order = np.lexsort((src, t))  # by time, a status before a command sent at the same instant
    t, code, src = t[order], code[order], src[order]
    is_status = src == 0
    last_status = np.maximum.accumulate(np.where(is_status, np.arange(t.size), -1))
    prior = np.where(last_status >= 0, code[np.maximum(last_status, 0)], -2)
    hold = code == _HOLD_MODE
    code = np.where(
        hold, np.where((prior == _CODE["RUNNING"]) | (prior == _CODE["HOLD"]), _CODE["HOLD"], -2), code
    )
    keep = code >= 0
    t, code = t[keep], code[keep]
    estop = np.flatnonzero(code == _CODE["ESTOP"])
    if estop.size:
        t, code = t[: estop[0] + 1], code[: estop[0] + 1]
    change = np.concatenate([[True], code[1:] != code[:-1]])
    return [(int(a), _STATES[c]) for a, c in zip(t[change].tolist(), code[change].tolist(), strict=True)]


def _episodes(flight: Flight, robot_ids: Iterable[str], t0_ns: int, t_end_ns: int) -> list[dict[str, Any]]:
    """HOLD and ESTOP episodes of every robot from its state timeline."""
    out = []
    for rid in robot_ids:
        timeline = _state_timeline(flight, rid)
        for j, (a, s) in enumerate(timeline):
            if s not in STOPPED_STATES:
                continue
            b = timeline[j + 1][0] if j + 1 < len(timeline) else None
            stop = b if b is not None else t_end_ns
            out.append(
                {
                    "robot": rid,
                    "state": s,
                    "start_s": (a - t0_ns) * 1e-9,
                    "end_s": None if b is None else (b - t0_ns) * 1e-9,
                    "duration_s": max(0.0, (stop - a) * 1e-9),
                    "open": b is None,  # still in that state when the file ends
                }
            )
    out.sort(key=lambda e: (e["start_s"], e["robot"]))
    return out


def review(source: str | os.PathLike[str] | Flight) -> Review:
    """Review one flight log (path or a Flight from `read_flight`); see the module docstring."""
    t_start = time.perf_counter()
    flight = source if isinstance(source, Flight) else read_flight(source)
    warnings = list(flight.warnings)
    if flight.mocap is None or flight.mocap.t_ns.size == 0:
        raise ReviewError(
            f"{flight.path}: no mocap frames in the file (topics: {', '.join(sorted(flight.counts)) or 'none'})"
        )
    setup = flight_setup(flight, warnings)
    windows = mission_windows(flight, setup)
    mocap = flight.mocap
    t0_ns = next((w.start_ns for w in windows if w.start_ns is not None), int(mocap.t_ns[0]))
    if not windows:
        warnings.append(
            "no mission state or start command in the file: outcome judged over the whole recording"
        )
        windows = [MissionWindow("", int(mocap.t_ns[0]), None, setup.criterion, setup.time_limit_s, None, [])]
    fa = analyse_frames(mocap, setup, t0_ns)
    verdicts = [judge_mission(w, fa, setup, t0_ns) for w in windows]
    main = next((v for v in reversed(verdicts) if v.start_s is not None), verdicts[-1])
    window = (
        None if main.start_s is None else (main.start_s, main.end_s if main.end_s is not None else math.inf)
    )

    events = _contact_events(fa, setup, window)
    contacts = {
        k: sum(e["kind"] == k for e in events) for k in ("robot_robot", "robot_obstacle", "robot_target")
    }
    by_kind = {
        "robot_robot": _nanmin(fa.gap_rr),
        "robot_obstacle": _nanmin(fa.gap_ro),
        "robot_target": _nanmin(fa.gap_rt),
    }
    rid, tid, oid = setup.robot_ids, setup.target_ids, setup.obstacle_ids
    closest = {
        "robot_robot": _closest(fa.gap_rr, fa, [(rid[i], rid[j]) for i, j in fa.pairs]),
        "robot_target": _closest(
            fa.gap_rt.reshape(fa.gap_rt.shape[0], -1), fa, [(r, t) for r in rid for t in tid]
        ),
        "robot_obstacle": _closest(
            fa.gap_ro.reshape(fa.gap_ro.shape[0], -1), fa, [(r, o) for r in rid for o in oid]
        ),
    }
    sep = [v for v in (by_kind["robot_robot"], by_kind["robot_obstacle"]) if v is not None]

    t_end_ns = flight.last_log_ns if flight.last_log_ns is not None else int(mocap.t_ns[-1])
    episodes = _episodes(flight, setup.robot_ids, t0_ns, t_end_ns)
    robots = []
    reported: set[str] = set()
    final_groups = fa.groups[main.success_frame] if main.success_frame is not None else None
    if final_groups is None:
        tracked = np.flatnonzero(fa.tracked)
        final_groups = fa.groups[tracked[-1]] if tracked.size else None
    received = _received(mocap)
    # Per robot, for all robots at once: path length (each robot's steps in a row, summed as one array) and the
    # smallest gap of each kind (minima over frames, then over the robot's pairs).
    xs, ys = (np.ascontiguousarray(fa.robots[..., c].T) for c in (0, 1))  # (N, F)
    path = np.nansum(np.hypot(np.diff(xs, axis=1), np.diff(ys, axis=1)), axis=1)
    gap_min = {name: _column_min(g) for name, g in (("rr", fa.gap_rr), ("rt", fa.gap_rt), ("ro", fa.gap_ro))}
    for i, r in enumerate(rid):
        lat = _latencies(flight, r, received)
        st = flight.status.get(r)
        if st is not None:
            reported |= st.model_sha256
        pair_cols = [p_ for p_, (a, b) in enumerate(fa.pairs) if i in (a, b)]
        robots.append(
            {
                "id": r,
                "radius_m": setup.radii_m.get(r),
                "group": None if final_groups is None or final_groups[i] < 0 else tid[int(final_groups[i])],
                "path_length_m": float(path[i]),
                "min_gap_m": {
                    "robot": _nanmin(gap_min["rr"][pair_cols]) if pair_cols else None,
                    "target": _nanmin(gap_min["rt"][i]),
                    "obstacle": _nanmin(gap_min["ro"][i]),
                },
                **lat,
                "statuses": 0 if st is None else int(st.t_ns.size),
                # the states it reported, in the state machine's order (IDLE, ARMED, RUNNING, ...)
                "states": []
                if st is None
                else [s for s in protocol.ROBOT_STATES if s in set(st.state.tolist())],
                "hold_s": sum(e["duration_s"] for e in episodes if e["robot"] == r and e["state"] == "HOLD"),
                "estop_s": sum(
                    e["duration_s"] for e in episodes if e["robot"] == r and e["state"] == "ESTOP"
                ),
                "inference_us_p99_max": None if st is None else _nanmax(st.latency_p99_us),
                "mocap_age_ms_max": None if st is None else _nanmax(st.mocap_age_ms),
                "dropped": None if st is None else st.dropped,
                "malformed": None if st is None else st.malformed,
                "auth_rejected": None if st is None else st.auth_rejected,
            }
        )
        if st is None:
            warnings.append(f"no status messages from {r} (its agent did not run, or they were not recorded)")
        if lat["commands"] == 0:
            warnings.append(f"no commands from {r}")
    if setup.model_sha256 and reported and reported != {setup.model_sha256}:
        warnings.append(
            f"the robots report model sha256 {', '.join(sorted(reported))}, the flight's metadata says "
            f"{setup.model_sha256}"
        )
    lats = [r["latency_ms"] for r in robots if r.get("latency_ms")]
    trans = [r["transport_ms"] for r in robots if r.get("transport_ms")]
    group_errors = _group_error_summary(fa, setup, main)
    first_log = flight.first_log_ns if flight.first_log_ns is not None else int(mocap.t_ns[0])
    out = Review(
        file=str(flight.path),
        duration_s=(t_end_ns - first_log) * 1e-9,
        fleet=flight.fleet,
        model_sha256=setup.model_sha256,
        model_sha256_reported=sorted(reported),
        robots=robots,
        targets=list(tid),
        obstacles=list(oid),
        criterion=main.criterion,
        rho_m=setup.rho_m,
        d_thred_m=setup.d_thred_m,
        t0_ns=t0_ns,
        mission=main,
        missions=verdicts,
        group_errors=group_errors,
        min_separation_m=min(sep) if sep else None,
        min_separation_by_kind_m=by_kind,
        closest=closest,
        contacts=contacts,
        contact_events=events,
        mocap=_mocap_health(mocap, setup, t0_ns),
        latency_ms_p50=max((x["p50"] for x in lats if x["p50"] is not None), default=None),
        latency_ms_p99=max((x["p99"] for x in lats if x["p99"] is not None), default=None),
        transport_ms_p99=max((x["p99"] for x in trans if x["p99"] is not None), default=None),
        episodes=episodes,
        topics=dict(sorted(flight.counts.items())),
        rejected=dict(sorted(flight.rejected.items())),
        events=[
            {"t_s": (lg - t0_ns) * 1e-9, "level": lv, "message": msg}
            for lg, lv, msg in flight.events
            if lv in ("warning", "error", "fatal")
        ],
        warnings=warnings,
        recovery=flight.recovery,
        complete=flight.complete,
        frames=fa,
        flight=flight,
        setup=setup,
    )
    out.review_s = time.perf_counter() - t_start
    return out


def _group_error_summary(fa: FrameAnalysis, setup: Setup, v: Verdict) -> dict[str, Any]:
    """Per target: radius and spacing error [m], mean over the mission window and at its end."""
    lo = 0 if v.start_s is None else int(np.searchsorted(fa.t_s, v.start_s, "left"))
    hi = fa.t_s.size if v.end_s is None else int(np.searchsorted(fa.t_s, v.end_s, "right"))
    last = v.success_frame if v.success_frame is not None else (hi - 1 if hi > lo else None)
    out = {}
    for k, tid in enumerate(setup.target_ids):
        r = fa.radius_err_m[lo:hi, k]
        s = fa.spacing_err_m[lo:hi, k]
        out[tid] = {
            "radius_err_m_mean": float(np.nanmean(r)) if np.isfinite(r).any() else None,
            "radius_err_m_end": None if last is None else float(fa.radius_err_m[last, k]),
            "spacing_err_m_mean": float(np.nanmean(s)) if np.isfinite(s).any() else None,
            "spacing_err_m_end": None if last is None else float(fa.spacing_err_m[last, k]),
        }
    return out


# --- The terminal report ------------------------------------------------------------------------------------


def _yn(x: bool | None) -> str:
    return "?" if x is None else ("yes" if x else "no")


def _f(x: float | None, fmt: str = ".3f", none: str = "-") -> str:
    return none if x is None else format(x, fmt)


def _s(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f} s"


def format_report(r: Review) -> str:
    """The readable report `meca log review` prints (plain text, fits 110 columns)."""
    lines: list[str] = []
    add = lines.append
    state = "complete" if r.complete else ("recovered" if r.recovery else "INCOMPLETE (truncated)")
    add(f"flight    {r.file}  ({state})")
    add(
        f"          {r.duration_s:.2f} s recorded, fleet {r.fleet or '?'}, {len(r.robots)} robots, "
        f"targets {' '.join(r.targets) or '-'}, obstacles {' '.join(r.obstacles) or '-'}"
    )
    sha = r.model_sha256 or "(not recorded)"
    if r.model_sha256_reported and r.model_sha256_reported != [r.model_sha256]:
        rep = f"robots report {', '.join(s[:12] for s in r.model_sha256_reported)}"
    elif r.model_sha256_reported:
        rep = "the robots report the same"
    else:
        rep = "no robot reported one"
    add(f"model     sha256 {sha} ({rep})")
    add("          times below: seconds since the mission started (negative: before)")
    for v in r.missions:
        add("")
        add(
            f"mission   {v.mission_id or '(unnamed)'}  criterion {v.criterion}, rho {r.rho_m:g} m, "
            f"D_thred {r.d_thred_m:g} m"
        )
        if v.live is not None:
            lv = v.live
            add(
                f"  live    {lv['state']} after {_f(lv['elapsed_s'], '.2f', '?')} s "
                f"(paper {_yn(lv['success_paper'])}, strict {_yn(lv['success_strict'])}): {lv['reason']}"
            )
        else:
            add("  live    no verdict in the file")
        agree = {True: "agrees with the live verdict", False: "DISAGREES with the live verdict", None: ""}[
            v.agree
        ]
        add(f"  review  {v.review_state} (paper {_yn(v.outcome)}, strict {_yn(v.outcome_strict)})  {agree}")
        if v.first_success_s is not None and v.start_s is not None:
            add(
                f"          {v.criterion} first held at {v.first_success_s - v.start_s:.2f} s into the mission "
                f"(longest {v.longest_success_s:.2f} s, {v.support})"
            )
        if v.live_checks:
            add(
                f"          live flags reproduced on {v.live_checks['reproduced']}/{v.live_checks['states']} "
                "mission states"
            )
        if v.time_to_encircle_s:
            parts = [
                f"{t}: paper {_s(v.time_to_encircle_s['paper'].get(t))}, "
                f"strict {_s(v.time_to_encircle_s['strict'].get(t))}"
                for t in r.targets
            ]
            add(f"  encircle {'   '.join(parts)}")
        for d in v.disagreements:
            add(f"  DISAGREE {d}")
        for n in v.notes:
            add(f"  note    {n}")
    if r.group_errors:
        add("")
        add("groups    target  robots            radius err mean/end [m]   spacing err mean/end [m]")
        if r.frames is not None and not r.frames.groups_every_frame:
            add(
                "          (assignment on the frames success is possible on and once per policy period, held between)"
            )
        members: dict[str, list[str]] = {}
        for rb in r.robots:
            if rb["group"]:
                members.setdefault(rb["group"], []).append(rb["id"])
        for t, e in r.group_errors.items():
            add(
                f"          {t:<7} {' '.join(members.get(t, [])):<17} "
                f"{_f(e['radius_err_m_mean'])} / {_f(e['radius_err_m_end']):<15} "
                f"{_f(e['spacing_err_m_mean'])} / {_f(e['spacing_err_m_end'])}"
            )
    add("")
    kinds = ("robot_robot", "robot_obstacle", "robot_target")
    parts = []
    for k in kinds:
        c = r.closest.get(k)
        where = "" if c is None else f" ({c['a']}-{c['b']} at {c['t_s']:.2f} s)"
        parts.append(f"{k.replace('_', '-')} {_f(r.min_separation_by_kind_m.get(k), '.4f')} m{where}")
    add(f"min gap   {parts[0]}")
    for p in parts[1:]:
        add(f"          {p}")
    n_contacts = len(r.contact_events)
    add(f"contacts  {n_contacts}" + ("" if n_contacts else " (no surface gap below 0 in any frame)"))
    for e in r.contact_events[:12]:
        add(
            f"          {e['kind']:<14} {e['a']}-{e['b']} at {e['t_s']:.2f} s for {e['duration_s']:.2f} s, "
            f"min gap {e['min_gap_m'] * 1e3:.1f} mm" + ("" if e["in_mission"] else " (outside the mission)")
        )
    if n_contacts > 12:
        add(f"          ... {n_contacts - 12} more (--json lists them all)")
    m = r.mocap
    add(
        f"mocap     {m['frames']} frames, {_f(m['rate_hz'], '.1f')} Hz, {m['frames_missing']} missing in "
        f"{m['seq_gaps']} seq gaps, longest interval {_f(m['longest_gap_s'] and m['longest_gap_s'] * 1e3, '.0f')} ms, "
        f"bridge->recorder p99 {_f(m['recv_delay_ms_p99'], '.1f')} ms"
    )
    for b, info in m["bodies_lost"].items():
        add(
            f"          {b}: {info['absent_frames'] + info['invalid_frames']} frames lost in {info['episodes']} "
            f"episodes (longest {info['longest_s']:.2f} s, first at {info['first_s']:.2f} s)"
        )
    if m["bodies_never_seen"]:
        add(f"          never seen: {', '.join(m['bodies_never_seen'])}")
    add("")
    add(
        "robots    id    group  path [m]  min gap robot/target/obstacle [m]  latency p50/p99 [ms]  "
        "transport p99  states"
    )
    for rb in r.robots:
        g = rb["min_gap_m"]
        lat = rb.get("latency_ms") or {}
        tr = rb.get("transport_ms") or {}
        gaps = f"{_f(g['robot'])}/{_f(g['target'])}/{_f(g['obstacle'])}"
        lats = f"{_f(lat.get('p50'), '.1f')}/{_f(lat.get('p99'), '.1f')}"
        add(
            f"          {rb['id']:<5} {rb['group'] or '-':<6} {rb['path_length_m']:>8.2f}  {gaps:<34} "
            f"{lats:<21} {_f(tr.get('p99'), '.1f'):<14} {' '.join(rb['states'])}"
        )
    add(
        "          latency: capture of the newest frame -> command received; transport: command sent -> received"
    )
    if r.episodes:
        add("episodes  " + (f"{len(r.episodes)} HOLD/ESTOP episodes"))
        for e in r.episodes[:12]:
            until = "the end of the file" if e["open"] else f"{e['end_s']:.2f} s"
            add(
                f"          {e['robot']:<5} {e['state']:<5} from {e['start_s']:.2f} s until {until} "
                f"({e['duration_s']:.2f} s)"
            )
        if len(r.episodes) > 12:
            add(f"          ... {len(r.episodes) - 12} more")
    else:
        add("episodes  no HOLD or ESTOP")
    for ev in r.events[:8]:
        add(f"event     {ev['t_s']:.2f} s {ev['level']}: {ev['message']}")
    if r.rejected:
        add(
            "rejected  "
            + ", ".join(f"{t}: {n}" for t, n in r.rejected.items())
            + " (kept raw: failed strict decoding)"
        )
    for w in r.warnings:
        add(f"WARNING   {w}")
    return "\n".join(lines)


# --- Benchmark: a synthesized long flight -------------------------------------------------------------------


@dataclass(frozen=True)
class _BenchMission:
    """The three fields of a MissionConfig that ground.mission.SuccessJudge reads."""

    target_ids: tuple[str, ...]
    rho_m: float
    d_thred_m: float


def synthesize_flight(
    path: str | os.PathLike[str],
    minutes: float = 10.0,
    robots: int = 10,
    targets: int = 2,
    rate_hz: float = 100.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Write a flight log with the recorder's channel layout and metadata (`ground.recorder`): mocap frames at
    rate_hz (robots, targets, 2 obstacles), a status per robot at 5 Hz, commands at 10 Hz, signed mission
    start and heartbeats, MissionState at 10 Hz whose flags come from the live judge (`SuccessJudge` on the
    newest frame once per policy period), /scene at 10 Hz and /log events. The robots circle their targets,
    moving in from 1 m, with one robot of the first group kept outside rho + D_thred until the last tenth of
    the flight; it also holds one contact, one HOLD episode of one robot, dropped frames and a lost body.
    Returns {"messages", "frames", "live_state", ...}."""
    from mcap.writer import CompressionType, Writer

    from ground import foxglove
    from ground.mission import SuccessJudge
    from ground.recorder import SCENE_TOPIC, software_metadata

    rng = np.random.default_rng(seed)
    fleet = "bench"
    rho, d_thred = spec.RHO_M, spec.D_THRED_M
    n, k = int(robots), int(targets)
    rid = [f"r{i + 1}" for i in range(n)]
    tid = [f"t{j + 1}" for j in range(k)]
    oid, o_pos = ["o1", "o2"], np.array([[0.0, 1.1], [0.0, -1.1]])
    duration = minutes * 60.0
    f = int(duration * rate_hz)
    t = np.arange(f) / rate_hz  # [s]
    t0 = 1_700_000_000_000_000_000
    t_ns = t0 + np.round(t * 1e9).astype(np.int64)
    ang0 = 2.0 * np.pi * np.arange(k) / k
    centre = 0.8 * np.stack([np.cos(ang0), np.sin(ang0)], axis=1)
    phase = rng.uniform(0, 2 * np.pi, (k, 2))
    tp = centre[None] + 0.15 * np.stack(
        [np.sin(0.05 * t[:, None] + phase[:, 0]), np.sin(0.037 * t[:, None] + phase[:, 1])], axis=2
    )  # (F, K, 2)
    grp = np.arange(n) % k
    slot = np.arange(n) // k
    size = np.bincount(grp, minlength=k)
    wobble = 0.03 * (1 + np.sin(2 * np.pi * t[:, None] / 37.0 + np.arange(n)))
    radius = rho + 0.3 * np.exp(-t[:, None] / 8.0) + wobble
    radius[: int(0.9 * f), 0] = rho + d_thred + 0.07  # robot r1 stays out: no success until the end
    theta = 2 * np.pi * slot / size[grp] + 0.25 * t[:, None] + 0.05 * np.sin(0.3 * t[:, None] + np.arange(n))
    rp = tp[:, grp] + radius[..., None] * np.stack([np.cos(theta), np.sin(theta)], axis=2)
    rp += rng.normal(0.0, 0.001, rp.shape)
    if n >= 2:  # a contact: r2 touches r1 for 0.3 s at 40% of the flight
        a = int(0.4 * f)
        rp[a : a + int(0.3 * rate_hz), 1] = rp[a : a + int(0.3 * rate_hz), 0] + [0.095, 0.0]
    valid = np.ones((f, n), dtype=bool)
    lost = min(3, n - 1)
    for start in np.arange(min(30.0, duration / 3), duration, 60.0):  # a robot lost for 0.3 s every minute
        s = int(start * rate_hz)
        valid[s : s + int(0.3 * rate_hz), lost] = False
        rp[s : s + int(0.3 * rate_hz), lost] = rp[s - 1, lost]
    keep = rng.random(f) > 0.002  # 0.2% of the frames lost on the way
    vel = np.gradient(rp, 1.0 / rate_hz, axis=0)
    tvel = np.gradient(tp, 1.0 / rate_hz, axis=0)

    def body(i: str, kind: str, p: np.ndarray, v: np.ndarray | None, ok: bool = True) -> dict[str, Any]:
        return {
            "id": i,
            "kind": kind,
            "position_m": [float(p[0]), float(p[1])],
            "valid": ok,
            "velocity_mps": None if v is None else [float(v[0]), float(v[1])],
        }

    def dumps(obj: Any) -> bytes:
        return json.dumps(obj, separators=(",", ":"), sort_keys=True).encode()

    out: list[tuple[int, str, bytes, int]] = []  # (log_ns, topic, payload, publish_ns)
    frames: dict[int, protocol.MocapFrame] = {}
    mocap_key = keys.mocap(fleet)
    for i in np.flatnonzero(keep):
        bodies = [body(rid[j], "robot", rp[i, j], vel[i, j], bool(valid[i, j])) for j in range(n)]
        bodies += [body(tid[j], "target", tp[i, j], tvel[i, j]) for j in range(k)]
        bodies += [body(oid[j], "obstacle", o_pos[j], (0.0, 0.0)) for j in range(2)]
        obj = {"bodies": bodies, "seq": int(i), "t_ns": int(t_ns[i]), "v": protocol.PROTOCOL_VERSION}
        out.append((int(t_ns[i]) + 1_500_000, mocap_key, dumps(obj), int(t_ns[i])))
    radii = {**dict.fromkeys(rid, spec.ROBOT_RADIUS_M), **dict.fromkeys(tid, spec.TARGET_RADIUS_M)}
    radii.update(dict.fromkeys(oid, spec.OBSTACLE_RADIUS_M))

    def frame_at(i: int) -> protocol.MocapFrame:
        if i not in frames:
            bodies = [
                protocol.MocapBody(rid[j], "robot", rp[i, j], vel[i, j], bool(valid[i, j])) for j in range(n)
            ]
            bodies += [protocol.MocapBody(tid[j], "target", tp[i, j], tvel[i, j]) for j in range(k)]
            bodies += [protocol.MocapBody(oid[j], "obstacle", o_pos[j], (0.0, 0.0)) for j in range(2)]
            frames[i] = protocol.MocapFrame(i, int(t_ns[i]), tuple(bodies))
        return frames[i]

    # Mission control as the ground runs it: ARMED for 1 s, then RUNNING, judged once per policy period on the
    # newest frame with the live judge, until success or the time limit.
    period = spec.DT_S
    judge = SuccessJudge(_BenchMission(tuple(tid), rho, d_thred), rid)  # type: ignore[arg-type]
    signer = protocol.MissionSigner(b"b" * 32, fleet, "ground", clock=lambda: t0)
    mission_id = "bench-mission"
    start_ns = t0 + 1_000_000_000
    limit_s = round(duration - 2.0, 1)
    state, elapsed, end_ns, reason = "ARMED", None, None, "armed"
    ok_paper = ok_strict = False
    groups: dict[str, str] = {}
    state_key, mission_key = keys.mission_state(fleet), keys.mission(fleet)
    hold_robot = rid[min(4, n - 1)]
    hold = (t0 + int(0.3 * duration * 1e9), t0 + int((0.3 * duration + 2.0) * 1e9))
    keep_idx = np.flatnonzero(keep)
    for tick in range(int(duration / period)):
        now = t0 + round(tick * period * 1e9) + 3_000_000
        j = int(np.searchsorted(t_ns[keep_idx], now, "right")) - 1
        newest = int(keep_idx[j]) if j >= 0 else None
        if state == "ARMED" and now >= start_ns:
            state, reason = "RUNNING", f"mission {mission_id} started"
            start_ns = now
            out.append(
                (now + 200_000, mission_key, signer.sign("start", mission_id, {"time_limit_s": limit_s}), now)
            )
        if state == "RUNNING" and newest is not None:
            judged = judge(frame_at(newest))
            ok_paper, ok_strict, groups = judged.success_paper, judged.success_strict, dict(judged.groups)
            elapsed = (now - start_ns) * 1e-9
            if ok_paper:
                state, end_ns, reason = "SUCCEEDED", now, f"paper success after {elapsed:.2f} s"
            elif elapsed >= limit_s:
                state, end_ns, reason = "TIMED_OUT", now, f"time limit {limit_s:g} s"
        if state in ("ARMED", "RUNNING") and tick % 2 == 0:
            out.append((now + 200_000, mission_key, signer.sign("heartbeat", mission_id), now))
        ms = protocol.MissionState(
            tick + 1,
            now,
            mission_id,
            state,
            "paper",
            limit_s,
            None if end_ns is None and state == "ARMED" else (end_ns or now) * 1e-9 - start_ns * 1e-9,
            ok_paper if state != "ARMED" else False,
            ok_strict if state != "ARMED" else False,
            groups,
            dict.fromkeys(rid, "alive"),
            rate_hz,
            reason,
        )
        out.append((now + 300_000, state_key, protocol.encode(ms), now))
        if newest is not None:
            fr = frame_at(newest)
            scene = foxglove.scene_update(fr, groups or None, rho, fr.t_ns, radii)
            out.append((now + 400_000, SCENE_TOPIC, dumps(scene), fr.t_ns))
        for ri, r in enumerate(rid):
            sent = now + 1_000_000 + 97_000 * ri  # agents tick with their own phase
            held = r == hold_robot and hold[0] <= sent < hold[1]
            running = start_ns <= sent and end_ns is None
            mode = ("hold" if held else "run") if running else ("hold" if end_ns is None else "stop")
            fi = newest if newest is not None else 0
            v = [float(x) for x in np.clip(vel[fi, ri], -1, 1)] if mode == "run" else [0.0, 0.0]
            cmd = {
                "action": 0,
                "mode": mode,
                "robot_id": r,
                "seq": tick,
                "t_ns": sent,
                "v": 1,
                "velocity_mps": v,
            }
            out.append((sent + 900_000, keys.robot_cmd(fleet, r), dumps(cmd), sent))
            if tick % 2 == 0:
                st = (
                    "HOLD" if held else ("RUNNING" if running else ("ARMED" if end_ns is None else "STOPPED"))
                )
                status = protocol.RobotStatus(tick // 2, sent, r, st, 6.0, 900.0, 2100.0, 0, 0, 0, "0" * 64)
                out.append((sent + 800_000, keys.robot_status(fleet, r), protocol.encode(status), sent))
    out.sort(key=lambda m: m[0])

    fleet_md = {
        "source": "synthesized",
        "fleet": fleet,
        "backend": "sim",
        "robots": json.dumps(
            [
                {"id": r, "body": r, "type": "omni_base", "radius_m": spec.ROBOT_RADIUS_M, "enabled": True}
                for r in rid
            ]
        ),
    }
    mission_md = {
        "source": "synthesized",
        "targets": json.dumps([{"id": x, "body": x, "radius_m": spec.TARGET_RADIUS_M} for x in tid]),
        "obstacles": json.dumps(
            [
                {"id": o, "position_m": p.tolist(), "radius_m": spec.OBSTACLE_RADIUS_M}
                for o, p in zip(oid, o_pos, strict=True)
            ]
        ),
        "arena": json.dumps({"x_m": [-1.5, 1.5], "y_m": [-1.5, 1.5]}),
        "rho_m": str(rho),
        "d_thred_m": str(d_thred),
        "time_limit_s": str(limit_s),
        "success": "paper",
        "mocap_rate_hz": str(rate_hz),
        "policy_rate_hz": str(1.0 / period),
    }
    schema_of = {
        keys.MOCAP: protocol.MocapFrame.SCHEMA_NAME,
        keys.CMD: protocol.RobotCommand.SCHEMA_NAME,
        keys.STATUS: protocol.RobotStatus.SCHEMA_NAME,
        keys.MISSION: protocol.SignedMission.SCHEMA_NAME,
        keys.MISSION_STATE: protocol.MissionState.SCHEMA_NAME,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD)
        writer.start(profile="", library="meca-hil bench")
        for name, data in (
            ("fleet", fleet_md),
            ("mission", mission_md),
            ("model", {"path": "-", "sha256": "0" * 64}),
            ("software", software_metadata()),
            ("recorder", {"start_time_ns": str(t0), "fleet": fleet, "clock_scale": "1"}),
        ):
            writer.add_metadata(name, data)
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        seqs: dict[str, int] = {}
        for log_ns, topic, payload, pub in out:
            ch = channels.get(topic)
            if ch is None:
                if topic == SCENE_TOPIC:
                    name, text = foxglove.SCENE_UPDATE, foxglove.schema_text(foxglove.SCENE_UPDATE)
                else:
                    name = schema_of[keys.parse(topic).topic]
                    text = json.dumps(protocol.SCHEMAS[name], indent=1).encode()
                if name not in schemas:
                    schemas[name] = writer.register_schema(name, "jsonschema", text)
                ch = channels[topic] = writer.register_channel(topic, "json", schemas[name])
            seqs[topic] = seqs.get(topic, 0) + 1
            writer.add_message(ch, log_ns, payload, pub, seqs[topic])
        last = out[-1][0]
        writer.add_metadata(
            "recorder_end",
            {
                "stop_time_ns": str(last),
                "duration_s": f"{(last - t0) / 1e9:.3f}",
                "messages": str(len(out)),
                "dropped": "0",
                "rejected": "0",
            },
        )
        writer.finish()
    return {
        "messages": len(out),
        "frames": int(keep.sum()),
        "live_state": state,
        "file_bytes": path.stat().st_size,
    }


def _children_cpu_s() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def bench(
    minutes: float = 10.0,
    robots: int = 10,
    targets: int = 2,
    rate_hz: float = 100.0,
    plot: bool = False,
    keep: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Time the review of a synthesized flight (`synthesize_flight`): read, analysis and report in this process,
    and `meca log review FILE` (and with --plot) as a fresh process, which is what a user waits for."""
    import subprocess
    import sys

    result: dict[str, Any] = {"minutes": minutes, "robots": robots, "targets": targets, "rate_hz": rate_hz}
    with tempfile.TemporaryDirectory(prefix="meca-bench-review-") as tmp:
        path = Path(keep) if keep else Path(tmp) / "bench.mcap"
        t = time.perf_counter()
        info = synthesize_flight(path, minutes, robots, targets, rate_hz)
        result["synthesize_s"] = time.perf_counter() - t
        result["messages"] = info["messages"]
        result["frames"] = info["frames"]
        result["file_mb"] = info["file_bytes"] / 1e6
        t, c = time.perf_counter(), time.process_time()
        flight = read_flight(path)
        result["read_s"], result["read_cpu_s"] = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        r = review(flight)
        result["analyse_s"], result["analyse_cpu_s"] = time.perf_counter() - t, time.process_time() - c
        t = time.perf_counter()
        format_report(r)
        json.dumps(r.to_json())
        result["report_s"] = time.perf_counter() - t
        result["in_process_s"] = result["read_s"] + result["analyse_s"] + result["report_s"]
        result["live_state"] = info["live_state"]
        result["review_state"] = r.mission.review_state if r.mission else None
        result["agree"] = r.mission.agree if r.mission else None
        result["contacts"] = len(r.contact_events)
        cmd = [sys.executable, "-m", "onboard", "log", "review", str(path)]
        cpu0 = _children_cpu_s()
        t = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True)
        result["cli_s"] = time.perf_counter() - t
        result["cli_cpu_s"] = _children_cpu_s() - cpu0  # user + system CPU of that process: less load-bound
        result["cli_rc"] = done.returncode
        if plot:
            t = time.perf_counter()
            done = subprocess.run(
                [*cmd, "--plot", str(Path(tmp) / "bench.png")], capture_output=True, text=True
            )
            result["cli_plot_s"] = time.perf_counter() - t
    result["loadavg"] = list(os.getloadavg())
    result["cpus"] = os.cpu_count()
    return result
