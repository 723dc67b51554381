"""Reading a recording back: whole, or cut short by a crash.

A file the daemon closed has its summary (the chunk indexes, statistics) at its end. A file cut
short (kill -9, a power cut, a full disk) has none: its data section is read record by record from
the start (`mcap`'s stream reader) up to the last complete record, and a truncated last chunk is
left out — with `record.flush_period_s` = 0.5 s, what is lost is at most the last half second.

Recovering the summary: `recover(src, dst)` (`octbot replay FILE --recover OUT`) writes every
readable message into a new, complete file (summary and indexes included), which Foxglove and
`mcap info` then open like any other (`mcap recover` of the mcap CLI does the same).

Every file says its schema version (metadata `octbot` → `schema_version`); one of another version
gets `SchemaVersionError` with a clear message, or a migration (`MIGRATIONS`) where one exists.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from octbot.record.schema import PROFILE, SCHEMA_VERSION, decode


class RecordingError(ValueError):
    """A file that is not an octbot recording, or cannot be read."""


class SchemaVersionError(RecordingError):
    pass


# version → a function taking (topic, message) of that version and returning the next version's
# (topic, message), or None to drop it. Version 1 is the first: nothing to migrate yet.
MIGRATIONS: dict[int, Callable[[str, dict[str, Any]], tuple[str, dict[str, Any]] | None]] = {}


@dataclass
class Recorded:
    topic: str
    log_time_ns: int
    message: dict[str, Any]

    @property
    def t_s(self) -> float:
        return self.log_time_ns * 1e-9


@dataclass
class Recording:
    """A recording read in file order (the order the writer wrote)."""

    path: Path
    schema_version: int
    metadata: dict[str, dict[str, str]]
    messages: list[Recorded] = field(default_factory=list)
    truncated: bool = False  # the file ended before its summary (a crash)
    channels: dict[int, Channel] = field(default_factory=dict)

    def topic(self, name: str) -> list[Recorded]:
        return [m for m in self.messages if m.topic == name]

    @property
    def config(self) -> dict[str, Any]:
        return json.loads(self.metadata["octbot"]["config"])

    @property
    def span_s(self) -> float:
        if not self.messages:
            return 0.0
        ts = [m.log_time_ns for m in self.messages]
        return (max(ts) - min(ts)) * 1e-9


def _records(path: Path) -> Iterator[Any]:
    """The file's records in order, chunks opened; ends quietly at a truncation (the part of a
    record cut off), raising nothing for it: the caller learns of it from `truncated`."""
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    try:
                        yield from breakup_chunk(rec, validate_crc=True)
                    except (McapError, ValueError, struct.error, EOFError):
                        return  # a damaged chunk: what follows cannot be trusted either
                else:
                    yield rec
        except (McapError, struct.error, EOFError, ValueError) as exc:
            raise _Truncated from exc


class _Truncated(Exception):
    pass


def read(path: str | Path, topics: set[str] | None = None) -> Recording:
    """Read a recording (decoded messages, in file order), a truncated one too."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(8)
    except OSError as exc:
        raise RecordingError(f"{path}: {exc.strerror or exc}") from exc
    if magic != b"\x89MCAP0\r\n":
        raise RecordingError(f"{path} is not an MCAP file")
    metadata: dict[str, dict[str, str]] = {}
    channels: dict[int, Channel] = {}
    raw: list[tuple[str, int, bytes]] = []
    truncated = True
    try:
        for rec in _records(path):
            if isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is not None and (topics is None or ch.topic in topics):
                    raw.append((ch.topic, rec.log_time, rec.data))
            elif type(rec).__name__ == "Footer":
                truncated = False
            elif isinstance(rec, Schema):
                pass
    except _Truncated:
        truncated = True
    if "octbot" not in metadata:
        raise RecordingError(f"{path} is an MCAP file but not an octbot recording "
                             "(no 'octbot' metadata)")
    version = _version(path, metadata["octbot"])
    out = Recording(path, version, metadata, truncated=truncated, channels=channels)
    migrate = _migration(version)
    for topic, t_ns, data in raw:
        msg: Any = (topic, decode(data))
        if migrate is not None:
            msg = migrate(*msg)
            if msg is None:
                continue
        out.messages.append(Recorded(msg[0], t_ns, msg[1]))
    return out


def _version(path: Path, meta: dict[str, str]) -> int:
    try:
        version = int(meta["schema_version"])
    except (KeyError, ValueError):
        raise SchemaVersionError(f"{path}: no readable schema version in its metadata") from None
    if version > SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{path} was recorded with schema version {version}, newer than this octbot's "
            f"{SCHEMA_VERSION}: read it with a newer octbot")
    if version < SCHEMA_VERSION and _migration(version) is None:
        raise SchemaVersionError(
            f"{path} was recorded with schema version {version}; this octbot reads version "
            f"{SCHEMA_VERSION} and has no migration from {version}")
    return version


def _migration(version: int) -> Callable[[str, dict[str, Any]], Any] | None:
    if version == SCHEMA_VERSION:
        return None
    steps = []
    for v in range(version, SCHEMA_VERSION):
        if v not in MIGRATIONS:
            return None
        steps.append(MIGRATIONS[v])

    def chain(topic: str, msg: dict[str, Any]) -> Any:
        cur: Any = (topic, msg)
        for step in steps:
            cur = step(*cur)
            if cur is None:
                return None
        return cur

    return chain


def recover(src: str | Path, dst: str | Path) -> int:
    """Rewrite what is readable of `src` (a truncated file) into a complete file `dst`, summary
    and indexes included; returns the number of messages kept."""
    schemas: dict[int, Schema] = {}
    ids: dict[int, int] = {}
    n = 0
    with open(dst, "xb") as f:
        w = Writer(f)
        w.start(profile=PROFILE, library="octbot recover")
        schema_ids: dict[int, int] = {}
        try:
            for rec in _records(Path(src)):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Channel):
                    sid = 0
                    if rec.schema_id in schemas:
                        if rec.schema_id not in schema_ids:
                            s = schemas[rec.schema_id]
                            schema_ids[rec.schema_id] = w.register_schema(s.name, s.encoding,
                                                                          s.data)
                        sid = schema_ids[rec.schema_id]
                    ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sid,
                                                     dict(rec.metadata))
                elif isinstance(rec, Message) and rec.channel_id in ids:
                    w.add_message(ids[rec.channel_id], rec.log_time, rec.data,
                                  rec.publish_time, rec.sequence)
                    n += 1
        except _Truncated:
            pass
        w.finish()
    return n
