"""A flight log's messages as columns: numpy arrays over time per topic (mocap frames, robot commands and
statuses), and the mission states, mission commands and log events as lists.

Every wire message is decoded by the protocol's strict decoder (`onboard.protocol.decode`), the one every
process of the stack reads with, so the review reads a payload exactly as the agents and the ground station
did; one it refuses is counted as undecodable. The decoders take a topic's `Message` records
(`ground.flightlog.reader`), return the columns and add the messages they refused, per channel id, to a
`refused` count.

Mocap frames: one decode per frame; the bodies' ids, positions and valid flags are gathered by C-level maps
(`operator.attrgetter`) into lists that become arrays once, at the end. A frame's ids are compared with those
of the frame before it, and a new list of ids finds its columns through a cache keyed by the id tuple, so
nothing is looked up per body. This loop executes about a quarter of the instructions the decoder does
(10-minute, 10-robot flight: 60 000 frames of 14 bodies).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from operator import attrgetter
from typing import Any

import numpy as np

from ground.flightlog.reader import Message
from onboard import protocol

_LOG_LEVELS = {0: "unknown", 1: "debug", 2: "info", 3: "warning", 4: "error", 5: "fatal"}  # foxglove.Log


@dataclass
class MocapSeries:
    """Every mocap frame of the flight, sorted by capture time. E bodies, F frames.

    ids, kinds (E,) in first-seen order; t_ns (F,) capture time [ns]; log_ns (F,) recorder receive time [ns];
    seq (F,); pos (F, E, 2) [m, world frame], NaN where the frame lacks the body; valid (F, E) the body was in
    the frame and tracked (a body the tracker lost repeats its last pose with valid false).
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
    latency_p99_us (NaN where unknown), the model digests it reported and its largest counters."""

    t_ns: np.ndarray
    log_ns: np.ndarray
    state: np.ndarray
    mocap_age_ms: np.ndarray
    latency_p99_us: np.ndarray
    model_sha256: set[str]
    dropped: int
    malformed: int
    auth_rejected: int


_ID, _KIND, _POS, _VALID = attrgetter("id"), attrgetter("kind"), attrgetter("position_m"), attrgetter("valid")
_ROBOT_ID, _T_NS = attrgetter("robot_id"), attrgetter("t_ns")


def _refuse(refused: dict[int, int], channel_id: int) -> None:
    refused[channel_id] = refused.get(channel_id, 0) + 1


def mocap_series(messages: Sequence[Message], refused: dict[int, int]) -> MocapSeries | None:
    """The frames of these messages as a MocapSeries (None without any)."""
    decode, error = protocol.decode_mocap_frame, protocol.WireError
    column: dict[str, int] = {}  # body id -> column, first seen first
    kinds: list[str] = []
    layouts: dict[tuple[str, ...], int] = {}  # the body ids of a frame, in its order -> layout number
    layout_cols: list[np.ndarray] = []  # layout number -> the columns of its bodies
    changes: list[tuple[int, int]] = []  # (frame, layout) where the layout differs from the frame before's
    t_ns, log_ns, seq, xy, valid = [], [], [], [], []
    add_t, add_log, add_seq, add_xy, add_valid = (
        t_ns.append,
        log_ns.append,
        seq.append,
        xy.extend,
        valid.extend,
    )
    last_ids: tuple[str, ...] | None = None
    for channel_id, _seq, log, _pub, data in messages:
        try:
            frame = decode(data)
        except error:
            _refuse(refused, channel_id)
            continue
        bodies = frame.bodies
        ids = tuple(map(_ID, bodies))
        if ids != last_ids:  # (nearly every frame has the bodies of the frame before it)
            last_ids = ids
            k = layouts.get(ids)
            if k is None:
                for b, kind in zip(ids, map(_KIND, bodies), strict=True):
                    if b not in column:
                        column[b] = len(column)
                        kinds.append(kind)
                k = layouts[ids] = len(layout_cols)
                layout_cols.append(np.array([column[b] for b in ids], dtype=np.intp))
            changes.append((len(t_ns), k))
        add_t(frame.t_ns)
        add_log(log)
        add_seq(frame.seq)
        add_xy(map(_POS, bodies))  # the (x, y) tuples, flattened once at the end: cheaper than per frame
        add_valid(map(_VALID, bodies))
    if not t_ns:
        return None
    f, e, n = len(t_ns), len(column), len(valid)
    flat_xy = np.fromiter(chain.from_iterable(xy), np.float64, 2 * n).reshape(n, 2)
    flat_valid = np.array(valid, dtype=bool)
    pos = np.full((f, e, 2), np.nan)
    ok = np.zeros((f, e), dtype=bool)
    if len(changes) == 1:  # every frame with the same bodies in the same order
        cols = layout_cols[changes[0][1]]
        pos[:, cols] = flat_xy.reshape(f, cols.size, 2)
        ok[:, cols] = flat_valid.reshape(f, cols.size)
    else:
        at, which = np.array(changes, dtype=np.intp).T
        lay = np.repeat(which, np.diff(np.append(at, f)))  # each frame's layout
        sizes = np.array([c.size for c in layout_cols], dtype=np.intp)
        counts = sizes[lay]
        first_body = np.cumsum(counts) - counts  # each frame's first body in the flat arrays
        layout_start = np.cumsum(sizes) - sizes  # each layout's first column in all_cols
        all_cols = np.concatenate(layout_cols)
        frame_of = np.repeat(np.arange(f), counts)
        cols = all_cols[np.repeat(layout_start[lay] - first_body, counts) + np.arange(n)]
        pos[frame_of, cols] = flat_xy
        ok[frame_of, cols] = flat_valid
    t = np.array(t_ns, dtype=np.int64)
    logs = np.array(log_ns, dtype=np.int64)
    seqs = np.array(seq, dtype=np.int64)
    if (np.diff(t) < 0).any():
        order = np.argsort(t, kind="stable")
        t, logs, seqs, pos, ok = t[order], logs[order], seqs[order], pos[order], ok[order]
    return MocapSeries(ids=list(column), kinds=kinds, t_ns=t, log_ns=logs, seq=seqs, pos=pos, valid=ok)


def _decode_all(
    messages: Sequence[Message], cls: type, refused: dict[int, int]
) -> tuple[list[protocol.Message], np.ndarray]:
    """The messages that decode as cls, and their receive times [ns]."""
    decode, error = protocol.decode, protocol.WireError
    out, logs = [], []
    add, add_log = out.append, logs.append
    for channel_id, _seq, log, _pub, data in messages:
        try:
            add(decode(cls, data))
        except error:
            _refuse(refused, channel_id)
            continue
        add_log(log)
    return out, np.array(logs, dtype=np.int64)


def _by_robot(msgs: list[protocol.Message]) -> dict[str, np.ndarray]:
    """robot_id -> the indices of its messages, sorted by send time (t_ns, stable), robots in first-seen
    order."""
    index: dict[str, int] = {}
    number = index.setdefault
    code = np.fromiter((number(r, len(index)) for r in map(_ROBOT_ID, msgs)), np.intp, len(msgs))
    t = np.fromiter(map(_T_NS, msgs), np.int64, len(msgs))
    order = np.lexsort((t, code))  # by robot, then by time; stable
    parts = np.split(order, np.cumsum(np.bincount(code, minlength=len(index)))[:-1])
    return dict(zip(index, parts, strict=True))


def command_series(messages: Sequence[Message], refused: dict[int, int]) -> dict[str, CommandSeries]:
    """The commands of these messages per robot (by their robot_id)."""
    cmds, logs = _decode_all(messages, protocol.RobotCommand, refused)
    if not cmds:
        return {}
    n = len(cmds)
    t_ns = np.fromiter(map(_T_NS, cmds), np.int64, n)
    mode = np.array(list(map(attrgetter("mode"), cmds)), dtype=str)
    velocity = np.fromiter(chain.from_iterable(map(attrgetter("velocity_mps"), cmds)), np.float64, 2 * n)
    velocity = velocity.reshape(n, 2)
    return {
        rid: CommandSeries(t_ns=t_ns[i], log_ns=logs[i], mode=mode[i], velocity=velocity[i])
        for rid, i in _by_robot(cmds).items()
    }


def status_series(messages: Sequence[Message], refused: dict[int, int]) -> dict[str, StatusSeries]:
    """The status heartbeats of these messages per robot (by their robot_id)."""
    sts, logs = _decode_all(messages, protocol.RobotStatus, refused)
    if not sts:
        return {}
    n = len(sts)
    t_ns = np.fromiter(map(_T_NS, sts), np.int64, n)
    state = np.array(list(map(attrgetter("state"), sts)), dtype=str)
    # null (None) becomes NaN in a float array
    age = np.array(list(map(attrgetter("mocap_age_ms"), sts)), dtype=np.float64)
    p99 = np.array(list(map(attrgetter("latency_p99_us"), sts)), dtype=np.float64)
    counters = np.array(
        list(map(attrgetter("dropped", "malformed", "auth_rejected"), sts)), dtype=np.int64
    ).reshape(n, 3)
    out = {}
    for rid, i in _by_robot(sts).items():
        top = counters[i].max(axis=0)
        out[rid] = StatusSeries(
            t_ns=t_ns[i],
            log_ns=logs[i],
            state=state[i],
            mocap_age_ms=age[i],
            latency_p99_us=p99[i],
            model_sha256={sts[j].model_sha256 for j in i.tolist()} - {""},
            dropped=int(top[0]),
            malformed=int(top[1]),
            auth_rejected=int(top[2]),
        )
    return out


def mission_states(
    messages: Sequence[Message], refused: dict[int, int]
) -> list[tuple[int, protocol.MissionState]]:
    """(receive time [ns], MissionState) of these messages, in their order."""
    decode, error = protocol.decode_mission_state, protocol.WireError
    out = []
    for channel_id, _seq, log, _pub, data in messages:
        try:
            out.append((log, decode(data)))
        except error:
            _refuse(refused, channel_id)
    return out


def mission_commands(messages: Sequence[Message]) -> list[tuple[int, protocol.MissionCommand | None]]:
    """(receive time [ns], the command) of signed mission envelopes, None for a payload that is none (e.g. an
    unsigned command from a stray process). The MAC is not checked: the review reads what was sent."""
    out: list[tuple[int, protocol.MissionCommand | None]] = []
    for m in messages:
        try:
            out.append((m.log_time, protocol.decode_signed_mission(m.data).command))
        except protocol.WireError:
            out.append((m.log_time, None))
    return out


def log_events(messages: Sequence[Message], refused: dict[int, int]) -> list[tuple[int, str, str]]:
    """(receive time [ns], level name, text) of the recorder's /log channel (foxglove.Log JSON, no wire
    message; one that is no such object is refused)."""
    out = []
    for m in messages:
        try:
            o = json.loads(m.data)
            out.append((m.log_time, _LOG_LEVELS.get(o.get("level"), "unknown"), str(o.get("message"))))
        except (ValueError, AttributeError, TypeError):
            _refuse(refused, m.channel_id)
    return out


# --- Columns of consecutive parts of one file, joined as if read in one go --------------------------------


def _stable_by(t: np.ndarray) -> np.ndarray | None:
    """The order that sorts t stably, None when it is sorted already."""
    return np.argsort(t, kind="stable") if (np.diff(t) < 0).any() else None


def join_mocap(parts: Sequence[MocapSeries | None]) -> MocapSeries | None:
    """The frames of consecutive parts of a file as one MocapSeries: the one `mocap_series` makes of all their
    messages (columns in first-seen order, frames stably sorted by capture time)."""
    present = [p for p in parts if p is not None]
    if len(present) <= 1:
        return present[0] if present else None
    ids, kinds = list(present[0].ids), list(present[0].kinds)
    column = {b: i for i, b in enumerate(ids)}
    for p in present[1:]:
        for b, kind in zip(p.ids, p.kinds, strict=True):
            if b not in column:
                column[b] = len(ids)
                ids.append(b)
                kinds.append(kind)
    f = sum(p.t_ns.size for p in present)
    pos = np.full((f, len(ids), 2), np.nan)
    ok = np.zeros((f, len(ids)), dtype=bool)
    at = 0
    for p in present:
        cols = np.array([column[b] for b in p.ids], dtype=np.intp)
        pos[at : at + p.t_ns.size, cols] = p.pos
        ok[at : at + p.t_ns.size, cols] = p.valid
        at += p.t_ns.size
    t = np.concatenate([p.t_ns for p in present])
    logs = np.concatenate([p.log_ns for p in present])
    seqs = np.concatenate([p.seq for p in present])
    order = _stable_by(t)
    if order is not None:
        t, logs, seqs, pos, ok = t[order], logs[order], seqs[order], pos[order], ok[order]
    return MocapSeries(ids=ids, kinds=kinds, t_ns=t, log_ns=logs, seq=seqs, pos=pos, valid=ok)


def _by_robot_parts(parts: Sequence[dict[str, Any]]) -> dict[str, list[Any]]:
    """robot id -> its series in each part that has it, robots in first-seen order."""
    out: dict[str, list[Any]] = {}
    for part in parts:
        for rid, series in part.items():
            out.setdefault(rid, []).append(series)
    return out


def join_commands(parts: Sequence[dict[str, CommandSeries]]) -> dict[str, CommandSeries]:
    """Each robot's commands of consecutive parts of a file, as `command_series` makes them of all of them."""
    out = {}
    for rid, pieces in _by_robot_parts(parts).items():
        if len(pieces) == 1:
            out[rid] = pieces[0]
            continue
        cols = [
            np.concatenate([getattr(p, n) for p in pieces]) for n in ("t_ns", "log_ns", "mode", "velocity")
        ]
        order = _stable_by(cols[0])
        if order is not None:
            cols = [c[order] for c in cols]
        out[rid] = CommandSeries(*cols)
    return out


def join_status(parts: Sequence[dict[str, StatusSeries]]) -> dict[str, StatusSeries]:
    """Each robot's statuses of consecutive parts of a file, as `status_series` makes them of all of them."""
    names = ("t_ns", "log_ns", "state", "mocap_age_ms", "latency_p99_us")
    out = {}
    for rid, pieces in _by_robot_parts(parts).items():
        if len(pieces) == 1:
            out[rid] = pieces[0]
            continue
        cols = [np.concatenate([getattr(p, n) for p in pieces]) for n in names]
        order = _stable_by(cols[0])
        if order is not None:
            cols = [c[order] for c in cols]
        out[rid] = StatusSeries(
            *cols,
            model_sha256=set().union(*(p.model_sha256 for p in pieces)),
            dropped=max(p.dropped for p in pieces),
            malformed=max(p.malformed for p in pieces),
            auth_rejected=max(p.auth_rejected for p in pieces),
        )
    return out
