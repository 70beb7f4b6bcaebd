"""Reading sphgraph MCAP files back: messages, metadata and a summary.

Every failure to open or parse a file (missing, a directory, not MCAP, corrupt) raises
``McapReadError`` (a ``ValueError``) with a one-line message naming the file, so the CLI can
print it and exit 2.
"""
# Over 400 lines: reading an MCAP file and recovering a damaged one share the record parser;
# the recovery report is part of what every reader returns.
from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import McapReader, make_reader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from sphgraph.graph.errors import SphgraphError

MCAP0_MAGIC = b"\x89MCAP0\r\n"

__all__ = ["McapReadError", "read_messages", "read_metadata", "summary", "recover_messages",
           "RecoveredMessages", "RecoveryReport", "TopicRecovery", "scan_from"]

# What the mcap package (and the decompressors under it) raise on a damaged or foreign file.
_PARSE_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    EOFError,
    OSError,
    KeyError,
    IndexError,
    ValueError,
    UnicodeDecodeError,
)
try:  # zstandard.ZstdError derives from Exception only
    import zstandard

    _PARSE_ERRORS += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - zstandard is a dependency
    pass


class McapReadError(SphgraphError, ValueError):
    """An MCAP file is missing, is not MCAP, or cannot be read."""


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text and text[0] else type(exc).__name__


def _open(path: str | Path) -> tuple[IO[bytes], McapReader]:
    p = Path(path)
    if not p.exists():
        raise McapReadError(f"{p}: no such file")
    if p.is_dir():
        raise McapReadError(f"{p}: is a directory, not an MCAP file")
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise McapReadError(f"{p}: cannot open: {exc.strerror or exc}") from exc
    try:
        reader = make_reader(f)  # checks the leading magic
        reader.get_header()
    except _PARSE_ERRORS as exc:
        f.close()
        if _has_magic(p):
            raise McapReadError(f"{p}: truncated MCAP file: it ends inside its header, nothing "
                                "could be read") from exc
        raise McapReadError(f"{p}: not an MCAP file ({_describe(exc)})") from exc
    return f, reader


def _has_magic(p: Path) -> bool:
    try:
        with open(p, "rb") as f:
            return f.read(len(MCAP0_MAGIC)) == MCAP0_MAGIC
    except OSError:
        return False


def _check_mcap_file(p: Path) -> None:
    """Exists, is a file, starts with the MCAP magic (else McapReadError)."""
    if not p.exists():
        raise McapReadError(f"{p}: no such file")
    if p.is_dir():
        raise McapReadError(f"{p}: is a directory, not an MCAP file")
    try:
        with open(p, "rb") as f:
            magic = f.read(len(MCAP0_MAGIC))
    except OSError as exc:
        raise McapReadError(f"{p}: cannot open: {exc.strerror or exc}") from exc
    if magic != MCAP0_MAGIC:
        raise McapReadError(f"{p}: not an MCAP file (it does not start with the MCAP magic)")


def _topic_filter(topics: str | Iterable[str] | None) -> list[str] | None:
    if topics is None:
        return None
    if isinstance(topics, str):
        return [topics]
    return list(topics)


def read_messages(
    path: str | Path, topics: str | Iterable[str] | None = None
) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """Iterate ``(topic, log_time_seconds, decoded_json)`` over the file in log-time order,
    optionally only for ``topics`` (one topic or several).  The file is checked when this is
    called, so a missing or non-MCAP file raises ``McapReadError`` at once."""
    p = Path(path)
    f, reader = _open(p)
    wanted = _topic_filter(topics)
    try:
        reader.get_summary()  # a damaged footer/summary is reported here rather than mid-loop
    except _PARSE_ERRORS as exc:
        f.close()
        raise McapReadError(f"{p}: truncated or corrupt MCAP file, cannot read its summary ({_describe(exc)})") from exc
    return _iter_messages(p, f, reader, wanted)


def _iter_messages(
    p: Path, f: IO[bytes], reader: McapReader, topics: list[str] | None
) -> Iterator[tuple[str, float, dict[str, Any]]]:
    try:
        it = reader.iter_messages(topics=topics, log_time_order=True)
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except _PARSE_ERRORS as exc:
                raise McapReadError(f"{p}: truncated or corrupt MCAP file, cannot read messages ({_describe(exc)})") from exc
            _schema, channel, message = item
            if channel.message_encoding != "json":
                raise McapReadError(
                    f"{p}: topic {channel.topic!r} has message encoding "
                    f"{channel.message_encoding!r}; only 'json' is supported"
                )
            try:
                decoded = json.loads(message.data)
            except (ValueError, UnicodeDecodeError) as exc:
                raise McapReadError(
                    f"{p}: topic {channel.topic!r}: message at log time {message.log_time} ns "
                    f"is not valid JSON ({_describe(exc)})"
                ) from exc
            yield channel.topic, message.log_time / 1e9, decoded
    finally:
        f.close()


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """All metadata records as ``{record name: {key: value}}``; records sharing a name are
    merged in file order (later keys win).  A truncated file is scanned from the start, so the
    metadata written before the first message is found even when the run was killed."""
    p = Path(path)
    f, reader = _open(p)
    out: dict[str, dict[str, str]] = {}
    try:
        try:
            reader.get_summary()
            for record in reader.iter_metadata():
                out.setdefault(record.name, {}).update(record.metadata)
            return out
        except _PARSE_ERRORS:
            pass
    finally:
        f.close()
    rec = recover_messages(p)
    for _ in rec.raw():
        pass
    return rec.report.metadata


def _topic_entry(schema: Any, ch: Any) -> dict[str, Any]:
    return {
        "schema": schema.name if schema else None,
        "schema_encoding": schema.encoding if schema else "",
        "message_encoding": ch.message_encoding,
        "count": 0,
    }


def summary(path: str | Path) -> dict[str, Any]:
    """What is in the file::

        {"path": str, "profile": str, "library": str,
         "topics": {topic: {"schema": name or None, "schema_encoding": str,
                            "message_encoding": str, "count": int}},
         "message_count": int, "start_time": s or None, "end_time": s or None,
         "duration": s (0.0 when empty), "chunk_count": int, "metadata": [record names],
         "attachments": {"count": int, "bytes": int} (their data),
         "complete": bool, "damage": None or one line saying what was recovered}

    Uses the summary section; a file without one (killed, truncated) is scanned from the start
    up to its last complete chunk instead, and ``complete`` is False.
    """
    p = Path(path)
    f, reader = _open(p)
    try:
        header = reader.get_header()
        try:
            summ = reader.get_summary()
        except _PARSE_ERRORS:
            summ = None
        topics: dict[str, dict[str, Any]] = {}
        if summ is not None and summ.statistics is not None:
            counts = summ.statistics.channel_message_counts
            for cid, ch in summ.channels.items():
                schema = summ.schemas.get(ch.schema_id) if ch.schema_id else None
                entry = topics.setdefault(ch.topic, _topic_entry(schema, ch))
                entry["count"] += int(counts.get(cid, 0))
            stats = summ.statistics
            total = int(stats.message_count)
            start = stats.message_start_time / 1e9 if total else None
            end = stats.message_end_time / 1e9 if total else None
            chunk_count = int(stats.chunk_count)
            metadata_names = [m.name for m in summ.metadata_indexes]
            attached = [int(a.data_size) for a in summ.attachment_indexes]
            complete, damage = True, None
        else:  # no (readable) summary section: scan what is there
            rec = recover_messages(p, attachments="")
            start_ns = end_ns = None
            for schema, ch, msg in rec.raw():
                entry = topics.setdefault(ch.topic, _topic_entry(schema, ch))
                entry["count"] += 1
                start_ns = msg.log_time if start_ns is None else min(start_ns, msg.log_time)
                end_ns = msg.log_time if end_ns is None else max(end_ns, msg.log_time)
            total = rec.report.message_count
            start = start_ns / 1e9 if start_ns is not None else None
            end = end_ns / 1e9 if end_ns is not None else None
            chunk_count = rec.report.chunks
            metadata_names = list(rec.report.metadata)
            attached = [len(d) for d in rec.attachments.values()]
            complete = rec.report.complete and not rec.report.bad_chunks
            damage = None if complete else rec.report.describe()
    except _PARSE_ERRORS as exc:
        raise McapReadError(f"{p}: truncated or corrupt MCAP file ({_describe(exc)})") from exc
    finally:
        f.close()
    return {
        "path": str(p),
        "profile": header.profile,
        "library": header.library,
        "topics": topics,
        "message_count": total,
        "start_time": start,
        "end_time": end,
        "duration": (end - start) if total else 0.0,
        "chunk_count": chunk_count,
        "metadata": metadata_names,
        "attachments": {"count": len(attached), "bytes": sum(attached)},
        "complete": complete,
        "damage": damage,
    }


# --------------------------------------------------------------------------------------------
# Damaged files: a linear scan that keeps every complete chunk
#
# A run killed mid-way (SIGKILL, power loss) leaves a file without data end, summary and
# footer, and possibly a last record cut in the middle.  ``recover_messages`` reads such a file
# from the start, record by record (each record is opcode u8 + length u64 + body), and yields
# the messages of every record that is whole: a chunk is used only when its whole record is in
# the file and it decompresses with a matching CRC.  It stops at the first record that does not
# fit in the file (the truncation point) and skips chunks whose data is corrupt but whose
# framing is intact.  The report says what was recovered, per topic, up to which time.


@dataclass
class TopicRecovery:
    """Messages recovered on one topic: count and first/last log time [s]."""

    schema: str | None
    count: int = 0
    first_time: float | None = None
    last_time: float | None = None


@dataclass
class RecoveryReport:
    """What a linear scan of an MCAP file found (filled in while iterating)."""

    path: str
    file_size: int
    complete: bool = False           # footer and closing magic found: the file was finished
    chunks: int = 0                  # complete chunks whose messages were read
    bad_chunks: list[tuple[int, str]] = field(default_factory=list)  # (offset, why) skipped
    stopped_at: int | None = None    # byte offset where reading stopped (None: read to the end)
    reason: str | None = None        # why it stopped early
    readable_until: int = 0          # byte offset just after the last whole record
    topics: dict[str, TopicRecovery] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def damaged(self) -> bool:
        return not self.complete or bool(self.bad_chunks)

    @property
    def last_time(self) -> float | None:
        times = [t.last_time for t in self.topics.values() if t.last_time is not None]
        return max(times) if times else None

    def describe(self) -> str:
        """One line: what happened to the file and what was recovered."""
        name = self.path
        if self.complete and not self.bad_chunks:
            state = "complete"
        elif self.complete:
            state = "finished, but with corrupt chunks"
        elif self.stopped_at is not None:
            state = (f"truncated or corrupt at byte {self.stopped_at} of {self.file_size} "
                     f"({self.reason})")
        else:
            state = f"ends after {self.file_size} bytes without a summary or footer (not closed)"
        if self.bad_chunks:
            state += f"; skipped {len(self.bad_chunks)} corrupt chunk(s) at byte " + ", ".join(
                str(o) for o, _ in self.bad_chunks[:3]) + ("..." if len(self.bad_chunks) > 3 else "")
        if not self.message_count:
            return f"{name}: {state}; no message could be recovered"
        per_topic = ", ".join(
            f"{topic} {t.count} (to t = {t.last_time:.6g} s)" for topic, t in self.topics.items())
        what = "read" if not self.damaged else "recovered"
        return (f"{name}: {state}; {what} {self.message_count} messages in {self.chunks} complete "
                f"chunk(s): {per_topic}")


class RecoveredMessages:
    """Iterator over ``(topic, log_time_seconds, decoded_json)`` of a possibly damaged file, in
    file order; ``report`` (a :class:`RecoveryReport`) is complete once iteration has ended.
    ``raw()`` yields ``(schema, channel, message)`` mcap records instead."""

    def __init__(self, path: str | Path, topics: str | Iterable[str] | None = None,
                 attachments: str | None = None, first_only: Iterable[str] = ()):
        self.path = Path(path)
        # topics whose messages after their first are yielded undecoded, as None (a reader
        # that needs only their first message and their times skips their JSON)
        self._first_only = set(first_only)
        self._topics = _topic_filter(topics)
        _check_mcap_file(self.path)
        self.report = RecoveryReport(path=str(self.path), file_size=self.path.stat().st_size)
        self._used = False
        self._prefix = attachments
        # name -> data of the whole attachments whose names start with ``attachments`` (filled
        # in while iterating; a corrupt one is skipped and noted in the report)
        self.attachments: dict[str, bytes] = {}

    def raw(self) -> Iterator[tuple[Any, Any, Any]]:
        if self._used:
            raise RuntimeError("RecoveredMessages can be iterated once; make a new one")
        self._used = True
        wanted = set(self._topics) if self._topics is not None else None
        kept = None if self._prefix is None else (self._prefix, self.attachments)
        for schema, channel, message in _scan(self.path, self.report, kept):
            if wanted is None or channel.topic in wanted:
                yield schema, channel, message

    def __iter__(self) -> Iterator[tuple[str, float, dict[str, Any] | None]]:
        seen: set[str] = set()
        for _schema, channel, message in self.raw():
            if channel.topic in self._first_only and channel.topic in seen:
                yield channel.topic, message.log_time / 1e9, None
                continue
            decoded = decode_json(channel, message)
            if decoded is not None:
                seen.add(channel.topic)
                yield channel.topic, message.log_time / 1e9, decoded


def decode_json(channel: Any, message: Any) -> Any:
    """The JSON payload of a message, or None when it is not (valid) JSON."""
    if channel.message_encoding != "json":
        return None
    try:
        return json.loads(message.data)
    except (ValueError, UnicodeDecodeError):
        return None


def recover_messages(path: str | Path, topics: str | Iterable[str] | None = None,
                     attachments: str | None = None,
                     first_only: Iterable[str] = ()) -> RecoveredMessages:
    """Read the messages of a finished, truncated or corrupt file up to its last complete chunk.

        rec = recover_messages("runs/db/run.mcap", "/keyframes")
        for topic, t, msg in rec:
            ...
        if rec.report.damaged:
            print(rec.report.describe())   # "... recovered 12 messages ...: /keyframes 12 (to t = 0.4 s)"

    With ``attachments`` (a name prefix) the whole attachments of that prefix are kept too, in
    ``rec.attachments`` (name -> data). The messages of the topics in ``first_only`` after
    their first come undecoded, as None (with their log times).

    Raises :class:`McapReadError` only when the file is missing or is not MCAP at all."""
    return RecoveredMessages(path, topics, attachments, first_only)


_HEADER = struct.Struct("<BQ")


def _scan(path: Path, report: RecoveryReport, attachments=None) -> Iterator[tuple[Any, Any, Any]]:
    for _offset, schema, channel, message in scan_from(path, report, attachments=attachments):
        yield schema, channel, message


def scan_from(path: str | Path, report: RecoveryReport, offset: int | None = None,
              schemas: dict[int, Any] | None = None, channels: dict[int, Any] | None = None,
              attachments: tuple[str, dict[str, bytes]] | None = None
              ) -> Iterator[tuple[int, Any, Any, Any]]:
    """The linear scan of :func:`recover_messages`, from byte ``offset`` (a record boundary:
    the start, or a ``report.readable_until`` of an earlier scan) and with the ``schemas`` and
    ``channels`` an earlier scan collected (both dicts are filled in as records are read).
    Yields ``(record_offset, schema, channel, message)``: the byte offset of the record that
    holds the message (its chunk) comes with it, so a reader of a file that is still growing
    can index it once, resume where it stopped and read one chunk back later. ``attachments``
    (prefix, dict): the data of every whole attachment whose name starts with the prefix goes
    into the dict by name (its CRC checked; a corrupt one is noted in ``report.bad_chunks``)."""
    path = Path(path)
    schemas = {} if schemas is None else schemas
    channels = {} if channels is None else channels
    size = report.file_size
    with open(path, "rb") as f:
        if offset is None or offset <= len(MCAP0_MAGIC):
            magic = f.read(len(MCAP0_MAGIC))
            if magic != MCAP0_MAGIC:
                report.stopped_at, report.reason = 0, "no MCAP magic"
                return
            offset = len(MCAP0_MAGIC)
        else:
            f.seek(offset)
        report.readable_until = offset
        in_data = True
        while True:
            head = f.read(_HEADER.size)
            if not head:
                return  # ends cleanly between records, but without a footer
            if len(head) < _HEADER.size:
                report.stopped_at, report.reason = offset, "record header cut short"
                return
            opcode, length = _HEADER.unpack(head)
            if length > size - offset - _HEADER.size:
                report.stopped_at = offset
                report.reason = (f"{_opcode_name(opcode)} record of {length} bytes does not fit "
                                 f"in the {size - offset - _HEADER.size} bytes left")
                return
            body = f.read(length)
            if len(body) < length:  # the file shrank under us
                report.stopped_at, report.reason = offset, "file ends inside a record"
                return
            start, offset = offset, offset + _HEADER.size + length
            stream = ReadDataStream(BytesIO(body))
            try:
                if opcode == Opcode.FOOTER:
                    report.readable_until = offset
                    if f.read(len(MCAP0_MAGIC)) == MCAP0_MAGIC:
                        report.complete = True
                    else:
                        report.stopped_at, report.reason = offset, "closing magic missing"
                    return
                if not in_data:
                    report.readable_until = offset
                    continue  # summary section: nothing more to take
                if opcode == Opcode.DATA_END:
                    in_data = False
                elif opcode == Opcode.CHUNK:
                    chunk = Chunk.read(stream)
                    try:
                        records = breakup_chunk(chunk, validate_crc=True)
                    except _PARSE_ERRORS as exc:
                        report.bad_chunks.append((start, _describe(exc)))
                        report.readable_until = offset
                        continue
                    report.chunks += 1
                    for rec in records:
                        for item in _take(rec, schemas, channels, report):
                            yield (start, *item)
                elif opcode == Opcode.ATTACHMENT and attachments is not None:
                    _keep_attachment(body, start, attachments, report)
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA):
                    rec = _read_top_level(opcode, stream, length)
                    for item in _take(rec, schemas, channels, report):
                        yield (start, *item)
            except _PARSE_ERRORS as exc:
                report.stopped_at = start
                report.reason = f"corrupt {_opcode_name(opcode)} record ({_describe(exc)})"
                return
            report.readable_until = offset


def _keep_attachment(body: bytes, start: int, attachments: tuple[str, dict[str, bytes]],
                     report: RecoveryReport) -> None:
    """Put an attachment record's data under its name when the name has the prefix and the
    record's CRC (of everything before it; 0: none written) matches."""
    prefix, kept = attachments
    crc = int.from_bytes(body[-4:], "little") if len(body) >= 4 else None
    if crc is None or (crc and zlib.crc32(memoryview(body)[:-4]) != crc):
        report.bad_chunks.append((start, "attachment record: CRC mismatch"))
        return                       # its length framed it: the scan goes on after it
    try:
        rec = Attachment.read(ReadDataStream(BytesIO(body)))
    except _PARSE_ERRORS as exc:
        report.bad_chunks.append((start, f"attachment record: {_describe(exc)}"))
        return
    if rec.name.startswith(prefix):
        kept[rec.name] = rec.data


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode:#x})"


def _read_top_level(opcode: int, stream: ReadDataStream, length: int) -> Any:
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, length)
    return Metadata.read(stream)


def _take(rec: Any, schemas: dict, channels: dict, report: RecoveryReport):
    if isinstance(rec, Schema):
        schemas[rec.id] = rec
    elif isinstance(rec, Channel):
        channels[rec.id] = rec
    elif isinstance(rec, Metadata):
        report.metadata.setdefault(rec.name, {}).update(rec.metadata)
    elif isinstance(rec, Message):
        channel = channels.get(rec.channel_id)
        if channel is None:
            return  # its channel record was lost: nothing can decode it
        schema = schemas.get(channel.schema_id)
        t = rec.log_time / 1e9
        entry = report.topics.get(channel.topic)
        if entry is None:
            entry = report.topics[channel.topic] = TopicRecovery(schema.name if schema else None)
        entry.count += 1
        entry.first_time = t if entry.first_time is None else min(entry.first_time, t)
        entry.last_time = t if entry.last_time is None else max(entry.last_time, t)
        yield schema, channel, rec
