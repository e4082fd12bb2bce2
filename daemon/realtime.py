"""Process-level real-time hygiene and systemd notification (Linux). Each step logs
what it did or why it could not, and never stops the daemon."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import socket
import sys
import threading

log = logging.getLogger("pathtrackd")

MCL_CURRENT, MCL_FUTURE = 1, 2
GIL_SWITCH_INTERVAL_S = 0.0005   # the loop thread waits at most this long for a busy Zenoh thread
HELPER_THREAD_NICE = -10         # the daemon's other threads, once the loop thread is SCHED_FIFO


def share_gil_finely() -> None:
    """Shorten CPython's thread switch interval (default 5 ms): Zenoh's and the path worker's
    reader threads must hand the interpreter back to the control loop within 0.5 ms."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


def favour_helper_threads(nice: int = HELPER_THREAD_NICE) -> str:
    """Give every thread of this process but the caller (the loop) the nice value ``nice``
    (Linux nice is per thread; threads they start later inherit it).

    Zenoh's threads, the path worker's reader and dispatcher, the log and state writers hold
    the interpreter lock for short spells. Preempted by an ordinary CPU hog while holding it,
    such a thread stalls the SCHED_FIFO loop for as long as the hog runs: priority inversion
    through the lock (the likely cause of a cycle 141 ms late, seen beside two hogs per core
    and a second test suite). At a high nice the holder gets its CPU back at once, and, unlike a real-time
    thread, a busy one (a Zenoh flood) cannot starve the rest of the machine. Returns what
    was done, for the log."""
    me = threading.get_native_id()
    done, refused = 0, None
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as err:
        return f"not set ({err.strerror or err})"
    for tid in tids:
        if tid == me:
            continue
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
            done += 1
        except OSError as err:             # gone meanwhile, or no CAP_SYS_NICE
            refused = err
    text = f"nice {nice} on {done} of {len(tids) - 1} other threads"
    return text if refused is None else f"{text} ({refused.strerror or refused} for the rest)"


def apply_realtime(priority: int, cpus: list[int], lock_memory: bool) -> dict[str, str]:
    """SCHED_FIFO for the calling (loop) thread and a high nice for the others, CPU affinity,
    mlockall, and gc frozen out of the cycle. Returns what happened."""
    done: dict[str, str] = {}
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            done["sched"] = f"SCHED_FIFO {priority}"
            done["threads"] = favour_helper_threads()
        except (PermissionError, OSError) as err:
            done["sched"] = f"not set ({err.strerror or err}); running SCHED_OTHER"
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            done["affinity"] = f"cpus {sorted(cpus)}"
        except (OSError, ValueError, OverflowError) as err:   # a CPU this machine lacks, or out of range
            done["affinity"] = f"not set ({getattr(err, 'strerror', None) or err})"
    if lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            done["mlock"] = "mlockall(MCL_CURRENT|MCL_FUTURE)"
        else:
            done["mlock"] = f"not locked ({os.strerror(ctypes.get_errno())})"
    share_gil_finely()
    done["gil"] = f"switch interval {GIL_SWITCH_INTERVAL_S * 1e3:.1f} ms"
    gc.collect()
    gc.freeze()          # everything allocated at start-up is never scanned again
    gc.disable()         # the loop collects generation 0 in its slack time
    done["gc"] = "frozen after start-up; collected in slack time"
    for key, what in done.items():
        log.info("realtime %s: %s", key, what)
    return done


def process_figures() -> dict:
    """Resident memory (kB) and open file descriptors of this process (Linux /proc)."""
    rss, fds = 0, -1
    try:
        with open("/proc/self/status") as fh:
            rss = next((int(line.split()[1]) for line in fh if line.startswith("VmRSS:")), 0)
        fds = len(os.listdir("/proc/self/fd"))
    except OSError:
        pass
    return {"rss_kb": rss, "fds": fds}


class Notifier:
    """sd_notify(3) over $NOTIFY_SOCKET; a no-op when not started by systemd."""

    def __init__(self, address: str | None = None):
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self._sock = None
        if addr:
            if addr.startswith("@"):
                addr = "\0" + addr[1:]
            self._addr = addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, text: str) -> None:
        if self._sock is not None:
            try:
                self._sock.sendto(text.encode(), self._addr)
            except OSError:
                pass

    def ready(self, status: str = "") -> None:
        self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> None:
        self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")
