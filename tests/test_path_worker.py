"""Path validation in a child process (drivers/path_worker.py): a real spawned process and pipes."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from pathtrackd.drivers.path_message import path_to_message
from pathtrackd.drivers.path_worker import PathWorker

X = np.arange(50) * 0.5
Y = np.zeros(50)


class Collector:
    def __init__(self):
        self.items = []
        self.cond = threading.Condition()

    def __call__(self, answer, arrival):
        with self.cond:
            self.items.append((answer, arrival))
            self.cond.notify_all()

    def wait(self, n, timeout=20.0):
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.items) >= n, timeout), self.items
        return self.items


def test_answers_with_their_arrival_stamps():
    got = Collector()
    w = PathWorker(2 * 1024 * 1024, 1.0, got)
    try:
        assert w.pid != os.getpid()
        payloads = [path_to_message(X, Y, 1, 0.0), b"{not json",
                    path_to_message(X, Y, 2, 0.0).replace(b'"x": 1.0', b'"x": NaN'), b'{"schema": "pathtrack.path/9"}']
        for k, payload in enumerate(payloads):      # one at a time: none is superseded
            w.submit(payload, 10.0 + k)
            got.wait(k + 1)
        items = got.items
        assert [a for _, a in items] == [10.0, 11.0, 12.0, 13.0]
        (ok, seq, path), _ = items[0]
        assert ok == "ok" and seq == 1 and path.x.size == 50 and abs(path.length_m - 24.5) < 1e-9
        assert [ans for ans, _ in items[1:]] == [("rejected", "not_json"), ("rejected", "not_json"),
                                                  ("rejected", "schema")]
    finally:
        w.close()


def test_newest_wins_a_waiting_message_is_superseded():
    """Issue 12: a flood of expensive invalid paths queued up in front of the planner's. Now
    the child holds one message, one more waits, and an older waiting one is answered
    superseded at once: the planner's newest path is validated next whatever came before."""
    got = Collector()
    w = PathWorker(2 * 1024 * 1024, 1.0, got)
    try:
        w.submit(path_to_message(X, Y, 1, 0.0), 1.0)
        got.wait(1)
        os.kill(w.pid, signal.SIGSTOP)                     # the child is busy ...
        try:
            w.submit(b"{flood", 2.0)                       # ... with this one
            time.sleep(0.2)
            for k in range(100):                           # a flood while it is busy
                w.submit(b"{flood" + b" " * 1000, 3.0 + k)
            w.submit(path_to_message(X, Y, 7, 0.0), 200.0)  # the planner's newest
            superseded = got.wait(1 + 100)[1:]
            assert all(ans == ("rejected", "superseded") for ans, _ in superseded)
            assert [a for _, a in superseded] == [3.0 + k for k in range(100)]
        finally:
            os.kill(w.pid, signal.SIGCONT)
        items = got.wait(1 + 100 + 2)
        assert items[-2] == (("rejected", "not_json"), 2.0)
        assert items[-1][0][:2] == ("ok", 7) and items[-1][1] == 200.0
        assert w.superseded == 100
    finally:
        w.close()


@pytest.fixture
def answered_once():
    """A worker that has validated one path (so its child is up), and what it answered."""
    got = Collector()
    w = PathWorker(2 * 1024 * 1024, 1.0, got)
    w.submit(path_to_message(X, Y, 1, 0.0), 1.0)
    got.wait(1)
    yield w, got
    w.close()


def test_a_killed_child_is_replaced_and_the_next_path_parsed(answered_once):
    w, got = answered_once
    first = w.pid
    os.kill(first, signal.SIGKILL)
    w._proc.join(5.0)
    w.submit(path_to_message(X, Y, 2, 0.0), 2.0)              # restarts the child, then parsed
    items = got.wait(2)
    assert w.restarts == 1 and w.pid != first
    assert items[-1][0][:2] == ("ok", 2) and items[-1][1] == 2.0


def test_close_ends_the_child():
    w = PathWorker(2 * 1024 * 1024, 1.0, Collector())
    proc = w._proc
    w.close()
    # on its own, or after its grace terminated (a loaded machine)
    assert not proc.is_alive() and proc.exitcode in (0, -signal.SIGTERM)


def test_close_does_not_wait_for_a_starved_child():
    """A child that cannot run (stopped here, as starved on a loaded machine, where closing
    waited out two 2 s joins and left it behind) is ended within about a second."""
    w = PathWorker(2 * 1024 * 1024, 1.0, Collector())
    proc = w._proc
    collector = w._on_result
    w.submit(path_to_message(X, Y, 1, 0.0), 0.5)
    collector.wait(1)                          # the child is up and serving
    os.kill(proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    w.close()
    took = time.monotonic() - t0
    assert not proc.is_alive() and proc.exitcode == -signal.SIGKILL
    assert took < 2.0, took


def test_a_message_in_flight_when_the_child_dies_is_counted_as_parser_crash(answered_once):
    w, got = answered_once
    os.kill(w.pid, signal.SIGSTOP)                              # it cannot answer ...
    w.submit(path_to_message(X, Y, 2, 0.0), 5.0)
    deadline = time.monotonic() + 20                            # (the dispatcher hands it over)
    while w.in_flight == 0 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert w.in_flight == 1
    os.kill(w.pid, signal.SIGKILL)                              # ... and dies holding the message
    items = got.wait(2)
    assert items[1] == (("rejected", "parser_crash"), 5.0)


def test_a_worker_started_by_a_real_time_parent_drops_fifo_and_the_pinned_cpu():
    if os.cpu_count() < 2:
        pytest.skip("needs two CPUs")
    before_aff = os.sched_getaffinity(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except PermissionError:
        pytest.skip("SCHED_FIFO not permitted here")
    try:
        os.sched_setaffinity(0, {0})
        got = Collector()
        w = PathWorker(2 * 1024 * 1024, 1.0, got)
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, before_aff)
    try:
        w.submit(path_to_message(X, Y, 1, 0.0), 1.0)
        assert got.wait(1)[0][0][:2] == ("ok", 1)                 # answered: the child has set itself up
        assert os.sched_getscheduler(w.pid) == os.SCHED_OTHER
        assert len(os.sched_getaffinity(w.pid)) == os.cpu_count()
    finally:
        w.close()


def test_an_oversized_payload_is_refused_by_its_length_before_it_is_copied():
    """The Zenoh callback's sample is stood in for (a mock, said so): its payload has a length
    but copying it raises, so the test fails if the link copies before it checks."""

    from pathtrackd.daemon.config import ZenohConfig
    from pathtrackd.drivers.zenoh_link import ZenohLink, open_session
    from helpers import free_port

    class Payload:
        def __len__(self):
            return 100 * 1024 * 1024

        def to_bytes(self):
            raise AssertionError("copied before the size check")

    class Sample:
        payload = Payload()

    session = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{free_port()}"], multicast_scouting=False))
    try:
        link = ZenohLink(session, "pathtrack/test-size", 2 * 1024 * 1024, 1.0, path_parser="thread")
        link._on_path(Sample())
        assert link.rejected_counts().get("too_large") == 1 and link.accepted == 0
        link.close()
    finally:
        session.close()


PUTTER = r"""
import json, sys, time, zenoh
endpoint, key, valid = sys.argv[1], sys.argv[2], sys.argv[3].encode()
conf = zenoh.Config()
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("transport/shared_memory/enabled", "false")   # fragments on the wire, as a remote peer sends
session = zenoh.open(conf)
# BLOCK: a put waits for room in the send queue; the default (DROP) lost the valid path behind
# the 30 MB one on a loaded machine, at the sender, which is not what the test is about
pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
deadline = time.monotonic() + 10
while not pub.matching_status.matching and time.monotonic() < deadline:
    time.sleep(0.05)
if not pub.matching_status.matching:
    sys.exit("the subscriber never matched within 10 s")
t0 = time.monotonic()
for size in (30 * 1024 * 1024, 2 * 1024 * 1024 + 1024):
    pub.put(b"x" * size)
pub.put(valid)
print(f"matched; three puts queued in {time.monotonic() - t0:.2f} s")
time.sleep(1.0)
session.close()
"""


def test_oversized_puts_from_another_process_zenoh_drops_one_the_length_check_the_other():
    """A real peer process puts 30 MB, then 2 MiB + 1 KiB, then a valid path. Zenoh's receive
    limit (path_max_bytes + 64 KiB, set by open_session) drops the 30 MB message inside Zenoh,
    so the daemon's subscriber never sees it; the second passes Zenoh and is refused by its
    length (``too_large``, once); the valid path after both is taken."""
    import subprocess
    import sys

    from pathtrackd.daemon.config import ZenohConfig
    from pathtrackd.drivers.zenoh_link import ZenohLink, open_session
    from helpers import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zcfg = ZenohConfig(listen=[endpoint], multicast_scouting=False)
    assert zcfg.path_max_bytes == 2 * 1024 * 1024
    session = open_session(zcfg)
    link = ZenohLink(session, "pathtrack/test-limits", zcfg.path_max_bytes, 1.0)
    x = np.arange(0.0, 60.0, 0.5)
    valid = path_to_message(x, np.zeros_like(x), 7, 0.0).decode()
    try:
        putter = subprocess.run([sys.executable, "-c", PUTTER, endpoint, "pathtrack/test-limits/plan/path", valid],
                                capture_output=True, text=True, timeout=60)
        assert putter.returncode == 0, putter.stderr[-2000:]
        item, deadline = None, time.monotonic() + 10
        while item is None and time.monotonic() < deadline:
            item = link.take_path()
            time.sleep(0.02)
        why = (link.accepted, link.rejected_counts(), putter.stdout[-300:])
        assert item is not None and item[0] == 7, why                 # the valid path after both
        assert link.rejected_counts() == {"too_large": 1}             # the 30 MB one never reached Python
    finally:
        link.close()
        session.close()


_RESTART_NICE_PROBE = """
import json, os, signal, threading, time
import numpy as np
from pathtrackd.daemon.realtime import favour_helper_threads
from pathtrackd.drivers.path_message import path_to_message
from pathtrackd.drivers.path_worker import PathWorker
answers, cond = [], threading.Condition()
def on_result(answer, arrival):
    with cond:
        answers.append(answer[0]); cond.notify_all()
x, y = np.arange(50) * 0.5, np.zeros(50)
w = PathWorker(2 * 1024 * 1024, 1.0, on_result)
said = favour_helper_threads(-10)        # as the daemon does once its loop is SCHED_FIFO
first = w.pid
os.kill(first, signal.SIGKILL)
deadline, seq = time.monotonic() + 30.0, 0
while time.monotonic() < deadline:       # the dispatcher restarts the child at the next message once
    seq += 1                             # the killed one has exited (seen loaded: 39 tries in ~2 s, still alive)
    with cond:
        n = len(answers)
        w.submit(path_to_message(x, y, seq, 0.0), float(seq))
        cond.wait_for(lambda: len(answers) > n, 10)
        if w.pid != first and answers[-1] == "ok":
            break
    time.sleep(0.05)
print(json.dumps({"said": said, "first": first, "now": w.pid, "last": answers[-1],
                  "loop": os.getpriority(os.PRIO_PROCESS, 0), "child": os.getpriority(os.PRIO_PROCESS, w.pid)}))
w.close()
"""


def test_a_worker_restarted_by_a_favoured_helper_thread_runs_at_the_daemons_own_nice():
    """daemon/realtime.py puts the daemon's helper threads at nice -10; the dispatcher thread
    that restarts a crashed worker is one of them, and the new child would inherit -10, so a
    hostile path's parse could starve the machine. The child goes back to the nice of the
    thread that built the worker (the loop's). In a child process, so this interpreter's
    threads keep their nice; needs CAP_SYS_NICE for -10."""
    import json
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", _RESTART_NICE_PROBE], capture_output=True, text=True,
                         timeout=120, check=True)
    got = json.loads(out.stdout)
    if not got["said"].startswith("nice -10 on") or "for the rest" in got["said"]:
        pytest.skip(f"nice -10 not permitted here: {got['said']}")
    assert got["now"] != got["first"] and got["last"] == "ok", got        # restarted, and it answered
    assert got["loop"] == os.nice(0), got
    assert got["child"] == got["loop"], got                              # not the helpers' -10
