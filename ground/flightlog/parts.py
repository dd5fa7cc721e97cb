"""A flight log read as two consecutive parts at once: this process reads the first half of its records and a
forked child the second, each decoding its messages into columns; the two are then joined into what one walk
over the whole file gives (`ground.flightlog.columns.join_*`).

The child needs the file's channels to decode what it reads, and a recorder defines most of them early, in the
first half: they come from the summary section of a finished file (`reader.summary_channels`). A file without
one (a killed recorder's, or a cut one) is read in one walk. A message whose channel a part cannot name is
handed back raw and decoded once both parts' channels are known. Any failure of the child (it died, it sent
nothing usable) makes the parent read the second half itself.

The fork happens before either part is read, from a process with little on its heap, so it costs a few
milliseconds; the child's result (numpy columns and short lists) comes back pickled through a pipe. Measured
on the 10-minute benchmark flight (`meca bench review`) on a 2-core VM: docs/results.md.
"""

from __future__ import annotations

import contextlib
import functools
import operator
import os
import pickle
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Metadata

from ground.flightlog import columns
from ground.flightlog.columns import CommandSeries, MocapSeries, StatusSeries
from ground.flightlog.reader import Message, ReadState, read_records, record_starts, summary_channels
from onboard import keys, protocol

JSON_ENCODING = "json"

# A file of at least this many bytes is read in two parts (10 robots at 100 Hz write about 4 MB a minute);
# below it one walk is as fast.
PARALLEL_MIN_BYTES = 4_000_000


@functools.lru_cache(maxsize=4096)
def topic_kind(topic: str) -> str | None:
    """What a channel carries: "log", a keys topic (keys.MOCAP, ...) or None."""
    if topic == "/log":
        return "log"
    try:
        return keys.parse(topic).topic
    except keys.KeyExprError:
        return None


_LOG_TIME = operator.itemgetter(2)  # of a Message
_DECODED = (keys.MOCAP, keys.CMD, keys.STATUS, keys.MISSION_STATE, keys.MISSION, "log")  # the topics read


@dataclass
class Decoded:
    """The messages of some channels, decoded: counts per topic of the json channels, payloads kept raw per
    topic (failed strict decoding when recorded), messages that do not decode per channel id, the first and
    last receive times, and the columns and lists the flight is made of."""

    counts: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    refused: dict[int, int] = field(default_factory=dict)
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    mocap: MocapSeries | None = None
    commands: dict[str, CommandSeries] = field(default_factory=dict)
    status: dict[str, StatusSeries] = field(default_factory=dict)
    states: list[tuple[int, protocol.MissionState]] = field(default_factory=list)
    events: list[tuple[int, str, str]] = field(default_factory=list)
    mission_json: list[tuple[int, protocol.MissionCommand | None]] = field(default_factory=list)
    mission_raw: list[tuple[int, None]] = field(default_factory=list)  # mission commands on a raw channel


def _add(into: dict, key: Any, n: int) -> None:
    into[key] = into.get(key, 0) + n


def decode(buckets: dict[int, list[Message]], channels: dict[int, Channel]) -> Decoded:
    """The messages of `buckets` (channel id -> its messages, in file order), whose channels are all in
    `channels`, decoded by the protocol's strict decoders (`ground.flightlog.columns`)."""
    out = Decoded()
    by_kind: dict[str, list[Message]] = {}
    for channel_id, messages in buckets.items():
        ch = channels[channel_id]
        lo, hi = min(map(_LOG_TIME, messages)), max(map(_LOG_TIME, messages))
        out.first_log_ns = lo if out.first_log_ns is None else min(out.first_log_ns, lo)
        out.last_log_ns = hi if out.last_log_ns is None else max(out.last_log_ns, hi)
        kind = topic_kind(ch.topic)
        if ch.message_encoding != JSON_ENCODING:
            _add(out.rejected, ch.topic, len(messages))
            if kind == keys.MISSION:
                out.mission_raw += [(m.log_time, None) for m in messages]
            continue
        _add(out.counts, ch.topic, len(messages))
        if kind in _DECODED:
            by_kind.setdefault(kind, []).extend(messages)
    out.mocap = columns.mocap_series(by_kind.pop(keys.MOCAP, []), out.refused)
    out.commands = columns.command_series(by_kind.pop(keys.CMD, []), out.refused)
    out.status = columns.status_series(by_kind.pop(keys.STATUS, []), out.refused)
    out.states = columns.mission_states(by_kind.pop(keys.MISSION_STATE, []), out.refused)
    out.events = columns.log_events(by_kind.pop("log", []), out.refused)
    out.mission_json = columns.mission_commands(by_kind.pop(keys.MISSION, []))
    return out


def join(parts: list[Decoded]) -> Decoded:
    """Decoded parts of one file, in file order, joined as if decoded together."""
    if len(parts) == 1:
        return parts[0]
    out = Decoded()
    for p in parts:
        for topic, n in p.counts.items():
            _add(out.counts, topic, n)
        for topic, n in p.rejected.items():
            _add(out.rejected, topic, n)
        for channel_id, n in p.refused.items():
            _add(out.refused, channel_id, n)
        if p.first_log_ns is not None:
            out.first_log_ns = min(p.first_log_ns, out.first_log_ns or p.first_log_ns)
            out.last_log_ns = max(p.last_log_ns, out.last_log_ns or p.last_log_ns)
        out.states += p.states
        out.events += p.events
        out.mission_json += p.mission_json
        out.mission_raw += p.mission_raw
    out.mocap = columns.join_mocap([p.mocap for p in parts])
    out.commands = columns.join_commands([p.commands for p in parts])
    out.status = columns.join_status([p.status for p in parts])
    return out


@dataclass
class Part:
    """What one walk over a part of a file found: its read state, the channels and metadata records it met
    (metadata in file order), its messages decoded, and those of channels it could not name, raw."""

    state: ReadState
    channels: dict[int, Channel]
    metadata: list[tuple[str, dict[str, str]]]
    decoded: Decoded
    unknown: dict[int, list[Message]]


def read_part(path: Path, start: int | None, stop: int | None, known: dict[int, Channel]) -> Part:
    """Walk the file's records from `start` to `stop` (reader.read_records) and decode their messages, naming
    channels by `known` and by the channel records of the part itself. Raises reader.FlightLogError when the
    file is missing or is not MCAP."""
    st = ReadState(size=0)
    found: dict[int, Channel] = {}
    metadata: list[tuple[str, dict[str, str]]] = []
    buckets: dict[int, list[Message]] = {}
    for record in read_records(path, st, buckets, start, stop):
        if isinstance(record, Channel):
            found.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            metadata.append((record.name, dict(record.metadata)))
    channels = {**known, **found}
    unknown = {c: m for c, m in buckets.items() if c not in channels}
    for c in unknown:
        del buckets[c]
    return Part(st, found, metadata, decode(buckets, channels), unknown)


@dataclass(frozen=True)
class Plan:
    """Where to split a file (a top-level record's first byte) and the channels of its summary."""

    split: int
    channels: dict[int, Channel]


def plan(path: Path) -> Plan | None:
    """How to read the file in two parts, None when one walk is the way: a file under PARALLEL_MIN_BYTES, a
    platform without fork (or a process where forking is unsafe, `_fork_ok`), a file without a summary, or
    one with fewer than two chunks. The split is the first record at or after the middle of the file's
    records."""
    try:
        size = path.stat().st_size
    except OSError:
        return None
    if size < PARALLEL_MIN_BYTES or not _fork_ok():
        return None
    channels = summary_channels(path)
    if not channels:
        return None
    starts = record_starts(path)
    if not starts:
        return None
    end = starts[-1][0]  # the footer's offset (or the last record's)
    middle = (starts[0][0] + end) // 2
    split = next((off for off, _op in starts if off >= middle), None)
    if split is None or split == starts[0][0] or split >= end:
        return None
    return Plan(split, channels)


def _fork_ok() -> bool:
    """Whether a forked child may read the other part: Linux (fork, and /proc to list threads), a second CPU
    for this process, and no thread in it that could hold a lock the child would then wait on forever: no
    Python thread but this one, and no native thread of a runtime that names its threads (zenoh's: app-0,
    net-0, ...). The threads left are OpenBLAS's pool, which numpy starts at import and which stops itself
    around a fork (pthread_atfork); they carry the process's own name."""
    if not sys.platform.startswith("linux") or threading.active_count() != 1:
        return False
    try:
        if len(os.sched_getaffinity(0)) < 2:
            return False
        task = Path("/proc/self/task")
        names = [(task / tid / "comm").read_text() for tid in os.listdir(task)]
        return all(name == names[0] for name in names)
    except OSError:
        return False


class Forked:
    """A call run in a forked child, its result sent back pickled through a pipe.

    The child exits with os._exit (no atexit handlers, no flush of the parent's buffers) whatever the call
    does. `result` is None when the child failed in any way, and the parent then does the work itself."""

    def __init__(self, pid: int, fd: int) -> None:
        self._pid, self._fd = pid, fd

    @classmethod
    def start(cls, call: Callable[[], Any]) -> Forked | None:
        try:
            r, w = os.pipe()
        except OSError:
            return None
        try:
            pid = os.fork()
        except OSError:
            os.close(r)
            os.close(w)
            return None
        if pid == 0:  # the child: run, send, exit; never return into the caller's code
            status = 1
            try:
                os.close(r)
                result = call()
                with os.fdopen(w, "wb") as out:
                    pickle.dump(result, out, protocol=pickle.HIGHEST_PROTOCOL)
                status = 0
            finally:
                os._exit(status)
        os.close(w)
        return cls(pid, r)

    def result(self) -> Any | None:
        """What the child's call returned, None when it failed. Reaps the child."""
        with os.fdopen(self._fd, "rb") as inp:
            data = inp.read()  # until the child closes its end: it sent everything, or it died
        try:
            exited_ok = os.waitpid(self._pid, 0)[1] == 0
        except ChildProcessError:  # reaped elsewhere (SIGCHLD ignored): the pickle's end says if it finished
            exited_ok = True
        if not exited_ok or not data:
            return None
        try:
            return pickle.loads(data)
        except (pickle.UnpicklingError, EOFError, AttributeError, ValueError):
            return None

    def kill(self) -> None:
        """Stop and reap the child (the parent is leaving early)."""
        with contextlib.suppress(OSError):
            os.kill(self._pid, signal.SIGKILL)
        with contextlib.suppress(OSError):
            os.close(self._fd)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(self._pid, 0)


def read_parts(path: Path) -> tuple[list[Part], dict[int, Channel]]:
    """The file read as one part or two (`plan`), and every channel it defines (summary and records)."""
    how = plan(path)
    if how is None:
        part = read_part(path, None, None, {})
        return [part], dict(part.channels)
    child = Forked.start(functools.partial(read_part, path, how.split, None, how.channels))
    try:
        first = read_part(path, None, how.split, how.channels)
    except BaseException:
        if child is not None:
            child.kill()
        raise
    second = child.result() if child is not None else None
    if not isinstance(second, Part):  # no child, or it failed: read the second part here
        second = read_part(path, how.split, None, how.channels)
    channels = {**how.channels}
    for p in (first, second):
        for cid, ch in p.channels.items():
            channels.setdefault(cid, ch)
    return [first, second], channels


def joined_state(parts: list[Part]) -> ReadState:
    """The read state of a walk over the whole file, from its parts' (the last part saw the file's end)."""
    st = parts[-1].state
    for p in parts[:-1]:
        st.bad_chunks += p.state.bad_chunks
        st.bad_records += p.state.bad_records
        st.error = st.error or p.state.error
    return st
