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

import functools
import json
import logging
import multiprocessing
import os
import pickle
import struct
import sys
import time
from dataclasses import fields
from operator import attrgetter
from pathlib import Path

from pathtrackd.daemon.core.types import ChassisState

log = logging.getLogger("pathtrackd")

CHUNK_BYTES = 256 * 1024      # MCAP chunk (zstd): what a crash or a full disk can lose at most
PIPE_BYTES = 1024 * 1024      # the pipe to the writer process (Linux default: 64 KiB)
POLL_S = 0.05                 # the writer reads the pipe every 50 ms (~30 KB of records at 100 Hz)
READ_BYTES = 1024 * 1024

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


# The per-cycle records travel packed, not pickled: a cycle's /cycle record and its frames
# are a few struct.pack_into calls on the loop's thread (the writer process rebuilds the
# JSON records), the telemetry goes as the JSON already made for Zenoh, and only the rare
# records (paths, modes) are pickled. Each message on the pipe: u32 length, then a kind byte.
KIND_PICKLED, KIND_JSON, KIND_CYCLE = b"P", b"J", b"C"
ACTIONS = ("control", "observe", "none")
MODES = ("INIT", "STANDBY", "ACTIVE", "DEGRADED", "FAULT")
STATE_FIELDS = tuple(f.name for f in fields(ChassisState))
_state_values = attrgetter(*STATE_FIELDS)
_STATE = struct.Struct("<" + "".join("?" if f.type in ("bool", bool) else "d" for f in fields(ChassisState)))
# log time (ns), cycle, t, action, measured, engage, has path_seq, path_seq, command, request,
# mass, variance, mode, has state, frames in, frames out; then the state (if any), then the
# frames: their ids (u32), bus times (f64) and lengths (u8), then their data one after another
_CYCLE = struct.Struct("<qqdB??" "?q" "d?dd" "B?HH")
_ACTION_CODE = {a: i for i, a in enumerate(ACTIONS)}
_MODE_CODE = {m: i for i, m in enumerate(MODES)}


@functools.lru_cache(maxsize=64)
def _frames_struct(n: int) -> struct.Struct:
    return struct.Struct(f"<{n}I{n}d{n}B")


_HEAD = struct.Struct("<Ic")                 # the pipe message: length (of kind + body), kind
_JSON_HEAD = struct.Struct("<qB")             # log time (ns), topic length; then topic, JSON


class RecorderUnavailable(RuntimeError):
    """Recording was asked for and cannot be done (the mcap package is missing)."""


def check_available() -> None:
    try:
        import mcap.writer  # noqa: F401
    except ImportError:
        raise RecorderUnavailable("recording needs the mcap package: pip install 'pathtrackd[record]'") from None


class McapRecorder:
    """Writes records to ``directory/<prefix>-<n>.mcap`` in a writer process (the first file
    named ``first_name`` when given: ``sim --record FILE.mcap``).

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
                 extra_schemas: dict | None = None, prefix: str | None = None, first_name: str | None = None):
        check_available()
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.dropped = 0             # records dropped because the writer fell behind
        self.errors = 0              # records lost to a write error (a full disk): known at close
        self.written = 0             # records the writer wrote: known at close
        self.files: list[Path] = []
        self._batch: list = []
        self._rx: list = []                                # this cycle's frames in and out:
        self._tx: list = []                                # (id, t_bus, data) each
        self._pending = bytearray()
        self._pending_records = 0                          # records in _pending (for the error count)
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
                    "prefix": prefix or time.strftime("pathtrackd-%Y%m%d-%H%M%S"), "first_name": first_name}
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
        """Add one (rare) record to this cycle's batch, pickled at :meth:`flush`: a dict of JSON
        types, bytes (written as hex), tuples and numpy arrays (written as lists)."""
        self._batch.append((topic, t_ns, payload))

    def record_json(self, topic: str, t_ns: int, data: bytes) -> None:
        """One record already encoded as JSON (the telemetry sent on Zenoh): framed, not re-encoded."""
        t = topic.encode()
        self._append(KIND_JSON, _JSON_HEAD.pack(t_ns, len(t)) + t + data, 1)

    def frame(self, direction: str, frame_id: int, data: bytes, t_bus: float) -> None:
        """One raw CAN frame in (``"rx"``) or out (``"tx"``), kept for this cycle's record;
        ``t_bus`` the interface's timestamp (s, 0 when it gives none)."""
        (self._rx if direction == "rx" else self._tx).append((frame_id, t_bus, data))

    def cycle(self, t_ns: int, cycle: int, t: float, action: str, measured: bool, engage: bool, path_seq,
              state, command_rad: float, request: bool, mass_kg: float, mass_variance_kg2: float, mode: str) -> None:
        """This cycle's ``/cycle`` record (what the core got and gave) and its frames, packed:
        ``t_ns`` the log time (ns), ``t`` the loop clock (s), ``path_seq`` the seq of a path
        taken this cycle or None, ``state`` the ChassisState or None, ``command_rad`` the
        steering-wheel angle sent (rad)."""
        self._queue_batch()                      # this cycle's paths and modes go before it
        rx, tx = self._rx, self._tx
        self._rx, self._tx = [], []
        body = _CYCLE.pack(t_ns, cycle, t, _ACTION_CODE[action], measured, engage, path_seq is not None,
                           path_seq if path_seq is not None else 0, command_rad, request, mass_kg, mass_variance_kg2,
                           _MODE_CODE[mode], state is not None, len(rx), len(tx))
        if state is not None:
            body += _STATE.pack(*_state_values(state))
        frames = rx + tx
        if frames:
            ids, times, datas = zip(*frames)
            body += _frames_struct(len(frames)).pack(*ids, *times, *map(len, datas)) + b"".join(datas)
        self._append(KIND_CYCLE, body, 1 + (len(rx) > 0) + (len(tx) > 0))

    def _append(self, kind: bytes, body: bytes, records: int) -> None:
        """Queue one pipe message of ``records`` records, or drop and count them when the
        buffer is full (the writer has fallen behind)."""
        if len(self._pending) + len(body) + _HEAD.size > self._max_pending:
            self.dropped += records
            return
        self._pending += _HEAD.pack(len(body) + 1, kind)
        self._pending += body
        self._pending_records += records

    def _queue_batch(self) -> None:
        batch, self._batch = self._batch, []
        if batch:
            self._append(KIND_PICKLED, pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL), len(batch))

    def flush(self) -> None:
        """Hand this cycle's records to the writer without waiting (once per cycle)."""
        self._queue_batch()
        if self._pending:
            try:
                n = os.write(self._fd, self._pending)
                del self._pending[:n]
                if not self._pending:
                    self._pending_records = 0
            except BlockingIOError:
                pass
            except OSError:                      # the writer is gone: what was still queued is lost
                self.errors += self._pending_records
                self._pending_records = 0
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


def _writer_main(reader, result, settings: dict) -> None:
    """The writer process: length-prefixed pickled batches from the pipe into MCAP files,
    rotated by size and age; at the end its counts go back on ``result``."""
    import signal

    from .path_worker import _leave_the_loop_alone
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C reaches the process group: the daemon decides
    _leave_the_loop_alone()
    read_fd = reader.fileno()
    os.set_blocking(read_fd, False)
    w = _Writer(settings)
    buf = bytearray()
    done = False
    while not done:
        # Polled, never blocked on: a reader waiting in read() would be woken by every write
        # of the loop, and on a busy CPU that wake-up is what the loop's cycle paid for
        # (measured: the record stage p50 534 us with a blocking reader, under load).
        try:
            chunk = os.read(read_fd, READ_BYTES)
        except BlockingIOError:
            time.sleep(POLL_S)
            continue
        if not chunk:
            break                                    # the loop's end of the pipe is closed
        buf += chunk
        while len(buf) >= 4:
            n = int.from_bytes(buf[:4], "little")
            if n == 0:
                done = True
                break
            if len(buf) < 4 + n:
                break
            kind, body = bytes(buf[4:5]), bytes(buf[5:4 + n])
            del buf[:4 + n]
            if kind == KIND_JSON:
                t_ns, tl = _JSON_HEAD.unpack_from(body)
                w.write(body[_JSON_HEAD.size:_JSON_HEAD.size + tl].decode(), t_ns, None,
                        encoded=body[_JSON_HEAD.size + tl:])
                continue
            for topic, t_ns, payload in (decode_cycle(body) if kind == KIND_CYCLE else pickle.loads(body)):
                w.write(topic, t_ns, payload)
    w.finish()
    try:
        result.send({"written": w.written, "errors": w.errors, "files": [str(f) for f in w.files]})
    except OSError:
        pass


def decode_cycle(body: bytes) -> list[tuple[str, int, dict]]:
    """A packed cycle (:meth:`McapRecorder.cycle`) as its records: ``/cycle``, and ``/can/rx``
    and ``/can/tx`` when frames came or went ([id, data as hex, t_bus] each)."""
    (t_ns, cycle, t, action, measured, engage, has_seq, seq, command, request, mass, variance, mode, has_state,
     n_rx, n_tx) = _CYCLE.unpack_from(body)
    at = _CYCLE.size
    state = None
    if has_state:
        state = dict(zip(STATE_FIELDS, _STATE.unpack_from(body, at)))
        at += _STATE.size
    out = [("/cycle", t_ns, {"cycle": cycle, "t": t, "action": ACTIONS[action], "measured": measured,
                             "engage": engage, "path_seq": seq if has_seq else None, "state": state,
                             "command_rad": command, "request": request, "mass_kg": mass,
                             "mass_variance_kg2": variance, "mode": MODES[mode]})]
    n = n_rx + n_tx
    if n:
        head = _frames_struct(n)
        values = head.unpack_from(body, at)
        at += head.size
        frames = []
        for i in range(n):
            length = values[2 * n + i]
            frames.append([values[i], body[at:at + length].hex(), values[n + i]])
            at += length
        if n_rx:
            out.append(("/can/rx", t_ns, {"frames": frames[:n_rx]}))
        if n_tx:
            out.append(("/can/tx", t_ns, {"frames": frames[n_rx:]}))
    return out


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
        name = s["first_name"] if s["first_name"] and not self.files else f"{s['prefix']}-{len(self.files):03d}.mcap"
        path = Path(s["directory"]) / name
        self.fh = open(path, "wb")
        self.w = Writer(self.fh, chunk_size=CHUNK_BYTES)
        self.w.start(profile="", library="pathtrackd")
        self.w.add_metadata("pathtrackd", s["metadata"])
        now = time.time_ns()
        for name, data in s["attachments"].items():
            self.w.add_attachment(create_time=now, log_time=now, name=name, media_type="text/plain", data=data)
        self.channels = {}
        for topic, schema in s["schemas"].items():
            self._register(topic, schema)
        self.files.append(path)
        self.opened = time.monotonic()

    def _register(self, topic: str, schema: dict) -> None:
        sid = self.w.register_schema(name=topic.strip("/").replace("/", "."), encoding="jsonschema",
                                     data=json.dumps(schema).encode())
        self.channels[topic] = self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def write(self, topic: str, t_ns: int, payload, encoded: bytes | None = None) -> None:
        """One record: ``payload`` encoded here as JSON, or ``encoded`` JSON as it came."""
        if self.failed:
            self.errors += 1
            return
        try:
            if self.w is None or self.fh.tell() > self.s["max_bytes"] or \
                    time.monotonic() - self.opened > self.s["max_seconds"]:
                self._finish_file()
                self._open()
            if topic not in self.channels:     # a topic without a schema: recorded, not lost
                self.s["schemas"][topic] = {"type": "object"}
                self._register(topic, self.s["schemas"][topic])
            data = encoded if encoded is not None else \
                json.dumps(payload, separators=(",", ":"), default=_json_default).encode()
            self.w.add_message(channel_id=self.channels[topic], log_time=t_ns, publish_time=t_ns, sequence=self.seq,
                               data=data)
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

