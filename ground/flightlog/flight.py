"""`read_flight`: a flight log (complete, recovered or truncated) read into a `Flight`.

The file is walked once by `ground.flightlog.reader` (no summary needed); the messages of each channel are
gathered and then decoded into columns topic by topic (`ground.flightlog.columns`). Messages on the json
channels passed strict decoding when they were recorded (the recorder keeps rejected payloads on separate
octet-stream channels, counted here as `rejected`); one that does not decode here is counted as undecodable
and reported. A file whose recorder was killed (no footer, a partial last record) is read up to its last
complete record, with a warning saying what is missing; a corrupt chunk is skipped with a warning.
"""

from __future__ import annotations

import contextlib
import functools
import operator
import os
import pickle
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Channel, Metadata

from ground.flightlog import columns
from ground.flightlog.columns import CommandSeries, MocapSeries, StatusSeries
from ground.flightlog.reader import FlightLogError, Message, ReadState, read_records
from onboard import keys, protocol

JSON_ENCODING = "json"


class ReviewError(FlightLogError):
    """The file is not a flight log that can be reviewed (not MCAP, unreadable, or no mocap frames)."""


@dataclass
class Flight:
    """What `read_flight` decoded from one file (see the module docstring)."""

    path: Path
    metadata: dict[str, dict[str, str]]
    warnings: list[str]
    counts: dict[str, int]  # messages per topic (json channels)
    rejected: dict[str, int]  # payloads kept raw per topic (failed strict decoding when recorded)
    undecodable: dict[str, int]  # json messages that do not decode, per topic
    first_log_ns: int | None
    last_log_ns: int | None
    complete: bool  # the file has its footer and closing magic (the recorder finished it), all of it read
    recovery: dict[str, Any] | None  # what `recover` wrote into the file, when it is a salvaged copy
    mocap: MocapSeries | None
    commands: dict[str, CommandSeries]
    status: dict[str, StatusSeries]
    mission_states: list[tuple[int, protocol.MissionState]]  # (log_ns, state), by t_ns
    mission_commands: list[tuple[int, protocol.MissionCommand | None]]  # None: not a signed envelope
    events: list[tuple[int, str, str]]  # /log: (log_ns, level name, message)

    @property
    def fleet(self) -> str | None:
        return self.metadata.get("recorder", {}).get("fleet") or self.metadata.get("fleet", {}).get("fleet")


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


def _damage_warnings(st: ReadState, orphans: int) -> list[str]:
    out = []
    if st.partial is not None:
        out.append(
            f"the file ends inside a {st.partial} record (byte {st.good_end} of {st.size}): its recorder was "
            "killed or the file was cut; reviewed everything before it (up to the recorder's flush interval "
            "of data at the end is missing; `meca log recover` writes a complete copy)"
        )
    elif not st.footer:
        out.append("the file has no footer (its recorder did not finish it): reviewed what is there")
    elif not st.closed or st.dropped_bytes:
        out.append("the file's end after its footer is not the closing magic (cut or appended to)")
    if st.bad_chunks or st.bad_records:
        out.append(
            f"skipped {st.bad_chunks} corrupt chunks and {st.bad_records} unreadable records"
            + (f" (last: {st.error})" if st.error else "")
        )
    if orphans:
        out.append(f"skipped {orphans} messages of channels the file never defines")
    return out


# A flight of at least this many mocap frames has them decoded by a forked worker process while this one
# decodes the other topics (`_MocapWorker`); below it the fork costs more than it saves.
PARALLEL_MIN_FRAMES = 10_000


def _parallel_ok(n_frames: int) -> bool:
    """Whether a forked worker may decode the mocap frames: Linux (fork, and /proc to count threads), a
    second CPU for this process, and no thread in it but this one, Python's or native (zenoh's runtime):
    a child forked from a threaded process can deadlock on a lock another thread held."""
    if n_frames < PARALLEL_MIN_FRAMES or not sys.platform.startswith("linux"):
        return False
    try:
        return len(os.sched_getaffinity(0)) >= 2 and len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False


class _MocapWorker:
    """`columns.mocap_series` of a flight's frames in a forked child, while the parent decodes the rest.

    The child inherits the frames (copy-on-write), decodes them with the same decoder, sends the MocapSeries
    and its refused counts back pickled through a pipe and exits with os._exit (no atexit handlers, no
    flush of the parent's buffers). Measured on the 10-minute benchmark flight (`meca bench review`, 60 000
    frames) on a 2-core VM: docs/results.md. Any failure of the child makes `result` None, and the parent
    decodes the frames itself."""

    def __init__(self, pid: int, fd: int) -> None:
        self._pid, self._fd = pid, fd

    @classmethod
    def start(cls, frames: list[Message]) -> _MocapWorker | None:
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
        if pid == 0:  # the child: decode, send, exit; never return into the caller's code
            status = 1
            try:
                os.close(r)
                refused: dict[int, int] = {}
                series = columns.mocap_series(frames, refused)
                with os.fdopen(w, "wb") as out:
                    pickle.dump((series, refused), out, protocol=pickle.HIGHEST_PROTOCOL)
                status = 0
            finally:
                os._exit(status)
        os.close(w)
        return cls(pid, r)

    def result(self) -> tuple[MocapSeries | None, dict[int, int]] | None:
        """What the child decoded, None when it failed. Reaps the child."""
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


def read_flight(path: str | os.PathLike[str]) -> Flight:
    """Decode a flight log (complete, recovered or truncated) into a Flight; never raises for a truncated file.

    Raises ReviewError when the file is missing, is not MCAP, or holds no message at all.
    """
    path = Path(path)
    if not path.is_file():
        raise ReviewError(f"{path}: no such file")
    st = ReadState(size=0)
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    buckets: dict[int, list[Message]] = {}
    try:
        for record in read_records(path, st, buckets):
            if isinstance(record, Channel):
                channels.setdefault(record.id, record)
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
    except FlightLogError as exc:
        raise ReviewError(str(exc)) from None

    counts: dict[str, int] = {}
    rejected: dict[str, int] = {}
    by_kind: dict[str, list[Message]] = {}
    mission_raw: list[Message] = []  # mission commands on a raw channel: failed decoding when recorded
    first = last = None
    orphans = 0
    for channel_id, messages in buckets.items():
        ch = channels.get(channel_id)
        if ch is None:
            orphans += len(messages)
            continue
        lo = min(map(_LOG_TIME, messages))
        hi = max(map(_LOG_TIME, messages))
        first = lo if first is None else min(first, lo)
        last = hi if last is None else max(last, hi)
        kind = topic_kind(ch.topic)
        if ch.message_encoding != JSON_ENCODING:
            rejected[ch.topic] = rejected.get(ch.topic, 0) + len(messages)
            if kind == keys.MISSION:
                mission_raw += messages
            continue
        counts[ch.topic] = counts.get(ch.topic, 0) + len(messages)
        if kind in _DECODED:
            by_kind.setdefault(kind, []).extend(messages)
    buckets.clear()
    if not counts and not rejected:
        raise ReviewError(f"{path}: no messages in the file ({st.size} bytes)")

    refused: dict[int, int] = {}  # channel id -> messages that did not decode
    frames = by_kind.pop(keys.MOCAP, [])
    worker = _MocapWorker.start(frames) if _parallel_ok(len(frames)) else None
    try:
        commands = columns.command_series(by_kind.pop(keys.CMD, []), refused)
        status = columns.status_series(by_kind.pop(keys.STATUS, []), refused)
        states = columns.mission_states(by_kind.pop(keys.MISSION_STATE, []), refused)
        events = columns.log_events(by_kind.pop("log", []), refused)
        mission_cmds = columns.mission_commands(by_kind.pop(keys.MISSION, []))
        mission_cmds += [(m.log_time, None) for m in mission_raw]
    except BaseException:
        if worker is not None:
            worker.kill()
        raise
    decoded = worker.result() if worker is not None else None
    if decoded is None:  # no worker, or it failed: decode here
        mocap = columns.mocap_series(frames, refused)
    else:
        mocap, worker_refused = decoded
        for channel_id, n in worker_refused.items():
            refused[channel_id] = refused.get(channel_id, 0) + n
    del frames
    undecodable: dict[str, int] = {}
    for channel_id, n in refused.items():
        topic = channels[channel_id].topic
        undecodable[topic] = undecodable.get(topic, 0) + n

    warnings = _damage_warnings(st, orphans)
    recovery = None
    if "recovery" in metadata:
        rec = metadata["recovery"]
        recovery = dict(rec)
        if rec.get("had_footer") == "false":
            warnings.append(
                f"this file was recovered from {rec.get('source')}: {rec.get('dropped_bytes', '?')} bytes "
                f"at the end of the original were lost ({rec.get('partial_record') or 'no partial record'})"
            )
    if "recorder_end" not in metadata:
        warnings.append(
            "no recorder_end metadata: the recorder did not stop cleanly (the end may be missing)"
        )
    for topic, n in sorted(undecodable.items()):
        warnings.append(f"{n} messages on {topic} could not be decoded and were skipped")
    return Flight(
        path=path,
        metadata=metadata,
        warnings=warnings,
        counts=counts,
        rejected=rejected,
        undecodable=undecodable,
        first_log_ns=first,
        last_log_ns=last,
        complete=st.complete,
        recovery=recovery,
        mocap=mocap,
        commands=commands,
        status=status,
        mission_states=sorted(states, key=lambda s: s[1].t_ns),
        mission_commands=mission_cmds,
        events=events,
    )
