"""``pathtrackd run`` as a process: sd_notify over a real socket, signals, exit codes."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from helpers import free_port, notify_messages, notify_socket

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "pathtrackd.cli"]


def write_config(tmp_path, **sections):
    f = tmp_path / "vehicle.toml"
    lines = []
    for section, values in sections.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    f.write_text("\n".join(lines) + "\n")
    return f


def test_ready_watchdog_stopping_and_clean_exit(tmp_path):
    sock, sock_path = notify_socket(tmp_path)
    cfg = write_config(tmp_path, can={"interface": "virtual", "channel": "notify-test"},
                       zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"], "multicast_scouting": False},
                       daemon={"rt_priority": 0, "lock_memory": False})
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path))
    proc = subprocess.Popen(EXE + ["run", "--config", str(cfg)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    got = notify_messages(sock, lambda got: got.count("WATCHDOG=1") >= 5, 8.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    try:
        while True:
            got.append(sock.recv(4096).decode().split("\n")[0])
    except socket.timeout:
        pass
    assert proc.returncode == 0, err[-2000:]
    assert got[0] == "READY=1" and got.count("WATCHDOG=1") >= 5 and got[-1] == "STOPPING=1"
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["mode"] == "INIT" and summary["cycles"] > 0        # no chassis on this bus: never leaves INIT
    # this file has no [vehicle]: the daemon says so once, after start-up succeeded
    warned = [line for line in err.splitlines() if "vehicle parameters to the built-in EV18 defaults" in line]
    assert len(warned) == 1 and "cornering_stiffness_front_npr" in warned[0]


def test_a_stop_during_start_up_is_a_clean_exit_with_nothing_sent(tmp_path, capsys):
    """A real SIGHUP to this process while the daemon has not started (on a loaded machine the
    imports and the warm-up take seconds, and the HIL harness's signal came before the handler:
    the daemon died of it, rc -1). `pathtrackd run` installs the handler before its heavy
    imports; then the start-up ends at the next step: exit 0, one line that says so, no READY."""
    import pathtrackd.daemon.daemon as d
    from pathtrackd.daemon.config import load_config
    from pathtrackd.daemon.stop import STOP_SIGNALS, StopRequest
    cfg = load_config(write_config(tmp_path, can={"interface": "virtual", "channel": f"early-{free_port()}"},
                                   zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"], "multicast_scouting": False},
                                   daemon={"rt_priority": 0, "lock_memory": False}), environ={})
    handlers = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    sock, sock_path = notify_socket(tmp_path)
    os.environ["NOTIFY_SOCKET"] = str(sock_path)
    try:
        stop = StopRequest().install()
        os.kill(os.getpid(), signal.SIGHUP)     # the default action would end this test process
        assert stop.requested and stop.signum == signal.SIGHUP
        assert d.run_daemon(cfg, stop=stop) == 0
    finally:
        del os.environ["NOTIFY_SOCKET"]
        for s, h in handlers.items():
            signal.signal(s, h)
    assert "stopped during start-up (signal 1): nothing was sent" in capsys.readouterr().err
    assert "READY=1" not in notify_messages(sock, lambda got: False, 0.3)


def test_unusable_can_interface_exits_2_before_any_frame(tmp_path):
    cfg = write_config(tmp_path, can={"interface": "socketcan", "channel": "nonexistent0"})
    out = subprocess.run(EXE + ["run", "--config", str(cfg)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "can.interface=socketcan channel=nonexistent0" in lines[0]


def test_missing_dbc_exits_2(tmp_path):
    cfg = write_config(tmp_path, can={"interface": "virtual", "channel": "x", "dbc_file": "/nonexistent/x.dbc"})
    out = subprocess.run(EXE + ["run", "--config", str(cfg)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.strip().startswith("pathtrackd: can.dbc_file:")
    assert len(out.stderr.strip().splitlines()) == 1


def test_bad_override_exits_2(tmp_path):
    cfg = write_config(tmp_path, can={"interface": "virtual", "channel": "x"})
    out = subprocess.run(EXE + ["run", "--config", str(cfg), "--can-option", "novalue"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--can-option 'novalue': expected KEY=VALUE" in out.stderr


def test_missing_zenoh_config_file_exits_2(tmp_path):
    cfg = write_config(tmp_path, can={"interface": "virtual", "channel": "x"},
                       zenoh={"config_file": "/nonexistent/zenoh.json5"})
    out = subprocess.run(EXE + ["run", "--config", str(cfg)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == ["pathtrackd: zenoh.config_file /nonexistent/zenoh.json5: no such file"]


def test_a_start_up_failure_past_the_resources_exits_2_and_does_not_hang(tmp_path, monkeypatch):
    """Issue 12: an exception after CAN and Zenoh were open (then: cpu_affinity [-1]) left
    Zenoh's threads holding the process for 10 minutes. The failure is stood in for by
    patching apply_realtime to raise (a mock, said so: no config can reach it any more)."""
    import threading

    import pathtrackd.daemon.daemon as d
    from pathtrackd.daemon.config import load_config
    cfg = load_config(write_config(tmp_path, can={"interface": "virtual", "channel": f"startup-{free_port()}"},
                                   zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"], "multicast_scouting": False},
                                   daemon={"rt_priority": 0, "lock_memory": False}), environ={})

    def boom(*_):
        raise ValueError("negative CPU number")
    monkeypatch.setattr(d, "apply_realtime", boom)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    before = {t.name for t in threading.enumerate()}
    t0 = time.monotonic()
    try:
        assert d.run_daemon(cfg) == 2
    finally:
        for s, h in handlers.items():          # run_daemon installed the daemon's own
            signal.signal(s, h)
    assert time.monotonic() - t0 < 20.0
    time.sleep(1.0)
    left = [t for t in threading.enumerate() if t.name not in before and not t.daemon]
    assert not left, left                     # nothing that would keep the process alive


_NICE_PROBE = """
import json, os, threading
from pathtrackd.daemon.realtime import favour_helper_threads
started, hold = threading.Event(), threading.Event()
later = {}
def helper():
    started.set()
    hold.wait()
    t = threading.Thread(target=lambda: later.update(nice=os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
    t.start(); t.join()
h = threading.Thread(target=helper); h.start(); started.wait()
said = favour_helper_threads(NICE)
me = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
helper_nice = os.getpriority(os.PRIO_PROCESS, h.native_id)
hold.set(); h.join()
print(json.dumps({"said": said, "loop": me, "helper": helper_nice, "started_by_helper": later["nice"]}))
"""


def test_the_loops_helper_threads_get_the_nice_value_and_pass_it_on():
    """The interpreter-lock inversion fix (daemon/realtime.py): every thread but the loop gets
    the nice value, and a thread one of them starts later inherits it. In a child process so
    this interpreter's threads keep theirs; a positive value, which needs no privilege (the
    daemon uses -10 with CAP_SYS_NICE)."""
    out = subprocess.run([sys.executable, "-c", _NICE_PROBE.replace("NICE", "7")], capture_output=True,
                         text=True, timeout=60, check=True)
    got = json.loads(out.stdout)
    base = os.nice(0)
    assert got["loop"] == base, got
    assert got["helper"] == 7 and got["started_by_helper"] == 7, got
    assert re.fullmatch(r"nice 7 on (\d+) of \1 other threads", got["said"]), got      # none refused
