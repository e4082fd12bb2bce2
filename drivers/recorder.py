"""Recording a drive to MCAP files, off the loop's thread and out of its process.

The loop adds records to a batch and, once per cycle, writes the pickled batch to a
non-blocking pipe (:meth:`McapRecorder.flush`, tens of microseconds, never a wait); a
writer process encodes them as JSON and writes one MCAP file per drive, rotated by size
and age. (A writer thread measured twice the cycle's p99: its encoding held the
interpreter's lock against the loop.) When the writer falls behind, the pipe and a
bounded buffer fill and new records are dropped and counted; a full disk (any OSError
while writing) stops the writing, counted: neither ever stalls the loop. Each file starts with the version,
the config and the DBC as metadata and attachments, so a recording explains itself.

Topics (JSON, each with a JSON Schema):
- ``/cycle``: what the control core got and gave each cycle: the chassis state, the
  action (``control``, ``observe`` or ``none``), an engagement, the path taken, the
  command and the estimates (what ``pathtrackd replay`` re-runs, bit for bit);
- ``/can/rx``, ``/can/tx``: every raw frame in and out (one message per cycle), with the
  interface's timestamp;
- ``/path``: each path the loop took (seq, points; ``same_as`` an earlier seq when only the
  seq changed);
- ``/telemetry``: the telemetry records (schema from their model);
- ``/mode``: the mode transitions with their reasons.

Needs the ``record`` extra (``mcap``); the daemon says so at start when it is missing.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import pickle
import sys
import time
from pathlib import Path

log = logging.getLogger("pathtrackd")

CHUNK_BYTES = 256 * 1024      # MCAP chunk (zstd): what a crash or a full disk can lose at most
PIPE_BYTES = 1024 * 1024      # the pipe to the writer process (Linux default: 64 KiB)

SCHEMAS = {
    "/cycle": {"type": "object", "required": ["cycle", "t", "action"], "properties": {
        "cycle": {"type": "integer"}, "t": {"type": "number", "description": "loop clock (s)"},
        "action": {"enum": ["control", "observe", "none"]}, "measured": {"type": "boolean"},
        "engage": {"type": "boolean"}, "path_seq": {"type": ["integer", "null"]},
        "state": {"type": ["object", "null"], "description": "ChassisState fields (SI units)"},
        "command_rad": {"type": "number", "description": "steering-wheel angle sent"},
        "request": {"type": "boolean"}, "mass_kg": {"type": "number"}, "mass_variance_kg2": {"type": "number"},
        "mode": {"type": "string"}}},
    "/can/rx": {"type": "object", "description": "the frames read in one cycle: [id, data (hex), t_bus (s, the "
                                                 "interface's timestamp)] each",
                "properties": {"frames": {"type": "array", "items": {"type": "array"}}}},
    "/can/tx": {"type": "object", "description": "the frames written in one cycle: [id, data (hex), 0] each",
                "properties": {"frames": {"type": "array", "items": {"type": "array"}}}},
    "/path": {"type": "object", "required": ["seq"], "properties": {
        "seq": {"type": "integer"}, "same_as": {"type": "integer", "description": "the same points as this seq"},
        "x": {"type": "array"}, "y": {"type": "array"}, "heading": {"type": "array", "description": "unwrapped"},
        "curvature": {"type": "array"}}},
    "/mode": {"type": "object", "properties": {"mode": {"type": "string"}, "reason": {"type": "string"}}},
}


class RecorderUnavailable(RuntimeError):
    """Recording was asked for and cannot be done (the mcap package is missing)."""


def check_available() -> None:
    try:
        import mcap.writer  # noqa: F401
    except ImportError:
        raise RecorderUnavailable("recording needs the mcap package: pip install 'pathtrackd[record]'") from None


class McapRecorder:
    """Writes records to ``directory/<prefix>-<n>.mcap`` in a writer process.

    The loop's side is :meth:`record` (append to this cycle's batch) and :meth:`flush`, once
    per cycle: the batch is pickled (bytes and numpy arrays as they are) and written to a
    non-blocking pipe, and whatever the pipe does not take waits in a bounded buffer for
    the next cycle. No thread of this process touches the records, so nothing holds the
    interpreter's lock against the loop; the JSON encoding, the compression and the writes
    happen in the writer process. When the writer falls behind, the pipe and then the
    buffer fill, and new batches are dropped and counted, never waited for.
    """

    def __init__(self, directory: str | Path, metadata: dict[str, str] | None = None,
                 attachments: dict[str, bytes] | None = None, max_bytes: int = 256 * 1024 * 1024,
                 max_seconds: float = 600.0, max_pending_bytes: int = 8 * 1024 * 1024,
                 extra_schemas: dict | None = None, prefix: str | None = None):
        check_available()
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.dropped = 0             # records dropped because the writer fell behind
        self.errors = 0              # records lost to a write error (a full disk): known at close
        self.written = 0             # records the writer wrote: known at close
        self.files: list[Path] = []
        self._batch: list = []
        self._pending = bytearray()
        self._max_pending = int(max_pending_bytes)
        ctx = multiprocessing.get_context("spawn")
        # multiprocessing's pipe, for its hand-over of the read end to a spawned child; both
        # ends are used as raw descriptors with this module's own framing
        reader, self._writer_end = ctx.Pipe(duplex=False)
        self._fd = self._writer_end.fileno()
        try:                                             # a larger pipe rides out the writer's pauses
            import fcntl
            fcntl.fcntl(self._fd, 1031, PIPE_BYTES)       # F_SETPIPE_SZ (Linux)
        except (ImportError, OSError):
            pass
        os.set_blocking(self._fd, False)
        self._result, child_result = ctx.Pipe(duplex=False)
        settings = {"directory": str(self.directory), "metadata": dict(metadata or {}),
                    "attachments": dict(attachments or {}), "max_bytes": int(max_bytes),
                    "max_seconds": float(max_seconds), "schemas": {**SCHEMAS, **(extra_schemas or {})},
                    "prefix": prefix or time.strftime("pathtrackd-%Y%m%d-%H%M%S")}
        self._proc = ctx.Process(target=_writer_main, args=(reader, child_result, settings),
                                 name="pathtrackd-recorder", daemon=True)
        self._proc.start()
        reader.close()
        child_result.close()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    # ------------------------------------------------------------ the loop's side
    def record(self, topic: str, t_ns: int, payload) -> None:
        """Add one record to this cycle's batch: a dict of JSON types, bytes (written as hex),
        tuples and numpy arrays (written as lists)."""
        self._batch.append((topic, t_ns, payload))

    def flush(self) -> None:
        """Hand this cycle's batch to the writer without waiting (once per cycle)."""
        batch, self._batch = self._batch, []
        if batch:
            blob = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
            if len(self._pending) + len(blob) + 4 > self._max_pending:
                self.dropped += len(batch)
            else:
                self._pending += len(blob).to_bytes(4, "little")
                self._pending += blob
        if self._pending:
            try:
                n = os.write(self._fd, self._pending)
                del self._pending[:n]
            except BlockingIOError:
                pass
            except OSError:                      # the writer is gone: what was to come is lost
                self.errors += len(batch)
                self._pending.clear()

    def close(self, timeout: float = 10.0) -> None:
        """Write what is left, finish the file, end the writer; then ``written``, ``errors``
        and ``files`` are known."""
        self.flush()
        end = time.monotonic() + timeout
        self._pending += (0).to_bytes(4, "little")          # length 0: the end
        while self._pending and time.monotonic() < end:
            try:
                del self._pending[:os.write(self._fd, self._pending)]
            except BlockingIOError:
                time.sleep(0.01)
            except OSError:
                break
        self._writer_end.close()
        try:
            if self._result.poll(max(0.0, end - time.monotonic())):
                stats = self._result.recv()
                self.written, self.errors = stats["written"], self.errors + stats["errors"]
                self.files = [Path(f) for f in stats["files"]]
        except (EOFError, OSError):
            self.errors += 1
        self._proc.join(max(0.1, end - time.monotonic()))
        if self._proc.is_alive():
            self._proc.kill()
        self._result.close()


# ---------------------------------------------------------------- the writer process
def _json_default(value):
    if isinstance(value, (bytes, bytearray)):
        return bytes(value).hex()
    tolist = getattr(value, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"cannot record a {type(value).__name__}")


def _read_exactly(fd: int, n: int) -> bytes | None:
    out = bytearray()
    while len(out) < n:
        chunk = os.read(fd, n - len(out))
        if not chunk:
            return None
        out += chunk
    return bytes(out)


def _writer_main(reader, result, settings: dict) -> None:
    """The writer process: length-prefixed pickled batches from the pipe into MCAP files,
    rotated by size and age; at the end its counts go back on ``result``."""
    import signal

    from .path_worker import _leave_the_loop_alone
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C reaches the process group: the daemon decides
    _leave_the_loop_alone()
    read_fd = reader.fileno()
    os.set_blocking(read_fd, True)
    w = _Writer(settings)
    while True:
        head = _read_exactly(read_fd, 4)
        if head is None:
            break
        n = int.from_bytes(head, "little")
        if n == 0:
            break
        blob = _read_exactly(read_fd, n)
        if blob is None:
            break
        for topic, t_ns, payload in pickle.loads(blob):
            w.write(topic, t_ns, payload)
    w.finish()
    try:
        result.send({"written": w.written, "errors": w.errors, "files": [str(f) for f in w.files]})
    except OSError:
        pass


class _Writer:
    def __init__(self, settings: dict):
        self.s = settings
        self.fh = self.w = None
        self.channels: dict = {}
        self.opened = 0.0
        self.seq = 0
        self.failed = False
        self.written = self.errors = 0
        self.files: list[Path] = []

    def _open(self) -> None:
        from mcap.writer import Writer
        s = self.s
        path = Path(s["directory"]) / f"{s['prefix']}-{len(self.files):03d}.mcap"
        self.fh = open(path, "wb")
        self.w = Writer(self.fh, chunk_size=CHUNK_BYTES)
        self.w.start(profile="", library="pathtrackd")
        self.w.add_metadata("pathtrackd", s["metadata"])
        now = time.time_ns()
        for name, data in s["attachments"].items():
            self.w.add_attachment(create_time=now, log_time=now, name=name, media_type="text/plain", data=data)
        self.channels = {}
        for topic, schema in s["schemas"].items():
            sid = self.w.register_schema(name=topic.strip("/").replace("/", "."), encoding="jsonschema",
                                         data=json.dumps(schema).encode())
            self.channels[topic] = self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self.files.append(path)
        self.opened = time.monotonic()

    def write(self, topic: str, t_ns: int, payload) -> None:
        if self.failed:
            self.errors += 1
            return
        try:
            if self.w is None or self.fh.tell() > self.s["max_bytes"] or \
                    time.monotonic() - self.opened > self.s["max_seconds"]:
                self._finish_file()
                self._open()
            self.w.add_message(channel_id=self.channels[topic], log_time=t_ns, publish_time=t_ns, sequence=self.seq,
                               data=json.dumps(payload, separators=(",", ":"), default=_json_default).encode())
            self.seq += 1
            self.written += 1
        except OSError as err:                 # a full disk: count, stop writing
            self.errors += 1
            self.failed = True
            print(f"pathtrackd recorder: recording stopped: {err} ({self.written} records written)",
                  file=sys.stderr, flush=True)

    def _finish_file(self) -> None:
        if self.w is not None:
            self.w.finish()
            self.fh.close()
            self.w = self.fh = None

    def finish(self) -> None:
        if self.failed:
            return
        try:
            self._finish_file()
        except OSError as err:                 # the last chunk did not reach the disk
            self.errors += 1
            print(f"pathtrackd recorder: cannot finish {self.files[-1]}: {err}", file=sys.stderr, flush=True)


def read_records(path: str | Path, topics: tuple[str, ...] | None = None):
    """``(topic, log_time_ns, record)`` of an MCAP file written by :class:`McapRecorder`."""
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None):
            yield channel.topic, message.log_time, json.loads(message.data)


def recording_metadata(path: str | Path) -> dict[str, str]:
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for m in reader.iter_metadata():
            if m.name == "pathtrackd":
                return dict(m.metadata)
    return {}

