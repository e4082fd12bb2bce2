"""Zenoh side of the daemon: path in, telemetry out, liveliness token (docs/interfaces.md §2).

The subscriber callback runs on Zenoh's thread. With ``path_parser = "process"`` (the
default) it passes the raw payload to a :class:`~pathtrackd.drivers.path_worker.PathWorker`
process, which validates it away from the loop's interpreter; with ``"thread"`` it
validates there and then. Either way a ready :class:`ReferencePath` is handed over
through a one-slot mailbox (a swap under a lock held for microseconds), so the control
loop never waits on Zenoh or on a large path.
"""

from __future__ import annotations

import importlib.resources
import json
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh

from .path_worker import PathWorker, validate


class ZenohUnavailable(RuntimeError):
    """The Zenoh session cannot be opened with this configuration."""


def resolve_config_file(name: str) -> Path:
    """A Zenoh config file: a path, or a bare name (no '/') among the files shipped in ``config/``."""
    if "/" in name:
        return Path(name)
    return Path(str(importlib.resources.files("pathtrackd.config").joinpath(name)))


# Zenoh's own receive limit sits this far above path_max_bytes: a path payload at the limit
# plus the message's key expression, encoding and attachment headers still gets through.
ZENOH_MESSAGE_OVERHEAD_BYTES = 64 * 1024


def zenoh_config(mode: str, connect: list[str], listen: list[str], multicast_scouting: bool,
                 config_file: str = "", max_message_bytes: int | None = None) -> zenoh.Config:
    """A session config: ``config_file`` (JSON5: auth, access control, TLS) first, then these keys on top.

    ``max_message_bytes`` sets Zenoh's receive limit (``transport/link/rx/max_message_size``,
    the size of its defragmentation buffer): a larger message is dropped inside Zenoh, in its
    own threads, before any Python code sees it; the subscriber's length check refuses what
    gets past it (a payload a little over ``path_max_bytes``), without copying it. With it,
    shared memory is off: a same-host peer could otherwise hand over payloads in its own
    segments (16 MB pool, no fragments, so past the limit), which mlockall would lock into
    this process (measured: +55.6 MB RSS after a 100 MB put, +15.7 MB with it off). Raises
    ZenohUnavailable when the file is missing or Zenoh rejects it.
    """
    if config_file:
        path = resolve_config_file(config_file)
        if not path.is_file():
            raise ZenohUnavailable(f"zenoh.config_file {path}: no such file")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as err:
            raise ZenohUnavailable(f"zenoh.config_file {path}: {err}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if max_message_bytes is not None:
        conf.insert_json5("transport/link/rx/max_message_size", json.dumps(int(max_message_bytes)))
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


LOOPBACK_HOSTS = ("127.", "localhost", "[::1]", "::1")


def _endpoint_is_local(endpoint: str) -> bool:
    """``tcp/127.0.0.1:7447``, ``udp/[::1]:7447``, ``unixsock-stream/...``: reachable from this host only."""
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    address = rest.split("#", 1)[0]                       # endpoint options after '#'
    host = address[: address.find("]") + 1] if address.startswith("[") else address.rsplit(":", 1)[0]
    return host.startswith(LOOPBACK_HOSTS)


def exposure(zcfg) -> str | None:
    """Why this Zenoh setup can be reached from beyond this host (None: loopback only):
    an endpoint off loopback, peer mode's default listener on every interface, a client
    looking for routers, or multicast scouting."""
    far = [e for e in (*zcfg.listen, *zcfg.connect) if not _endpoint_is_local(e)]
    if far:
        return f"endpoint {far[0]} is not on loopback"
    if zcfg.mode == "peer" and not zcfg.listen:
        return "peer mode with no zenoh.listen listens on every interface (tcp/[::]:0)"
    if zcfg.mode == "client" and not zcfg.connect:
        return "client mode with no zenoh.connect scouts the network for routers"
    if zcfg.multicast_scouting:
        return "zenoh.multicast_scouting announces the session on the network"
    return None


def access_controlled(zcfg) -> bool:
    """True when ``zenoh.config_file`` enables Zenoh access control (its ``access_control``)."""
    if not zcfg.config_file:
        return False
    path = resolve_config_file(zcfg.config_file)
    try:
        return json.loads(zenoh.Config.from_file(str(path)).get_json("access_control/enabled")) is True
    except Exception:
        return False             # a missing or broken file fails open_session with its own message


def zenoh_file_missing(zcfg) -> bool:
    """True when ``zenoh.config_file`` is set and not there (open_session says so)."""
    return bool(zcfg.config_file) and not resolve_config_file(zcfg.config_file).is_file()


def open_session(zcfg) -> zenoh.Session:
    conf = zenoh_config(zcfg.mode, zcfg.connect, zcfg.listen, zcfg.multicast_scouting, zcfg.config_file,
                        max_message_bytes=zcfg.path_max_bytes + ZENOH_MESSAGE_OVERHEAD_BYTES)
    try:
        return zenoh.open(conf)
    except Exception as err:
        raise ZenohUnavailable(f"zenoh mode={zcfg.mode} connect={zcfg.connect} listen={zcfg.listen}: {err}") from None


class ZenohLink:
    def __init__(self, session: zenoh.Session, namespace: str, path_max_bytes: int, curvature_smoothing_m: float,
                 clock=time.monotonic, path_parser: str = "process"):
        self.session = session
        self._clock = clock                     # arrival stamps: the loop's clock
        self.namespace = namespace
        self._max_bytes = path_max_bytes
        self._smoothing = curvature_smoothing_m
        self._lock = threading.Lock()
        self._mailbox = None
        self._last_seq: int | None = None
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        if path_parser not in ("process", "thread"):
            raise ValueError(f"path_parser {path_parser!r}: expected 'process' or 'thread'")
        self._worker = PathWorker(path_max_bytes, curvature_smoothing_m, self._on_answer) \
            if path_parser == "process" else None
        self._pub = session.declare_publisher(f"{namespace}/telemetry")
        self._token = session.liveliness().declare_token(f"{namespace}/status")
        self._sub = session.declare_subscriber(f"{namespace}/plan/path", self._on_path)

    def _on_path(self, sample) -> None:
        arrival = self._clock()
        if len(sample.payload) > self._max_bytes:    # refused by its length, before it is copied (docs/interfaces.md §2)
            with self._lock:
                self.rejected["too_large"] += 1
            return
        payload = sample.payload.to_bytes()
        if self._worker is not None and len(payload) <= self._max_bytes:
            self._worker.submit(payload, arrival)
            return
        self._on_answer(validate(payload, self._max_bytes, self._smoothing), arrival)

    def _on_answer(self, answer: tuple, arrival: float) -> None:
        """One validation result: count a rejection, or post the path unless its seq repeats."""
        with self._lock:
            if answer[0] != "ok":
                self.rejected[answer[1]] += 1
                return
            _, seq, path = answer
            if seq == self._last_seq:           # a repeat; a lower seq is a restarted publisher
                self.rejected["repeated_seq"] += 1
                return
            self._last_seq = seq
            self.accepted += 1
            self._mailbox = (seq, path, arrival)

    def take_path(self):
        """The newest valid ``(seq, path, arrival_monotonic_s)`` since the last call, or None."""
        with self._lock:
            item, self._mailbox = self._mailbox, None
        return item

    def rejected_counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.rejected)

    def publish_telemetry(self, payload: bytes) -> None:
        """Puts one telemetry record, already encoded (daemon.telemetry.telemetry_json)."""
        self._pub.put(payload)

    def close(self) -> None:
        for obj in (self._sub, self._token, self._pub):
            try:
                obj.undeclare()
            except Exception:
                pass
        if self._worker is not None:
            self._worker.close()
        try:
            self.session.close()
        except Exception:
            pass
