"""The process's log output, which must never hold the control loop (issue 21, row
``input_timeout_s = 1e-6``: a warning per cycle into a full stderr pipe blocked the loop,
and SIGTERM with it).

- :class:`RateLimit`: each message template passes ``burst`` times per ``window_s``; the
  first one after a quiet spell says how many were suppressed.
- :class:`DroppingQueueHandler`: the loop thread only formats and enqueues (bounded queue;
  full = dropped and counted, never a wait).
- :class:`NonBlockingFdHandler`: a side thread writes to the file descriptor, waiting at
  most ``write_timeout_s`` for it to take a line; a reader that does not read loses lines
  (counted), never the loop, the signals or the exit.
"""

from __future__ import annotations

import logging
import os
import queue
import select
import threading
import time

WRITE_CHUNK_BYTES = 4000       # below PIPE_BUF (4096): a pipe reported writable takes a chunk whole
MAX_LINE_BYTES = 16000         # a longer log line (a huge traceback) is cut


class RateLimit(logging.Filter):
    """Pass each (logger, level, template) ``burst`` times per ``window_s`` seconds."""

    def __init__(self, burst: int = 5, window_s: float = 10.0, clock=time.monotonic):
        super().__init__()
        self.burst, self.window_s, self.clock = burst, window_s, clock
        self._seen: dict[tuple, list] = {}        # key -> [window start, passed, suppressed]
        self.suppressed = 0                       # since start

    def filter(self, record: logging.LogRecord) -> bool:
        now = self.clock()
        key = (record.name, record.levelno, record.msg if isinstance(record.msg, str) else type(record.msg))
        entry = self._seen.get(key)
        if entry is None or now - entry[0] >= self.window_s:
            before = entry[2] if entry is not None else 0
            self._seen[key] = entry = [now, 0, 0]
            if before:
                record.msg, record.args = (f"{record.getMessage()} ({before} similar messages suppressed "
                                           f"in the last {self.window_s:g} s)"), None
        if entry[1] >= self.burst:
            entry[2] += 1
            self.suppressed += 1
            return False
        entry[1] += 1
        if len(self._seen) > 1000:               # bounded: forget the oldest templates
            for k in sorted(self._seen, key=lambda k: self._seen[k][0])[:500]:
                del self._seen[k]
        return True


class DroppingQueueHandler(logging.Handler):
    """Formats in the caller's thread and enqueues without waiting; a full queue drops."""

    def __init__(self, q: queue.Queue):
        super().__init__()
        self.queue = q
        self.dropped = 0

    def emit(self, record: logging.LogRecord) -> None:
        try:
            line = self.format(record)
        except Exception:                         # a bad format string: say so, do not raise in the loop
            line = f"pathtrackd ERROR unformattable log record: {record.msg!r}"
        try:
            self.queue.put_nowait(line)
        except queue.Full:
            self.dropped += 1


class NonBlockingFdHandler:
    """Writes queued lines to ``fd``, waiting at most ``write_timeout_s`` per line. Given a
    stream without a file descriptor (a test's captured stderr), writes to the stream."""

    def __init__(self, fd, write_timeout_s: float = 0.05):
        self.stream = None
        if not isinstance(fd, int):
            fd, self.stream = file_descriptor(fd), fd
        self.fd, self.write_timeout_s = fd, write_timeout_s
        self.dropped = 0

    def write(self, line: str) -> bool:
        if self.fd is None:
            self.stream.write(line + "\n")
            self.stream.flush()
            return True
        data = (line.encode("utf-8", "replace")[:MAX_LINE_BYTES - 1]) + b"\n"
        ok = write_within(self.fd, data, self.write_timeout_s)
        if not ok:
            self.dropped += 1
        return ok


def file_descriptor(stream) -> int | None:
    """The stream's file descriptor, None if it has none (an in-memory stream)."""
    try:
        return stream.fileno()
    except (AttributeError, OSError, ValueError):      # io.UnsupportedOperation is an OSError
        return None


def say(stream, line: str, timeout_s: float = 1.0) -> None:
    """One line to ``stream`` (stdout, stderr), given up after ``timeout_s`` if nobody reads
    the pipe behind it."""
    stream.flush()
    fd = file_descriptor(stream)
    if fd is None:
        stream.write(line + "\n")
        stream.flush()
        return
    write_within(fd, (line + "\n").encode(), timeout_s)


def write_within(fd: int, data: bytes, timeout_s: float) -> bool:
    """Write ``data`` to ``fd`` if it becomes writable within ``timeout_s``; False if not (or on
    an error such as a closed reader). A pipe reported writable has PIPE_BUF bytes free, so a
    chunk up to that size is written whole without blocking."""
    deadline = time.monotonic() + timeout_s
    view = memoryview(data)
    while view:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        try:
            _, writable, _ = select.select([], [fd], [], remaining)
            if not writable:
                return False
            n = os.write(fd, view[:WRITE_CHUNK_BYTES])
        except (OSError, ValueError):
            return False
        view = view[n:]
    return True


class LogPipeline:
    """Root logging through a bounded queue to a writer thread (:func:`start`)."""

    def __init__(self, fd, level: int, fmt: str, queue_size: int = 1000, burst: int = 5,
                 window_s: float = 10.0):
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.handler = DroppingQueueHandler(self.queue)
        self.handler.setFormatter(logging.Formatter(fmt))
        self.limit = RateLimit(burst, window_s)
        self.handler.addFilter(self.limit)
        self.writer = NonBlockingFdHandler(fd)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, name="pathtrackd-log", daemon=True)
        self.level = level

    def start(self) -> "LogPipeline":
        root = logging.getLogger()
        self._before = (list(root.handlers), root.level)
        for h in self._before[0]:
            root.removeHandler(h)
        root.addHandler(self.handler)
        root.setLevel(self.level)
        self._thread.start()
        return self

    def _drain(self) -> None:
        while True:
            try:
                line = self.queue.get(timeout=0.1)
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            self.writer.write(line)

    def stop(self, timeout_s: float = 1.0) -> None:
        """Write what is queued for at most ``timeout_s`` (the thread is a daemon, never joined
        longer), and give the root logger back its handlers and level of before :meth:`start`."""
        self._stop.set()
        self._thread.join(timeout_s)
        root = logging.getLogger()
        root.removeHandler(self.handler)
        handlers, level = getattr(self, "_before", ([], root.level))
        for h in handlers:
            root.addHandler(h)
        root.setLevel(level)

    def counts(self) -> dict[str, int]:
        """Log lines lost since start: ``queue_full`` (the writer fell behind), ``not_written``
        (the reader did not take them), ``rate_limited``."""
        return {"queue_full": self.handler.dropped, "not_written": self.writer.dropped,
                "rate_limited": self.limit.suppressed}


def start(fd, level: int = logging.INFO, fmt: str = "pathtrackd %(levelname)s %(message)s") -> LogPipeline:
    """Route the root logger through a :class:`LogPipeline` writing to ``fd`` (or a stream)."""
    return LogPipeline(fd, level, fmt).start()
