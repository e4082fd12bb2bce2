"""Recording a drive to MCAP files, off the loop's thread.

The loop hands records to :meth:`McapRecorder.record` (a ``put_nowait`` on a bounded
queue: microseconds, never a wait); a writer thread encodes them as JSON and writes one
MCAP file per drive, rotated by size and age. When the queue is full, or the disk is
(any OSError while writing), records are dropped and counted (``dropped``, ``errors``),
never waited for: a full disk never stalls the loop. Each file starts with the version,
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
import os
import queue
import threading
import time
from pathlib import Path

log = logging.getLogger("pathtrackd")

WRITE_PERIOD_S = 0.1          # the writer wakes this often and writes what has come
CHUNK_BYTES = 256 * 1024      # MCAP chunk (zstd): what a crash or a full disk can lose at most

SCHEMAS = {
    "/cycle": {"type": "object", "required": ["cycle", "t", "action"], "properties": {
        "cycle": {"type": "integer"}, "t": {"type": "number", "description": "loop clock (s)"},
        "action": {"enum": ["control", "observe", "none"]}, "measured": {"type": "boolean"},
        "engage": {"type": "boolean"}, "path_seq": {"type": ["integer", "null"]},
        "state": {"type": ["object", "null"], "description": "ChassisState fields (SI units)"},
        "command_rad": {"type": "number", "description": "steering-wheel angle sent"},
        "request": {"type": "boolean"}, "mass_kg": {"type": "number"}, "mass_variance_kg2": {"type": "number"},
        "mode": {"type": "string"}}},
    "/can/rx": {"type": "object", "description": "the frames read in one cycle", "properties": {"frames": {
        "type": "array", "items": {"type": "object", "properties": {
            "id": {"type": "integer"}, "data": {"type": "string", "description": "hex"},
            "t_bus": {"type": "number", "description": "the interface's timestamp (s)"}}}}}},
    "/can/tx": {"type": "object", "description": "the frames written in one cycle", "properties": {"frames": {
        "type": "array", "items": {"type": "object", "properties": {
            "id": {"type": "integer"}, "data": {"type": "string", "description": "hex"}}}}}},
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
    """Writes records to ``directory/pathtrackd-<time>-<n>.mcap`` from a writer thread."""

    def __init__(self, directory: str | Path, metadata: dict[str, str] | None = None,
                 attachments: dict[str, bytes] | None = None, max_bytes: int = 256 * 1024 * 1024,
                 max_seconds: float = 600.0, queue_size: int = 20000, extra_schemas: dict | None = None):
        check_available()
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.metadata = dict(metadata or {})
        self.attachments = dict(attachments or {})
        self.max_bytes, self.max_seconds = int(max_bytes), float(max_seconds)
        self.schemas = {**SCHEMAS, **(extra_schemas or {})}
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self.dropped = 0             # records refused because the queue was full
        self.errors = 0              # records lost to a write error (a full disk)
        self.written = 0
        self.files: list[Path] = []
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ the loop's side
    def record(self, topic: str, t_ns: int, payload) -> None:
        """Queue one record (``payload`` a dict or a callable giving one, run on the writer
        thread); drop and count it when the queue is full."""
        try:
            self._q.put_nowait((topic, t_ns, payload))
        except queue.Full:
            self.dropped += 1

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued, finish the file, stop the thread."""
        try:
            self._q.put((None, 0, None), timeout=timeout)
        except queue.Full:
            pass
        self._thread.join(timeout)

    # ------------------------------------------------------------ the writer thread
    def _open(self):
        from mcap.writer import Writer
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = self.directory / f"pathtrackd-{stamp}-{len(self.files):03d}.mcap"
        fh = open(path, "wb")
        w = Writer(fh, chunk_size=CHUNK_BYTES)
        w.start(profile="", library="pathtrackd")
        w.add_metadata("pathtrackd", self.metadata)
        now = time.time_ns()
        for name, data in self.attachments.items():
            w.add_attachment(create_time=now, log_time=now, name=name, media_type="text/plain", data=data)
        channels = {}
        for topic, schema in self.schemas.items():
            sid = w.register_schema(name=topic.strip("/").replace("/", "."), encoding="jsonschema",
                                    data=json.dumps(schema).encode())
            channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self.files.append(path)
        return fh, w, channels, time.monotonic()

    def _run(self) -> None:
        """Wake every WRITE_PERIOD_S and write what came (in batches: fewer hand-overs of the
        interpreter to and from the loop's thread than one per record)."""
        state = {"fh": None, "w": None, "channels": {}, "opened": 0.0, "seq": 0, "failed": False}
        done = False
        while not done:
            batch = [self._q.get()]
            while len(batch) < 2000:
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            for topic, t_ns, payload in batch:
                if topic is None:
                    done = True
                    break
                self._write(state, topic, t_ns, payload)
            if not done:
                time.sleep(WRITE_PERIOD_S)
        w, fh = state["w"], state["fh"]
        if w is not None and not state["failed"]:
            try:
                w.finish()
                fh.close()
            except OSError as err:               # the last chunk did not reach the disk
                self.errors += 1
                log.error("recording: cannot finish %s: %s", self.files[-1], err)

    def _write(self, st: dict, topic: str, t_ns: int, payload) -> None:
        if st["failed"]:
            self.errors += 1
            return
        try:
            if st["w"] is None or st["fh"].tell() > self.max_bytes or time.monotonic() - st["opened"] > self.max_seconds:
                if st["w"] is not None:
                    st["w"].finish()
                    st["fh"].close()
                st["fh"], st["w"], st["channels"], st["opened"] = self._open()
            data = payload() if callable(payload) else payload
            st["w"].add_message(channel_id=st["channels"][topic], log_time=t_ns, publish_time=t_ns,
                                sequence=st["seq"], data=json.dumps(data, separators=(",", ":")).encode())
            st["seq"] += 1
            self.written += 1
        except OSError as err:                 # a full disk: count, stop writing, never block the loop
            self.errors += 1
            st["failed"] = True
            log.error("recording stopped: %s (%d records written)", err, self.written)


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


def environment_directory() -> str:
    """The directory systemd made for the unit's recordings ($LOGS_DIRECTORY), or ''."""
    return os.environ.get("LOGS_DIRECTORY", "").split(":")[0]
