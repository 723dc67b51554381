"""The recording's writer: an MCAP file written on a thread of its own, fed through two queues.

- Control and state messages go through `control()`: a `collections.deque` append, O(1), no lock
  taken, nothing waited on, so the control loop's thread can call it every step. They are never
  dropped: the deque is unbounded, and only when it holds more than `record.control_queue` items
  (the writer has fallen minutes behind: it is broken, not slow) does the recording stop with an
  error, the rig going on.
- Images go through `image()`: a bounded queue; when it is full the image is dropped and counted
  per stream (`status()["dropped"]`, and the file's `/health/recorder` messages).

Raw samples are queued; turning them into messages (JSON, PNG/JPEG) is the writer thread's work
(`convert`), which holds back while a control cycle is in progress (`quiet`, the loop's
`wait_clear`), as the OCT engine's threads do.

Crash-safe: every `record.flush_period_s` the chunk in progress is closed and written and the file
flushed to the OS (`mcap.Writer.flush`), so a `kill -9` loses at most that much; what is on disk
is a valid MCAP data section without its summary, which reader.py reads and `recover()` rewrites
whole. Not fsync'd while running (a kill -9 leaves the page cache to the OS; a power cut is
another matter): fsync at close.

The writer's own failure (no permission, a full disk: any OSError of the stream) ends the
recording, not the session: `error` says why, further messages are ignored, and the recorder
reports it in the device health and the status.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from octbot.clock import enter_realtime
from octbot.config import RecordConfig
from octbot.record.schema import PROFILE, SCHEMA_VERSION, TOPICS, Topic, encode, time_ns

log = logging.getLogger("octbot.record")

# (topic, t_s, message): what `convert` makes of a queued sample
Message = tuple[str, float, dict[str, Any]]
Converter = Callable[[Any], Iterable[Message]]
# With `daemon.realtime`, the writer's thread runs under SCHED_FIFO too, below the daemon's other
# threads (40): it takes the GIL for every message it builds, and at the normal priority the OCT
# engine's process preempted it while it held the GIL, which the loop's thread then waited for
# (measured, 60 s: 199 missed cycles and a stale-feedback fault, against 17 without recording).
RECORDER_PRIORITY = 30
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


class CountingStream:
    """The stream the mcap writer writes to, counting bytes: the lowest boundary, where a test
    puts a disk that fills up."""

    def __init__(self, raw: IO[bytes]) -> None:
        self.raw = raw
        self.bytes = 0

    def write(self, data: bytes) -> int:
        n = self.raw.write(data)
        self.bytes += len(data)
        return n if n is not None else len(data)

    def tell(self) -> int:
        return self.bytes

    def flush(self) -> None:
        self.raw.flush()

    def fsync(self) -> None:
        fileno = getattr(self.raw, "fileno", None)
        if fileno is not None:
            os.fsync(fileno())

    def close(self) -> None:
        self.raw.close()


def open_file(path: Path) -> IO[bytes]:
    return open(path, "xb")  # a session never overwrites another's file


class RecordWriter:
    def __init__(
        self,
        path: Path,
        cfg: RecordConfig,
        convert: Converter,
        metadata: dict[str, str],
        extra_topics: Iterable[Topic] = (),
        opener: Callable[[Path], IO[bytes]] = open_file,
        quiet: Callable[[], None] = lambda: None,
        realtime: bool = False,
    ) -> None:
        self.path = path
        self.realtime = realtime
        self.realtime_status = "off"
        self.cfg = cfg
        self.convert = convert
        self.metadata = metadata
        self.topics = {**TOPICS, **{t.name: t for t in extra_topics}}
        self.opener = opener
        self.quiet = quiet
        self._control: deque[Any] = deque()
        self._images: queue.Queue[tuple[str, Any]] = queue.Queue(cfg.image_queue)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stream: CountingStream | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self.accepting = False
        self.messages = 0
        self.dropped: Counter[str] = Counter()
        self.per_topic: Counter[str] = Counter()
        self.error: str | None = None
        self.finished = False
        self.last_flush_s = 0.0  # time.monotonic()

    # ------------------------------------------------------------------ producers (any thread)
    def control(self, item: Any) -> None:
        """Queue a control/state sample: never blocks, never drops (see the module's note)."""
        if self.accepting:
            self._control.append(item)

    def image(self, stream: str, item: Any) -> bool:
        """Queue an image sample of `stream`; False (and counted) when the queue is full."""
        if not self.accepting:
            return False
        try:
            self._images.put_nowait((stream, item))
        except queue.Full:
            self.dropped[stream] += 1
            return False
        return True

    # ------------------------------------------------------------------------------- life
    def start(self, first: Iterable[Message] = ()) -> None:
        """Open the file, declare every schema and channel up front, write `first` (the config)
        and flush, then start the thread. An OSError here (no permission, no such folder) is
        raised: the caller says so and the session goes on without a recording."""
        raw = self.opener(self.path)
        self._stream = CountingStream(raw)
        w = Writer(self._stream, chunk_size=self.cfg.chunk_bytes,
                   compression=_COMPRESSION[self.cfg.compression])
        w.start(profile=PROFILE, library=f"octbot record v{SCHEMA_VERSION}")
        w.add_metadata("octbot", {"schema_version": str(SCHEMA_VERSION), **self.metadata})
        schema_ids: dict[str, int] = {}
        for topic in self.topics.values():
            if topic.schema not in schema_ids:
                schema_ids[topic.schema] = w.register_schema(
                    topic.schema, "jsonschema", encode(topic.json_schema))
            self._channels[topic.name] = w.register_channel(
                topic.name, "json", schema_ids[topic.schema],
                {"octbot.schema_version": str(SCHEMA_VERSION), "octbot.group": topic.group})
        self._writer = w
        for msg in first:
            self._add(msg)
        w.flush()
        self.last_flush_s = time.monotonic()
        self.accepting = True
        self._thread = threading.Thread(target=self._run, name="octbot-recorder", daemon=True)
        self._thread.start()

    def stop(self, wait: bool = True, timeout_s: float = 10.0) -> None:
        """Write what is queued, the summary, fsync and close (from any thread but its own);
        `wait` False: the thread does it on its own (the console's Record toggle: the event
        loop's thread must not wait for an fsync)."""
        self.accepting = False
        self._stop.set()
        self._wake.set()
        if wait and self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def bytes(self) -> int:
        return 0 if self._stream is None else self._stream.bytes

    @property
    def backlog(self) -> int:
        return len(self._control) + self._images.qsize()

    def status(self) -> dict[str, Any]:
        return {"path": str(self.path), "messages": self.messages, "bytes": self.bytes,
                "dropped": dict(self.dropped), "backlog": self.backlog, "error": self.error,
                "recording": self.accepting}

    # --------------------------------------------------------------------- the writer thread
    def _add(self, msg: Message) -> None:
        topic, t_s, body = msg
        assert self._writer is not None
        ns = time_ns(t_s)
        self._writer.add_message(self._channels[topic], ns, encode(body), ns,
                                 sequence=self.messages)
        self.messages += 1
        self.per_topic[topic] += 1

    def _drain(self) -> None:
        period = self.cfg.flush_period_s
        if len(self._control) > self.cfg.control_queue:
            raise RuntimeError(
                f"the writer is {len(self._control)} control messages behind "
                f"(record.control_queue = {self.cfg.control_queue}): recording stopped")
        while self._control or not self._images.empty():
            self.quiet()
            for _ in range(min(len(self._control), 256)):
                for msg in self.convert(self._control.popleft()):
                    self._add(msg)
            for _ in range(8):
                try:
                    _stream, item = self._images.get_nowait()
                except queue.Empty:
                    break
                for msg in self.convert(item):
                    self._add(msg)
            if time.monotonic() - self.last_flush_s >= period:
                self._flush()

    def _flush(self) -> None:
        assert self._writer is not None
        self._writer.flush()
        self.last_flush_s = time.monotonic()

    def _run(self) -> None:
        period = self.cfg.flush_period_s
        if self.realtime:
            self.realtime_status = enter_realtime(RECORDER_PRIORITY)
        try:
            while not self._stop.is_set():
                self._wake.wait(min(0.05, period / 4))
                self._wake.clear()
                self._drain()
                if time.monotonic() - self.last_flush_s >= period:
                    self._flush()
            self._drain()
            assert self._writer is not None and self._stream is not None
            self._writer.finish()
            self._stream.flush()
            self._stream.fsync()
            self._stream.close()
            self.finished = True
        except Exception as exc:  # OSError (full disk, I/O error), or a converter's bug
            self._fail(exc)

    def _fail(self, exc: Exception) -> None:
        self.accepting = False
        self.error = f"{type(exc).__name__}: {exc}"
        log.error("recording %s failed: %s; the session goes on unrecorded", self.path,
                  self.error)
        self._control.clear()
        if self._stream is not None:
            try:
                self._stream.close()
            except Exception:  # the stream that failed may fail again on close
                log.debug("closing the failed recording raised too", exc_info=True)
