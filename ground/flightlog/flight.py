"""`read_flight`: a flight log (complete, recovered or truncated) read into a `Flight`.

The file is walked by `ground.flightlog.reader` (no summary needed) in one go, or in two parts at once when it
is long and finished (`ground.flightlog.parts`); the messages of each channel are gathered and then decoded
into columns topic by topic (`ground.flightlog.columns`). Messages on the json
channels passed strict decoding when they were recorded (the recorder keeps rejected payloads on separate
octet-stream channels, counted here as `rejected`); one that does not decode here is counted as undecodable
and reported. A file whose recorder was killed (no footer, a partial last record) is read up to its last
complete record, with a warning saying what is missing; a corrupt chunk is skipped with a warning.
"""

from __future__ import annotations

import contextlib
import gc
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ground.flightlog import parts
from ground.flightlog.columns import CommandSeries, MocapSeries, StatusSeries
from ground.flightlog.reader import FlightLogError, Message, ReadState
from onboard import protocol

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


@contextlib.contextmanager
def _gc_paused():
    """Python's cyclic garbage collector off for the block, back on after it if it was on.

    Reading a 10-minute flight allocates about a million containers (message tuples, decoded frames, their
    bodies' tuples, the column lists), none of them in a reference cycle: refcounting frees all of them and
    the collector finds nothing, but it runs a pass every 700 allocations and, as the heap grows, full passes
    over everything allocated so far: a sixth of the read's time, timed on the 10-minute benchmark flight."""
    was_on = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_on:
            gc.enable()


def read_flight(path: str | os.PathLike[str]) -> Flight:
    """Decode a flight log (complete, recovered or truncated) into a Flight; never raises for a truncated file.

    Raises ReviewError when the file is missing, is not MCAP, or holds no message at all.
    """
    path = Path(path)
    if not path.is_file():
        raise ReviewError(f"{path}: no such file")
    with _gc_paused():
        try:
            pieces, channels = parts.read_parts(path)
        except FlightLogError as exc:
            raise ReviewError(str(exc)) from None
        decoded = [p.decoded for p in pieces]
        late: dict[int, list[Message]] = {}  # messages of channels their part could not name
        orphans = 0
        for p in pieces:
            for channel_id, messages in p.unknown.items():
                if channel_id in channels:
                    late.setdefault(channel_id, []).extend(messages)
                else:
                    orphans += len(messages)
        if late:
            decoded.append(parts.decode(late, channels))
        d = parts.join(decoded)
    st = parts.joined_state(pieces)
    metadata: dict[str, dict[str, str]] = {}
    for p in pieces:
        metadata.update(p.metadata)
    if not d.counts and not d.rejected:
        raise ReviewError(f"{path}: no messages in the file ({st.size} bytes)")
    undecodable: dict[str, int] = {}
    for channel_id, n in d.refused.items():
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
        counts=d.counts,
        rejected=d.rejected,
        undecodable=undecodable,
        first_log_ns=d.first_log_ns,
        last_log_ns=d.last_log_ns,
        complete=st.complete,
        recovery=recovery,
        mocap=d.mocap,
        commands=d.commands,
        status=d.status,
        mission_states=sorted(d.states, key=lambda s: s[1].t_ns),
        mission_commands=d.mission_json + d.mission_raw,
        events=d.events,
    )
