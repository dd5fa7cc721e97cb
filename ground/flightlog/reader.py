"""The one MCAP reader of the flight-log tools (review, `recover`, `meca log export`, `meca log replay`): every
record in file order, the records of each chunk in place of the chunk, with no need of the summary or footer.

Lenient: the walk stops at the first record the file ends inside of (a recorder killed mid-write) and names
it (`ReadState.partial`); a complete record that does not parse, and a chunk that fails its CRC, does not
decompress or holds a record that does not parse, is counted and skipped as a whole, since its length still
says where the next record starts. Message indexes, chunk indexes, statistics and summary offsets are skipped
(they only locate what the walk reads anyway). A chunk is read whole before any of its records is handed on,
so a corrupt chunk gives nothing rather than its first part.

Messages come as `Message` tuples (cheap to make: a 10-minute flight holds about 165 000); the other records
as mcap's record classes.
"""

from __future__ import annotations

import contextlib
import io
import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Header, Metadata, Schema

from onboard.errors import MecaError

MCAP_MAGIC = b"\x89MCAP0\r\n"

_HEAD = struct.Struct("<BQ")  # every record: opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # Message: channel id, sequence, log time, publish time
_MESSAGE_RECORD = struct.Struct("<BQHIQQ")  # a message record's head and the message's
_CHUNK_HEAD = struct.Struct(
    "<QQQII"
)  # Chunk: start and end time, uncompressed size and crc, len(compression)
_U64 = struct.Struct("<Q")
_OP_MESSAGE, _OP_CHANNEL, _OP_SCHEMA = int(Opcode.MESSAGE), int(Opcode.CHANNEL), int(Opcode.SCHEMA)
_OP_CHUNK, _OP_FOOTER = int(Opcode.CHUNK), int(Opcode.FOOTER)
_PARSED = {  # top-level records handed on; the other opcodes are skipped
    int(Opcode.HEADER): Header.read,
    _OP_SCHEMA: Schema.read,
    _OP_CHANNEL: Channel.read,
    int(Opcode.METADATA): Metadata.read,
    int(Opcode.ATTACHMENT): Attachment.read,
}

# What a record or chunk that does not parse raises: the record readers (McapError, struct.error,
# UnicodeDecodeError, a ValueError), the decompressors (zstd's own error, lz4's RuntimeError) and a size field
# so large that the allocation fails.
_BAD: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    ValueError,
    EOFError,
    RuntimeError,
    MemoryError,
)
with contextlib.suppress(ImportError):
    import zstandard

    _BAD = (*_BAD, zstandard.ZstdError)


class FlightLogError(MecaError):
    """The file is missing or is not an MCAP file."""


class Message(NamedTuple):
    """A message record (the fields of mcap.records.Message)."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


Record = Header | Schema | Channel | Message | Metadata | Attachment


@dataclass
class ReadState:
    """What a walk over a file found, complete once it has ended: the file's size, the offset just past its
    last complete record (and the closing magic), the record the file ends inside of (its opcode name, or
    "record header"), whether it has a footer, and what was skipped (the last of it in `error`)."""

    size: int
    good_end: int = len(MCAP_MAGIC)
    partial: str | None = None
    footer: bool = False
    closed: bool = False  # the footer is followed by the closing magic
    bad_chunks: int = 0
    bad_records: int = 0
    error: str | None = None

    @property
    def dropped_bytes(self) -> int:
        """Bytes at the end that are no complete record (a partial one, or a cut footer magic)."""
        return self.size - self.good_end

    @property
    def complete(self) -> bool:
        """The writer finished the file (footer and magic) and every record of it was read."""
        return self.closed and self.dropped_bytes == 0 and not (self.bad_chunks or self.bad_records)

    def damage(self) -> str | None:
        """One line on what is missing or was skipped, None for a complete file."""
        parts = []
        if self.partial is not None:
            parts.append(
                f"it ends inside a {self.partial} record (byte {self.good_end} of {self.size}: its recorder was "
                "killed or the file was cut)"
            )
        elif not self.footer:
            parts.append("it has no footer (its recorder did not finish it)")
        elif not self.closed or self.dropped_bytes:
            parts.append(
                "its end after the footer is not the closing magic (the file was cut or appended to)"
            )
        if self.bad_chunks or self.bad_records:
            parts.append(
                f"{self.bad_chunks} corrupt chunks and {self.bad_records} unreadable records skipped"
            )
        return "; ".join(parts) or None


def opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


def _parse(reader, body: bytes):
    return reader(ReadDataStream(io.BytesIO(body)))


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "":
        return data
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _inflate(buf: mmap.mmap, body: int, stop: int) -> bytes:
    """The records of the chunk record buf[body:stop], decompressed and checked against its size and CRC;
    raises one of _BAD when the chunk is corrupt."""
    _t0, _t1, size, crc, n = _CHUNK_HEAD.unpack_from(buf, body)
    p = body + _CHUNK_HEAD.size
    compression = bytes(buf[p : p + n]).decode()
    (length,) = _U64.unpack_from(buf, p + n)
    p += n + _U64.size
    if p + length > stop:
        raise ValueError("the chunk's records run past its end")
    inner = _decompress(compression, buf[p : p + length], size)
    if len(inner) != size:
        raise ValueError(f"the chunk decompresses to {len(inner)} bytes, not {size}")
    if crc and zlib.crc32(inner) != crc:
        raise ValueError("the chunk fails its CRC")
    return inner


class _Inflater:
    """Chunks decompressed and checked up to _AHEAD chunks ahead of the walk, in one worker thread: zstd, lz4
    and crc32 release the GIL, so the next chunks inflate while the caller handles the records of this one.
    Measured on the 10-minute benchmark flight (242 chunks, 250 MB inflated) on a loaded 2-core machine: the
    walk takes 0.7-0.9 s instead of 0.9-1.2 s, for the same CPU time."""

    _AHEAD = 2

    def __init__(self, buf: mmap.mmap, size: int, start: int = len(MCAP_MAGIC)) -> None:
        self._buf, self._size = buf, size  # size: where the walk stops (the file's end, or a part's)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-inflate")
        self._pending: dict[int, Future[bytes]] = {}
        self._scan = start  # the next top-level record to look at for chunks

    def get(self, body: int, stop: int) -> bytes:
        """The chunk record buf[body:stop] inflated (raises one of _BAD when it is corrupt)."""
        future = self._pending.pop(body, None)
        self._queue(body)
        return future.result() if future is not None else _inflate(self._buf, body, stop)

    def _queue(self, after: int) -> None:
        """Start on the chunks after the one whose content starts at `after` (found by their record heads),
        up to _AHEAD in flight."""
        head, buf, size = _HEAD.unpack_from, self._buf, self._size
        off = max(self._scan, after - 9)
        while len(self._pending) < self._AHEAD and off + 9 <= size:
            opcode, length = head(buf, off)
            body, stop = off + 9, off + 9 + length
            if stop > size or opcode == _OP_FOOTER:
                break
            if opcode == _OP_CHUNK and body > after:
                self._pending[body] = self._pool.submit(_inflate, buf, body, stop)
            off = stop
        self._scan = off

    def close(self) -> None:
        for future in self._pending.values():
            future.cancel()
        self._pool.shutdown(wait=True)


def _chunk_records(inner: bytes, by_channel: dict[int, list[Message]] | None) -> list[Record]:
    """The schemas, channels and messages of a chunk's records (the messages put into by_channel instead,
    when given); raises one of _BAD when one of its records does not parse."""
    out: list[Record] = []
    add = out.append
    mine: dict[int, list[Message]] = {}  # this chunk's messages by channel, handed on once all of it parsed
    # This loop runs once per message (165 000 times in a 10-minute flight): one unpack reads a record's
    # opcode and length and, for a message, its channel, sequence and times (when 31 bytes are left).
    head, message_record, make = _HEAD.unpack_from, _MESSAGE_RECORD.unpack_from, tuple.__new__
    off, end = 0, len(inner)
    last = end - _MESSAGE_RECORD.size
    while off < end:
        if off <= last:
            opcode, length, channel, seq, log, pub = message_record(inner, off)
        else:
            opcode, length = head(inner, off)
        at = off + 9
        off = at + length
        if off > end:
            raise ValueError("a record runs past the chunk's end")
        if opcode == _OP_MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise ValueError("a message record shorter than its header")
            msg = make(Message, (channel, seq, log, pub, inner[at + _MESSAGE_HEAD.size : off]))
            if by_channel is None:
                add(msg)
            else:
                bucket = mine.get(channel)
                if bucket is None:
                    bucket = mine[channel] = []
                bucket.append(msg)
        elif opcode in (_OP_CHANNEL, _OP_SCHEMA):
            add(_parse(_PARSED[opcode], inner[at:off]))
    if by_channel is not None:
        for channel, msgs in mine.items():
            bucket = by_channel.get(channel)
            if bucket is None:
                by_channel[channel] = msgs
            else:
                bucket += msgs
    return out


def _open(path: Path) -> tuple[io.BufferedReader, int]:
    """The file open for reading, and its size; raises FlightLogError when it is missing or is not MCAP."""
    try:
        fh = open(path, "rb")  # noqa: SIM115 - the caller closes it
    except OSError as exc:
        raise FlightLogError(f"{path}: {exc.strerror or exc}") from None
    size = os.fstat(fh.fileno()).st_size
    if size < len(MCAP_MAGIC) or fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        fh.close()
        raise FlightLogError(f"{path}: not an MCAP file (its first 8 bytes are not the MCAP magic)")
    return fh, size


def read_records(
    path: str | os.PathLike[str],
    state: ReadState | None = None,
    by_channel: dict[int, list[Message]] | None = None,
    start: int | None = None,
    stop: int | None = None,
) -> Iterator[Record]:
    """The records of an MCAP file (module docstring), filling `state` as it goes. With `by_channel`, the
    messages are appended to by_channel[channel id] instead of being yielded (for a reader that takes the
    messages of each channel together: cheaper than a loop over them all). Raises FlightLogError when the file
    is missing or does not start with the MCAP magic, and nothing for a damaged one.

    `start` and `stop` read a part of the file: the top-level records from byte `start` (a record's first
    byte, as `record_starts` gives) up to byte `stop` (another one's, or None for the end); a part that stops
    before the end leaves `state` without footer, and that is no damage."""
    path = Path(path)
    fh, size = _open(path)
    with fh:
        st = state if state is not None else ReadState(size)
        st.size = size
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        first = len(MCAP_MAGIC) if start is None else start
        end = size if stop is None else min(stop, size)
        inflater = _Inflater(buf, end, first)
        try:
            yield from _walk(buf, st, inflater, by_channel, first, end)
        finally:
            inflater.close()
            buf.close()


def record_starts(path: str | os.PathLike[str]) -> list[tuple[int, int]]:
    """(offset, opcode) of the file's top-level records, by their heads alone (no chunk is read), up to the
    footer or to the first record the file ends inside of: the offsets a walk over the file visits."""
    fh, size = _open(Path(path))
    with fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        out = []
        head = _HEAD.unpack_from
        off = len(MCAP_MAGIC)
        while off + 9 <= size:
            opcode, length = head(buf, off)
            if off + 9 + length > size:
                break
            out.append((off, opcode))
            if opcode == _OP_FOOTER:
                break
            off += 9 + length
        return out


_FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary start, summary offset start, summary crc


def summary_channels(path: str | os.PathLike[str]) -> dict[int, Channel] | None:
    """The channels of a finished file's summary section (the writer repeats every channel there), None
    when the file has no footer and closing magic, no summary, or a summary that does not parse."""
    fh, size = _open(Path(path))
    with fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        at = size - len(MCAP_MAGIC) - _FOOTER.size
        if at < len(MCAP_MAGIC) or buf[size - len(MCAP_MAGIC) :] != MCAP_MAGIC:
            return None
        opcode, length, summary, _offsets, _crc = _FOOTER.unpack_from(buf, at)
        if opcode != _OP_FOOTER or length != _FOOTER.size - 9 or not len(MCAP_MAGIC) <= summary < at:
            return None
        out: dict[int, Channel] = {}
        off = summary
        try:
            while off + 9 <= at:
                opcode, length = _HEAD.unpack_from(buf, off)
                body, off = off + 9, off + 9 + length
                if off > at:
                    return None
                if opcode == _OP_CHANNEL:
                    ch = _parse(Channel.read, buf[body:off])
                    out[ch.id] = ch
        except _BAD:
            return None
        return out


def _walk(
    buf: mmap.mmap,
    st: ReadState,
    inflater: _Inflater,
    by_channel: dict[int, list[Message]] | None,
    start: int,
    size: int,
) -> Iterator[Record]:
    head = _HEAD.unpack_from
    off = st.good_end = start
    while off < size:
        if off + 9 > size:
            st.partial = "record header"
            return
        opcode, length = head(buf, off)
        body = off + 9
        stop = body + length
        if stop > size:
            st.partial = opcode_name(opcode)
            return
        try:
            if opcode == _OP_MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise ValueError("a message record shorter than its header")
                channel, seq, log, pub = _MESSAGE_HEAD.unpack_from(buf, body)
                records: list[Record] = [
                    Message(channel, seq, log, pub, buf[body + _MESSAGE_HEAD.size : stop])
                ]
                if by_channel is not None:
                    by_channel.setdefault(channel, []).extend(records)
                    records = []
            elif opcode == _OP_CHUNK:
                records = _chunk_records(inflater.get(body, stop), by_channel)
            elif opcode in _PARSED:
                records = [_parse(_PARSED[opcode], buf[body:stop])]
            else:
                records = []
        except _BAD as exc:
            if opcode == _OP_CHUNK:
                st.bad_chunks += 1
            else:
                st.bad_records += 1
            st.error = f"{opcode_name(opcode)} record at byte {off}: {type(exc).__name__} {exc}".strip()
            records = []
        off = st.good_end = stop
        if opcode == _OP_FOOTER:
            st.footer = True
            if buf[stop : stop + len(MCAP_MAGIC)] == MCAP_MAGIC:
                st.good_end = stop + len(MCAP_MAGIC)
                st.closed = True
            return
        yield from records


def channel_messages(
    path: str | os.PathLike[str], state: ReadState | None = None
) -> Iterator[tuple[Channel, Message]]:
    """(channel, message) for every message whose channel the file defines, in file order."""
    channels: dict[int, Channel] = {}
    for record in read_records(path, state):
        if type(record) is Message:
            ch = channels.get(record.channel_id)
            if ch is not None:
                yield ch, record
        elif isinstance(record, Channel):
            channels.setdefault(record.id, record)
