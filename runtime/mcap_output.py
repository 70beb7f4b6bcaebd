"""Run outputs: ``McapOutput`` writes ``DIR/run.mcap`` plus CSV tables; ``NullOutput`` discards.

Both implement ``nodes.io.RunOutput``.  MCAP layout written by ``McapOutput``:

* header profile ``""`` (no well-known profile applies), library
  ``sphgraph/<ver>; mcap-python/<ver>``;
* chunked, zstd-compressed, chunks of about ``chunk_size`` (1 MiB) uncompressed, with message
  indexes, chunk indexes, statistics, repeated schemas/channels and summary offsets;
* one channel per topic, message encoding ``json``; schema encoding ``jsonschema``, schema data
  the compact JSON of the schema dict; one schema record per schema name;
* ``log_time == publish_time == round(time * 1e9)`` ns of simulated time, ``sequence`` counting
  up per channel from 0;
* a metadata record ``"sphgraph"`` with the string dict given at construction (more can be
  added with :meth:`McapOutput.add_metadata`).

Messages are streamed: only the writer's current chunk is held in memory.

Crash safety:

* every chunk is handed to the operating system (``flush``) as soon as it is written, and the
  chunk in progress is closed and written after at most ``flush_interval`` seconds of wall time
  (checked when a message arrives), so a process killed at any moment (SIGKILL included) leaves
  a file whose every complete chunk is readable (``runtime.mcap_read.recover_messages``); what
  is lost is at most the messages of the last ``flush_interval`` seconds;
* the metadata record is written (and flushed) before any message, so even a file killed before
  its first chunk names its graph;
* a Ctrl-C (SIGINT) or SIGTERM that arrives while a record is being written is held until the
  record is complete, so :meth:`McapOutput.close` (run in ``finally``) always finishes a
  consistent file;
* a failed write (a full disk, an I/O error) cuts the file back to its last whole record and
  raises ``WriteError``; a removed output directory is noticed at the next chunk, and what was
  written is put back (``runtime.outdir.GuardedFile``); the file then ends at its last complete
  chunk, without a summary, and reads as a truncated file does;
* ``DIR/run.mcap.lock`` keeps a second run from writing the same directory at once
  (``runtime.outdir.RunLock``); an unusable directory raises ``OutDirError`` before anything
  is written.
"""
# Over 400 lines: the writer and its crash safety (chunk-aligned truncation, a removed output
# directory put back, the finish on errors) are one state machine.
from __future__ import annotations

import json
import math
import os
import time as _time
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Mapping, Sequence

import mcap
import numpy as np
import orjson
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType, Writer

from sphgraph.nodes.errors import OutputConflict
from sphgraph.runtime.errors import OutDirError, WriteError
from sphgraph.runtime.outdir import CsvTable, GuardedFile, RunLock, interrupts_deferred

__all__ = ["McapOutput", "NullOutput", "MCAP_FILENAME", "METADATA_NAME", "time_to_ns"]

MCAP_FILENAME = "run.mcap"
METADATA_NAME = "sphgraph"
CHUNK_SIZE = 1024 * 1024        # default chunk size [bytes, uncompressed]
FLUSH_INTERVAL = 1.0            # default: close the chunk in progress after this many wall seconds


def _library_identifier() -> str:
    try:
        from importlib.metadata import version

        ours = version("sphgraph")
    except Exception:  # not installed as a distribution (running from a checkout)
        ours = "0+unknown"
    theirs = getattr(mcap, "__version__", "unknown")
    return f"sphgraph/{ours}; mcap-python/{theirs}"


def time_to_ns(time: float) -> int:
    """Simulated time [s] -> integer nanoseconds, as stored in MCAP log/publish times."""
    try:
        t = float(time)
    except (TypeError, ValueError):
        raise TypeError(f"time must be a number of seconds, got {time!r}") from None
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"time must be finite and >= 0 seconds, got {time!r}")
    return int(round(t * 1e9))


# --------------------------------------------------------------------------------------------
# JSON encoding of messages


def _json_default(obj: Any) -> Any:
    """Make numpy / torch values JSON-serialisable (scalars -> Python numbers, arrays -> lists)."""
    if hasattr(obj, "detach"):  # torch.Tensor
        obj = obj.detach().cpu().numpy()
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return obj.tolist()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def _sanitize(obj: Any) -> Any:
    """Replace non-finite floats (not valid JSON) with None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitize(v) for v in obj]
    if hasattr(obj, "detach") or hasattr(obj, "tolist"):
        return _sanitize(_json_default(obj))
    return obj


_ORJSON_OPTIONS = (orjson.OPT_NON_STR_KEYS | orjson.OPT_PASSTHROUGH_DATACLASS
                   | orjson.OPT_PASSTHROUGH_DATETIME)


def _orjson_default(obj: Any) -> Any:
    """orjson's hook: a tensor's or array's values written by orjson from its buffer
    (OPT_SERIALIZE_NUMPY, as a verbatim fragment: 25x faster than ``tolist`` for a
    keyframe's tensors on a 2-core VM), floats as float64 so that the text is what ``tolist``
    would give (a float32 value widened exactly, not its shortest float32 form); the rest as
    :func:`_json_default`."""
    if hasattr(obj, "detach"):  # torch.Tensor
        obj = obj.detach().cpu().numpy()
    if type(obj) is np.ndarray and obj.ndim > 0 and obj.dtype.kind in "fiub":
        # (a masked array, whose masked values tolist writes as null, is not an ndarray here)
        if obj.dtype.kind == "f" and obj.dtype != np.float64:
            obj = obj.astype(np.float64)
        elif not obj.dtype.isnative:           # orjson reads native byte order only
            obj = obj.astype(obj.dtype.newbyteorder("="))
        return orjson.Fragment(orjson.dumps(np.ascontiguousarray(obj),
                                            option=orjson.OPT_SERIALIZE_NUMPY))
    return _json_default(obj)


def encode_json(message: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON; NaN/Inf become ``null`` so the file stays valid JSON.

    Encoded by orjson (a keyframe's or a scene update's thousands of floats: 8-10x faster
    than the standard library, the floats written in their shortest round-trip form, so
    they read back the same; tensors and arrays written from their buffers, the same text
    as their ``tolist``). Dataclasses and datetimes go to the same hook as before, which
    refuses them (a node's state dumped into a message by mistake is an error, not a file
    full of tensors); what orjson refuses (integers beyond 64 bits, nesting deeper than 254,
    invalid UTF-8, types neither knows) goes to the standard library, which encodes it or
    says what it is."""
    try:
        return orjson.dumps(message, default=_orjson_default, option=_ORJSON_OPTIONS)
    except orjson.JSONEncodeError:
        pass
    text = json.dumps(_sanitize(message), separators=(",", ":"), allow_nan=False,
                      default=_json_default)
    return text.encode("utf-8")


def _schema_bytes(schema: Mapping[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":"), allow_nan=False).encode("utf-8")


# --------------------------------------------------------------------------------------------
# MCAP output


class McapChannel:
    """One MCAP channel; ``write(time, message)`` logs a JSON message at simulated ``time``."""

    def __init__(self, output: "McapOutput", channel_id: int, topic: str, schema_name: str):
        self._output = output
        self.channel_id = channel_id
        self.topic = topic
        self.schema_name = schema_name
        self._sequence = 0

    def write(self, time: float, message: dict[str, Any]) -> None:
        ns = time_to_ns(time)
        data = encode_json(message)
        self._output._add_message(self, ns, data, self._sequence)
        self._sequence += 1


class McapOutput:
    """Writes a run to ``directory/run.mcap`` (channels) and ``directory/<name>`` (tables).

    ``metadata`` (str -> str) is stored as the MCAP metadata record ``"sphgraph"``.  Call
    :meth:`close` (idempotent) or use as a context manager to finish the file with its summary.

    ``chunk_size`` [bytes, uncompressed] bounds the memory held by the writer and the data a
    crash can lose; ``flush_interval`` [s of wall time, 0 = never] closes the chunk in
    progress when a message arrives that long after the last write, so a slow run also reaches
    the disk regularly.  ``None`` means the module's ``CHUNK_SIZE`` / ``FLUSH_INTERVAL``
    (read at construction).  ``clock`` is the wall clock (a test may pass its own).
    """

    def __init__(self, directory: Path | str, metadata: Mapping[str, str] | None = None, *,
                 chunk_size: int | None = None, flush_interval: float | None = None,
                 clock=_time.monotonic):
        chunk_size = CHUNK_SIZE if chunk_size is None else int(chunk_size)
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 byte, got {chunk_size}")
        flush_interval = FLUSH_INTERVAL if flush_interval is None else float(flush_interval)
        if flush_interval < 0:
            raise ValueError(f"flush_interval must be >= 0 seconds, got {flush_interval}")
        self.chunk_size = chunk_size
        self.flush_interval = float(flush_interval) if flush_interval else None
        self._clock = clock
        self.directory = Path(directory)
        self.path = self.directory / MCAP_FILENAME
        meta = self._check_metadata(METADATA_NAME, metadata or {})
        _make_directory(self.directory)
        self._lock = RunLock.acquire(self.directory, self.path)
        self._closed = False
        self._schemas: dict[str, tuple[int, bytes]] = {}   # name -> (id, data)
        self._channels: dict[str, McapChannel] = {}        # topic -> channel
        self._tables: dict[str, CsvTable] = {}             # resolved path -> table
        self._last_ns = self._durable_ns = None            # newest message, newest on disk
        try:
            self._file = GuardedFile(self.path)
            self._file.durable = self._durable
            self._writer = Writer(
                self._file,
                chunk_size=chunk_size,
                compression=CompressionType.ZSTD,
                index_types=IndexType.ALL,
                repeat_channels=True,
                repeat_schemas=True,
                use_chunking=True,
                use_statistics=True,
                use_summary_offsets=True,
                enable_crcs=True,
            )
            self._writer.start(profile="", library=_library_identifier())
            self._writer.add_metadata(METADATA_NAME, meta)
            self._last_write = self._clock()
        except (OSError, WriteError) as e:
            self._abandon()
            reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            raise OutDirError(f"output directory {self.directory}: cannot write "
                              f"{MCAP_FILENAME}: {reason}") from None
        except BaseException:
            self._abandon()
            raise

    # -- RunOutput --------------------------------------------------------------------------

    def channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> McapChannel:
        self._check_open()
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"channel topic must be a non-empty string, got {topic!r}")
        if not isinstance(schema_name, str) or not schema_name:
            raise ValueError(f"schema name must be a non-empty string, got {schema_name!r}")
        data = _schema_bytes(schema)
        existing = self._channels.get(topic)
        if existing is not None:
            if existing.schema_name != schema_name or self._schemas[schema_name][1] != data:
                raise OutputConflict(
                    f"topic {topic!r} is already written with schema {existing.schema_name!r} "
                    "by another node"
                )
            return existing
        if schema_name in self._schemas:
            schema_id, known = self._schemas[schema_name]
            if known != data:
                raise ValueError(
                    f"schema {schema_name!r} registered twice with different definitions"
                )
        else:
            schema_id = self._writer.register_schema(
                name=schema_name, encoding=SchemaEncoding.JSONSchema, data=data
            )
            self._schemas[schema_name] = (schema_id, data)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
        )
        ch = McapChannel(self, channel_id, topic, schema_name)
        self._channels[topic] = ch
        return ch

    def table(self, name: str, columns: Sequence[str]) -> CsvTable:
        self._check_open()
        path = self._table_path(name)
        key = str(path)
        if key in self._tables:
            raise OutputConflict(f"table {name!r} is already written by another node")
        if not columns:
            raise ValueError(f"table {name!r} needs at least one column")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            table = CsvTable(path, columns)
        except OSError as e:
            raise WriteError(f"cannot create the table {path}: {e.strerror or e}") from None
        self._tables[key] = table
        return table

    def attachment(self, name: str, data: bytes, time: float, media_type: str) -> None:
        """Embed ``data`` as the MCAP attachment ``name`` (log time: simulated ``time``),
        written at once, outside the chunk in progress."""
        self._check_open()
        if not isinstance(name, str) or not name:
            raise ValueError(f"attachment name must be a non-empty string, got {name!r}")
        with interrupts_deferred():
            self._writer.add_attachment(create_time=0, log_time=time_to_ns(time), name=name,
                                        media_type=media_type, data=bytes(data))

    # -- extras -----------------------------------------------------------------------------

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write another metadata record (e.g. the run's final status)."""
        self._check_open()
        data = self._check_metadata(name, data)
        with interrupts_deferred():
            self._writer.add_metadata(name, data)

    def flush(self) -> None:
        """Write out the chunk in progress and flush the file (costs compression ratio)."""
        self._check_open()
        with interrupts_deferred():
            self._flush()

    def _flush(self) -> None:
        flush = getattr(self._writer, "flush", None)  # mcap >= 1.3
        if flush is not None:
            flush()
            self._chunk_written()

    def _chunk_written(self) -> None:
        """Every message so far is in whole chunks on disk: note it, and check that the
        directory is still there (a removed one is noticed here, at most a chunk late)."""
        self._durable_ns = self._last_ns
        self._last_write = self._clock()
        self._check_files()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the MCAP file (last chunk, indexes, summary, footer), close the tables and
        release the directory's lock. After a failed write the file is left as it was cut (its
        last complete chunk, no summary); a file whose directory vanished is finished into the
        open file and then put back whole (``WriteError`` says so)."""
        if self._closed:
            return
        self._closed = True
        with interrupts_deferred():
            try:
                if self._file.failure is None:
                    self._writer.finish()
                    self._durable_ns = self._last_ns
                self._check_files()
            finally:
                self._abandon()

    def _abandon(self) -> None:
        """Close every file and release the lock, writing nothing more."""
        try:
            file = getattr(self, "_file", None)
            if file is not None:
                file.close()
            for table in self._tables.values():
                table.close()
        finally:
            self._lock.release()

    def _check_files(self) -> None:
        """WriteError when the log or a table vanished from its directory (each is saved
        again first, then the first error is raised)."""
        first = None
        for check in [self._file.check] + [t.check for t in self._tables.values()]:
            try:
                check()
            except WriteError as e:
                first = first or e
        if first is not None:
            raise first

    def _durable(self) -> str:
        if self._durable_ns is None:
            return (f"no complete chunk of messages was written yet ({self.path} holds the "
                    "graph's metadata only)")
        return (f"{self.path} is readable up to its last complete chunk (t = "
                f"{self._durable_ns / 1e9:.6g} s; `sphgraph replay` reads it)")

    def __enter__(self) -> "McapOutput":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------

    def _add_message(self, channel: McapChannel, ns: int, data: bytes, sequence: int) -> None:
        self._check_open()
        with interrupts_deferred():
            before = self._file.tell()
            self._last_ns = ns if self._last_ns is None else max(ns, self._last_ns)
            self._writer.add_message(
                channel_id=channel.channel_id,
                log_time=ns,
                data=data,
                publish_time=ns,
                sequence=sequence,
            )
            if self._file.tell() != before:  # the writer closed a chunk: it is on disk
                self._chunk_written()
            elif (self.flush_interval is not None
                  and self._clock() - self._last_write >= self.flush_interval):
                self._flush()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"run output {self.path} is already closed")

    @staticmethod
    def _check_metadata(name: str, data: Mapping[str, str]) -> dict[str, str]:
        out: dict[str, str] = {}
        for k, v in data.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(
                    f"metadata {name!r}: keys and values must be strings, got "
                    f"{type(k).__name__} -> {type(v).__name__} for key {k!r}"
                )
            out[k] = v
        return out

    def _table_path(self, name: str) -> Path:
        if not isinstance(name, str) or not name:
            raise ValueError(f"table name must be a non-empty string, got {name!r}")
        for pure in (PurePosixPath(name), PureWindowsPath(name)):
            if pure.is_absolute() or pure.anchor or ".." in pure.parts:
                raise ValueError(f"table name {name!r} must be a relative path inside the "
                                 "run directory")
        path = self.directory / name
        if path.resolve() == self.path.resolve():
            raise ValueError(f"table name {name!r} clashes with the MCAP file")
        return path


def _make_directory(directory: Path) -> None:
    """Create ``directory`` (and its parents), or OutDirError saying why it cannot be."""
    if directory.exists() and not directory.is_dir():
        raise OutDirError(f"output directory {directory}: exists and is not a directory")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutDirError(f"output directory {directory}: cannot create it: "
                          f"{e.strerror or e}") from None
    if not os.access(directory, os.W_OK | os.X_OK):
        raise OutDirError(f"output directory {directory}: not writable (permission denied)")


# --------------------------------------------------------------------------------------------
# Null output


class _NullChannel:
    def write(self, time: float, message: dict[str, Any]) -> None:
        pass


class _NullTable:
    def append(self, row: Sequence[float]) -> None:
        pass


class NullOutput:
    """A RunOutput that discards everything (used when no ``--out`` is given)."""

    closed = False

    def channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> _NullChannel:
        return _NullChannel()

    def table(self, name: str, columns: Sequence[str]) -> _NullTable:
        return _NullTable()

    def attachment(self, name: str, data: bytes, time: float, media_type: str) -> None:
        pass

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> "NullOutput":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        pass
