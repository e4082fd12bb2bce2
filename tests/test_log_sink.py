"""Logging never holds the loop (issue 21, item 8): rate limit, bounded queue, a writer that
gives up on a pipe nobody reads, and a daemon that honours SIGTERM with its stderr full."""

import fcntl
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from helpers import free_port, notify_messages, notify_socket
from pathtrackd.daemon import log_sink

ROOT = Path(__file__).resolve().parents[1]


def full_pipe():
    """A pipe whose buffer is full: a blocking write to ``w`` would wait for ever."""
    r, w = os.pipe()
    flags = fcntl.fcntl(w, fcntl.F_GETFL)
    fcntl.fcntl(w, fcntl.F_SETFL, flags | os.O_NONBLOCK)
    try:
        while True:
            os.write(w, b"x" * 4096)
    except BlockingIOError:
        pass
    fcntl.fcntl(w, fcntl.F_SETFL, flags)            # blocking again, as a child's stderr would be
    return r, w


def record(msg, *args, level=logging.WARNING):
    return logging.LogRecord("pathtrackd", level, __file__, 1, msg, args, None)


def test_rate_limit_passes_a_burst_then_says_how_many_it_suppressed():
    t = [0.0]
    limit = log_sink.RateLimit(burst=5, window_s=10.0, clock=lambda: t[0])
    passed = [limit.filter(record("cycle started %.0f ms late", i)) for i in range(1000)]
    assert sum(passed) == 5 and passed[:5] == [True] * 5 and limit.suppressed == 995
    assert limit.filter(record("another template"))            # per template
    t[0] = 10.0
    r = record("cycle started %.0f ms late", 7)
    assert limit.filter(r)
    assert r.getMessage() == "cycle started 7 ms late (995 similar messages suppressed in the last 10 s)"


def test_writer_gives_up_on_a_full_pipe_and_counts():
    r, w = full_pipe()
    writer = log_sink.NonBlockingFdHandler(w, write_timeout_s=0.05)
    t0 = time.monotonic()
    assert not any(writer.write(f"line {i}") for i in range(10))
    assert time.monotonic() - t0 < 2.0 and writer.dropped == 10
    os.read(r, 65536 * 4)                                      # the reader reads: lines get through
    assert writer.write("after")
    os.close(r), os.close(w)


def test_logging_into_a_full_pipe_never_waits_in_the_caller():
    r, w = full_pipe()
    pipe = log_sink.LogPipeline(w, logging.INFO, "%(message)s", queue_size=100, burst=10**9)
    pipe.start()
    try:
        log = logging.getLogger("pathtrackd.test")
        worst = 0.0
        for i in range(5000):
            t0 = time.perf_counter()
            log.warning("cycle %d", i)
            worst = max(worst, time.perf_counter() - t0)
        counts = pipe.counts()
        assert counts["queue_full"] > 4000                      # lost and counted, not waited for
        assert worst < 0.05, worst                              # a blocking write would be for ever
    finally:
        before = list(logging.getLogger().handlers)
        pipe.stop(timeout_s=0.5)
        assert pipe.handler in before and pipe.handler not in logging.getLogger().handlers   # given back
        os.close(r), os.close(w)


def test_daemon_with_a_full_stderr_pipe_runs_and_stops_on_sigterm(tmp_path):
    sock, sock_path = notify_socket(tmp_path)
    cfg = tmp_path / "vehicle.toml"
    cfg.write_text(f'[can]\ninterface = "virtual"\nchannel = "fullpipe"\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\nmulticast_scouting = false\n'
                   f'[daemon]\nrt_priority = 0\nlock_memory = false\n')
    r, w = full_pipe()
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path))
    proc = subprocess.Popen([sys.executable, "-m", "pathtrackd.cli", "run", "--config", str(cfg)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=w, text=True)
    os.close(w)
    try:
        got = notify_messages(sock, lambda got: got.count("WATCHDOG=1") >= 3, 30.0)     # the loop runs
        assert got and got[0] == "READY=1" and got.count("WATCHDOG=1") >= 3, got
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)                  # before the fix: hung for ever
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(r)
    assert proc.returncode == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["log_lines_lost"]["not_written"] >= 1     # "ready" and the warning could not be written
