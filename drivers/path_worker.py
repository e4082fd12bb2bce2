"""Path validation in a separate process, so that a large path never stalls the control loop.

``json.loads`` decodes a whole message in one C call that holds the interpreter lock
(about 0.9 us per point here: 18 ms for 20,000 points), and no switch interval can
interrupt it. Here the Zenoh thread only hands the raw bytes to a child process over a
pipe; the child validates (``parse_path``) and sends back the ready
:class:`~pathtrackd.daemon.core.path.ReferencePath`, whose unpickling costs the parent ~70 us for
3,000 points. Each result comes back with the arrival time the parent stamped.

Newest wins (docs/interfaces.md §2): the child holds one message at a time and one more waits
in the parent; a message still waiting when a newer one arrives is answered
``superseded`` at once. So a flood of expensive messages never queues up in front of the
planner's latest path, and ``submit`` never blocks Zenoh's thread: a dispatcher thread
feeds the child.

The child is started with ``spawn`` (a fresh interpreter: no Zenoh threads, no locked
memory, no real-time priority inherited). It ignores SIGINT (Ctrl-C reaches the whole
process group; the daemon decides) and exits when its request pipe closes, so it never
outlives the daemon; two one-way pipes, so that closing the request side ends the child
even while the reader thread waits on the answers. If it dies, the messages in flight
are counted as ``parser_crash`` and a new child is started for the next message.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
from collections import deque

from .path_message import PathRejected, parse_path

log = logging.getLogger("pathtrackd")

CLOSE_GRACE_S = 0.2     # close(): the child's own exit first, for this long (s)


def validate(payload: bytes, max_bytes: int, smoothing_m: float) -> tuple:
    """``("ok", seq, path)`` or ``("rejected", reason)``; never raises (an unexpected error is
    ``internal``), so neither the child nor a Zenoh callback can die of one message."""
    try:
        seq, path = parse_path(payload, max_bytes, smoothing_m)
    except PathRejected as err:
        return ("rejected", err.reason)
    except Exception:
        return ("rejected", "internal")
    return ("ok", seq, path)


def _serve(requests, answers, max_bytes: int, smoothing_m: float, nice: int) -> None:
    """The child: validate each payload, answer ("ok", seq, path) or ("rejected", reason)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _leave_the_loop_alone(nice)
    while True:
        try:
            payload = requests.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            answers.send(validate(payload, max_bytes, smoothing_m))
        except (BrokenPipeError, OSError):
            return


def _leave_the_loop_alone(nice: int | None = None) -> None:
    """A child started after the daemon went real-time inherits its starter's scheduling:
    SCHED_FIFO and the loop's CPU, or the helper threads' high priority (nice -10,
    daemon/realtime.py; a path worker is restarted by its dispatcher thread). Drop them, back
    to SCHED_OTHER on every CPU and, given ``nice`` (the daemon's own), at that nice, so
    parsing a hostile path can never preempt the loop or starve the machine."""
    try:
        if nice is not None and os.getpriority(os.PRIO_PROCESS, 0) < nice:   # raising a nice needs no privilege
            os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError:
        pass
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except OSError:
        pass


class PathWorker:
    """Validates path payloads in a child process and calls ``on_result`` on a reader thread
    (or, for ``superseded``, on the submitting thread).

    ``on_result(answer, arrival)``: ``answer`` is ``("ok", seq, path)`` or
    ``("rejected", reason)``; ``arrival`` the value passed to :meth:`submit`.
    """

    def __init__(self, max_bytes: int, smoothing_m: float, on_result):
        self._max_bytes = max_bytes
        self._smoothing_m = smoothing_m
        self._on_result = on_result
        self._ctx = multiprocessing.get_context("spawn")
        self._cond = threading.Condition()
        self._pending: tuple[bytes, float] | None = None    # the newest message not yet sent
        self._busy = False                                   # the child holds a message
        self._closing = False
        self.restarts = 0
        self.superseded = 0
        self._nice = os.getpriority(os.PRIO_PROCESS, 0)     # this (the loop's) thread's, for every child
        self._start()
        self._dispatcher = threading.Thread(target=self._dispatch, name="path-worker-dispatch", daemon=True)
        self._dispatcher.start()

    def _start(self) -> None:
        req_r, req_w = self._ctx.Pipe(duplex=False)
        ans_r, ans_w = self._ctx.Pipe(duplex=False)
        self._proc = self._ctx.Process(target=_serve, args=(req_r, ans_w, self._max_bytes, self._smoothing_m, self._nice),
                                       name="pathtrackd-path-worker", daemon=True)
        self._proc.start()
        req_r.close()
        ans_w.close()
        self._conn = req_w
        self._in_flight: deque = deque()
        self._reader = threading.Thread(target=self._read, args=(ans_r, self._in_flight),
                                        name="path-worker-reader", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def in_flight(self) -> int:
        """Messages sent to the child and not yet answered (0 or 1)."""
        return len(self._in_flight)

    def submit(self, payload: bytes, arrival: float) -> None:
        """Hand one payload over (called on Zenoh's thread; never blocks on the pipe). An older
        one still waiting is answered ``superseded``."""
        with self._cond:
            if self._closing:
                return
            older, self._pending = self._pending, (payload, arrival)
            self._cond.notify_all()
        if older is not None:
            self.superseded += 1
            self._on_result(("rejected", "superseded"), older[1])

    def _dispatch(self) -> None:
        """Send the waiting message whenever the child is free (restart it first if it died)."""
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._closing or (self._pending is not None and not self._busy))
                if self._closing:
                    return
                (payload, arrival), self._pending = self._pending, None
                self._busy = True
            if not self._proc.is_alive():
                self._restart()
            self._in_flight.append(arrival)
            try:
                self._conn.send_bytes(payload)
            except (BrokenPipeError, OSError):
                pass                            # the reader counts it as parser_crash

    def _restart(self) -> None:
        self.restarts += 1
        log.warning("path worker (pid %s) exited with %s; starting a new one", self._proc.pid, self._proc.exitcode)
        try:
            self._conn.close()
        except OSError:
            pass
        self._reader.join(timeout=1.0)
        lost = self._in_flight                  # sent after the old reader's last look
        while lost:
            self._on_result(("rejected", "parser_crash"), lost.popleft())
        self._start()

    def _free(self) -> None:
        with self._cond:
            self._busy = False
            self._cond.notify_all()

    def _read(self, conn, in_flight: deque) -> None:
        while True:
            try:
                answer = conn.recv()
            except (EOFError, OSError):
                break
            arrival = in_flight.popleft() if in_flight else None
            self._on_result(answer, arrival)
            self._free()
        conn.close()
        if not self._closing:                   # the child died: what it held is lost
            while in_flight:
                self._on_result(("rejected", "parser_crash"), in_flight.popleft())
        self._free()

    def close(self) -> None:
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._dispatcher.join(timeout=2.0)
        try:
            self._conn.close()
        except OSError:
            pass
        # the pipe's end lets the child return; it holds nothing worth waiting for beyond a
        # short grace: on a loaded machine a starved child took over 2 s to wind its interpreter
        # down, and the daemon's stop with it (measured). Then SIGTERM, then SIGKILL (which
        # also ends a stopped one)
        self._proc.join(timeout=CLOSE_GRACE_S)
        for end in (self._proc.terminate, self._proc.kill):
            if not self._proc.is_alive():
                break
            end()
            self._proc.join(timeout=0.5)
        self._reader.join(timeout=1.0)
