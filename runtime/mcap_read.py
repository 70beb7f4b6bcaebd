"""Reading sphgraph MCAP files back: messages, metadata and a summary.

Every failure to open or parse a file (missing, a directory, not MCAP, corrupt) raises
``McapReadError`` (a ``ValueError``) with a one-line message naming the file, so the CLI can
print it and exit 2.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader

__all__ = ["McapReadError", "read_messages", "read_metadata", "summary"]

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


class McapReadError(ValueError):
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
        raise McapReadError(f"{p}: not an MCAP file ({_describe(exc)})") from exc
    return f, reader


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
    merged in file order (later keys win)."""
    p = Path(path)
    f, reader = _open(p)
    out: dict[str, dict[str, str]] = {}
    try:
        for record in reader.iter_metadata():
            out.setdefault(record.name, {}).update(record.metadata)
    except _PARSE_ERRORS as exc:
        raise McapReadError(f"{p}: truncated or corrupt MCAP file, cannot read metadata ({_describe(exc)})") from exc
    finally:
        f.close()
    return out


def summary(path: str | Path) -> dict[str, Any]:
    """What is in the file::

        {"path": str, "profile": str, "library": str,
         "topics": {topic: {"schema": name or None, "schema_encoding": str,
                            "message_encoding": str, "count": int}},
         "message_count": int, "start_time": s or None, "end_time": s or None,
         "duration": s (0.0 when empty), "chunk_count": int, "metadata": [record names]}

    Uses the summary section; a file without one is scanned linearly instead.
    """
    p = Path(path)
    f, reader = _open(p)
    try:
        header = reader.get_header()
        summ = reader.get_summary()
        topics: dict[str, dict[str, Any]] = {}
        if summ is not None and summ.statistics is not None:
            counts = summ.statistics.channel_message_counts
            for cid, ch in summ.channels.items():
                schema = summ.schemas.get(ch.schema_id) if ch.schema_id else None
                entry = topics.setdefault(
                    ch.topic,
                    {
                        "schema": schema.name if schema else None,
                        "schema_encoding": schema.encoding if schema else "",
                        "message_encoding": ch.message_encoding,
                        "count": 0,
                    },
                )
                entry["count"] += int(counts.get(cid, 0))
            stats = summ.statistics
            total = int(stats.message_count)
            start = stats.message_start_time / 1e9 if total else None
            end = stats.message_end_time / 1e9 if total else None
            chunk_count = int(stats.chunk_count)
            metadata_names = [m.name for m in summ.metadata_indexes]
        else:  # no summary section: read everything
            total, start_ns, end_ns = 0, None, None
            for schema, ch, msg in reader.iter_messages(log_time_order=False):
                entry = topics.setdefault(
                    ch.topic,
                    {
                        "schema": schema.name if schema else None,
                        "schema_encoding": schema.encoding if schema else "",
                        "message_encoding": ch.message_encoding,
                        "count": 0,
                    },
                )
                entry["count"] += 1
                total += 1
                start_ns = msg.log_time if start_ns is None else min(start_ns, msg.log_time)
                end_ns = msg.log_time if end_ns is None else max(end_ns, msg.log_time)
            start = start_ns / 1e9 if start_ns is not None else None
            end = end_ns / 1e9 if end_ns is not None else None
            chunk_count = len(summ.chunk_indexes) if summ is not None else 0
            metadata_names = [m.name for m in reader.iter_metadata()]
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
    }
