"""`meca log recover`: salvage an MCAP file whose writer was killed (no summary, no footer, maybe a partial last
record) into a complete one, with what `ground.flightlog.reader` can read of it."""

from __future__ import annotations

import itertools
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from ground.flightlog.reader import FlightLogError, Message, ReadState, read_records


class RecoverError(FlightLogError):
    """A file given to `recover` is not an MCAP file, or cannot be read or written."""


@dataclass(frozen=True)
class RecoveryReport:
    """What `recover` found in a file and wrote to its copy."""

    source: Path
    output: Path
    source_bytes: int
    messages: int
    channels: int  # channels that have at least one recovered message
    schemas: int
    metadata: int
    attachments: int
    had_footer: bool  # the file was complete (its recorder finished it)
    dropped_bytes: int  # bytes at the end that were not a complete record (or after the footer's magic)
    partial_record: str | None  # opcode name of that partial record ("record header" when cut in the header)
    bad_chunks: int  # complete chunks that failed their CRC or did not decompress (skipped)
    bad_records: int  # complete records that did not parse (skipped)
    orphan_messages: int  # messages whose channel was never defined (skipped)
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    per_topic: Mapping[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        """A few lines for the operator: what was recovered and what was lost."""
        span = ""
        if self.first_log_time_ns is not None and self.last_log_time_ns is not None:
            span = f", {(self.last_log_time_ns - self.first_log_time_ns) / 1e9:.3f} s of log time"
        lines = [
            f"recovered {self.messages} messages on {self.channels} channels ({self.schemas} schemas, "
            f"{self.metadata} metadata records, {self.attachments} attachments{span}) into {self.output}"
        ]
        if self.had_footer:
            lines.append(f"{self.source} was complete (it has its footer): nothing was lost")
        elif self.partial_record is not None:
            lines.append(
                f"{self.source} has no footer (its recorder was stopped abruptly); the last "
                f"{self.dropped_bytes} bytes were a partial {self.partial_record} record and are lost"
            )
        else:
            lines.append(f"{self.source} has no footer but ends at a record boundary: no partial record")
        if self.bad_chunks or self.bad_records or self.orphan_messages:
            lines.append(
                f"skipped {self.bad_chunks} corrupt chunks, {self.bad_records} unreadable records and "
                f"{self.orphan_messages} messages of unknown channels"
            )
        return "\n".join(lines)


def recover(source: str | os.PathLike[str], output: str | os.PathLike[str]) -> RecoveryReport:
    """Salvage an MCAP file whose writer was killed into a complete MCAP file at `output`: every schema,
    channel, metadata record, attachment and message that lies in complete records, in file order. Works on a
    complete file too (then it copies it). The output is written beside `output` and renamed into place when
    complete."""
    src, dst = Path(source), Path(output)
    if not src.is_file():
        raise RecoverError(f"{src}: no such file")
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecoverError(f"{dst}: the output must not be the file being recovered")
    tmp = dst.with_name(dst.name + ".partial")
    state = ReadState(size=src.stat().st_size)
    schema_ids: dict[int, int] = {}  # id in the source -> id in the copy
    channel_ids: dict[int, tuple[int, str]] = {}  # id in the source -> (id in the copy, topic)
    per_topic: dict[str, int] = {}
    used_channels: set[int] = set()
    n_meta = n_att = n_msgs = orphans = 0
    first = last = None
    try:
        records = read_records(src, state)
        head = next(records, None)  # FlightLogError for a file that is not MCAP, before tmp exists
        header = head if isinstance(head, Header) else Header(profile="", library="")
        with open(tmp, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            library = f"meca log recover ({LIBRARY_IDENTIFIER})"
            writer.start(profile=header.profile, library=f"{library}; recorded by {header.library}")
            pending = [] if head is None or isinstance(head, Header) else [head]
            for record in itertools.chain(pending, records):
                if type(record) is Message:
                    target = channel_ids.get(record.channel_id)
                    if target is None:
                        orphans += 1
                        continue
                    writer.add_message(
                        target[0], record.log_time, record.data, record.publish_time, record.sequence
                    )
                    per_topic[target[1]] = per_topic.get(target[1], 0) + 1
                    used_channels.add(target[0])
                    n_msgs += 1
                    first = record.log_time if first is None else min(first, record.log_time)
                    last = record.log_time if last is None else max(last, record.log_time)
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:  # the summary repeats schemas and channels
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        schema = schema_ids.get(record.schema_id, 0)
                        new = writer.register_channel(
                            record.topic, record.message_encoding, schema, dict(record.metadata)
                        )
                        channel_ids[record.id] = (new, record.topic)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    n_meta += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
                    n_att += 1
            writer.add_metadata(
                "recovery",
                {
                    "source": src.name,
                    "source_bytes": str(state.size),
                    "had_footer": "true" if state.footer else "false",
                    "dropped_bytes": str(state.dropped_bytes),
                    "partial_record": state.partial or "",
                    "recovered_messages": str(n_msgs),
                },
            )
            writer.finish()
        os.replace(tmp, dst)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RecoverError(f"recover {src} -> {dst}: {exc.strerror or exc}") from None
    except FlightLogError as exc:
        tmp.unlink(missing_ok=True)
        raise RecoverError(str(exc)) from None
    return RecoveryReport(
        source=src,
        output=dst,
        source_bytes=state.size,
        messages=n_msgs,
        channels=len(used_channels),
        schemas=len(schema_ids),
        metadata=n_meta,
        attachments=n_att,
        had_footer=state.footer,
        dropped_bytes=state.dropped_bytes,
        partial_record=state.partial,
        bad_chunks=state.bad_chunks,
        bad_records=state.bad_records,
        orphan_messages=orphans,
        first_log_time_ns=first,
        last_log_time_ns=last,
        per_topic=per_topic,
    )
