"""HIL harness, run INSIDE a private network namespace (``unshare -n``) by tests/hil/test_hil.py.

Brings up ``lo`` with multicast, starts the daemon exactly as systemd does
(``pathtrackd run --config FILE``), the virtual vehicle and the path publisher as
separate processes, CAN frames over python-can ``udp_multicast`` (group
239.74.163.2), Zenoh over 127.0.0.1. Prints one JSON object with what it measured.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

GROUP, PORT, ZPORT = "239.74.163.2", 43113, 17447


def sh(*cmd):
    subprocess.run(cmd, check=True, capture_output=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", choices=["dlc", "publisher_killed", "sigterm", "sighup", "kill_restart", "big_puts"], required=True)
    ap.add_argument("--interface", default="udp_multicast")
    ap.add_argument("--channel", default=GROUP)
    ap.add_argument("--duration", type=float)
    ap.add_argument("--scenario", default="dlc", choices=["dlc", "roundabout", "mass"])
    ap.add_argument("--inject", action="append", default=[], help="passed to the virtual vehicle")
    ap.add_argument("--path-rate", type=float, default=10.0, help="path messages per second")
    ap.add_argument("--hog", type=int, default=0, help="CPU-burning processes to run beside (overload)")
    ap.add_argument("--hog-memory-mb", type=int, default=0, help="memory each hog allocates and keeps touching")
    ap.add_argument("--rt-priority", type=int, default=50, help="daemon.rt_priority (0 = SCHED_OTHER)")
    ap.add_argument("--record", metavar="DIR", help="the daemon records the drive to MCAP files in DIR")
    ap.add_argument("--stage-timing", action="store_true", help="the daemon times its cycle's stages (exit summary)")
    ap.add_argument("--cycle-start", choices=["inputs", "timer"], help="daemon.cycle_start (default: the config's)")
    ap.add_argument("--cycle-start-slack-s", type=float, help="daemon.cycle_start_slack_s (default: the config's)")
    ap.add_argument("--plant-model", choices=["own", "mb"], default="own", help="the virtual vehicle's plant")
    ap.add_argument("--sensors", choices=["rtk", "field"], default="rtk", help="the virtual vehicle's sensors")
    ap.add_argument("--seed", type=int, default=0, help="the virtual vehicle's seed")
    ap.add_argument("--command-timing", choices=["step", "arrival"], default="step",
                    help="the virtual vehicle's command timing (sim/virtual_vehicle.py)")
    args = ap.parse_args()
    if args.interface == "udp_multicast":
        sh("ip", "link", "set", "lo", "up")
        sh("ip", "link", "set", "lo", "multicast", "on")
        sh("ip", "route", "add", "239.0.0.0/8", "dev", "lo")
    py = sys.executable
    bindir = os.path.dirname(py)
    opts = [f"--option=port={PORT}"] if args.interface == "udp_multicast" else []
    with tempfile.TemporaryDirectory() as tmp:
        cfg = os.path.join(tmp, "vehicle.toml")
        with open(cfg, "w") as fh:
            fh.write(f'[can]\ninterface = "{args.interface}"\nchannel = "{args.channel}"\n')
            if args.interface == "udp_multicast":
                fh.write(f"options = {{ port = {PORT} }}\n")
            fh.write(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{ZPORT}"]\nmulticast_scouting = false\n')
            fh.write(f'[daemon]\nstate_file = "{os.path.join(tmp, "state.json")}"\nstate_save_period_s = 1.0\n'
                     f'rt_priority = {args.rt_priority}\n')
            if args.cycle_start:
                fh.write(f'cycle_start = "{args.cycle_start}"\n')
            if args.cycle_start_slack_s is not None:
                fh.write(f'cycle_start_slack_s = {args.cycle_start_slack_s}\n')
        # a hog ends when the harness does, however it ends (a killed test run left two
        # burning both cores for 20 minutes): it watches its parent
        # (it is given the harness's pid: one whose harness died at once would read its
        # parent as init and burn on)
        hog_code = ("import os\nparent = {pid}\nb = bytearray({mb} * 1024 * 1024)\n"
                    "while os.getppid() == parent:\n"
                    "    for i in range(0, len(b), 4096): b[i] = (b[i] + 1) % 256\n"
                    "    x = sum(range(100000))\n").format(mb=args.hog_memory_mb, pid=os.getpid())
        hogs = [subprocess.Popen([py, "-c", hog_code]) for _ in range(args.hog)]
        t0 = time.monotonic()
        steal_at_start = cpu_steal_s()
        record = (["--record", args.record] if args.record else []) + (["--stage-timing"] if args.stage_timing else [])
        start_daemon = lambda: subprocess.Popen([os.path.join(bindir, "pathtrackd"), "run", "--config", cfg, *record],
                                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        daemon = start_daemon()
        time.sleep(1.5)
        if daemon.poll() is not None:
            print(json.dumps({"error": "daemon exited", "stderr": daemon.stderr.read()[-2000:]}))
            return 1
        publisher = subprocess.Popen([py, "-m", "pathtrackd.sim.path_publisher", "--scenario", args.scenario,
                                      "--connect", f"tcp/127.0.0.1:{ZPORT}", "--rate", str(args.path_rate)],
                                     stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)
        vehicle_cmd = [py, "-m", "pathtrackd.sim.virtual_vehicle", "--scenario", args.scenario, "--interface", args.interface,
                       "--channel", args.channel, "--plant-model", args.plant_model, "--sensors", args.sensors,
                       "--seed", str(args.seed), "--command-timing", args.command_timing, *opts]
        if args.duration:
            vehicle_cmd += ["--duration", str(args.duration)]
        vehicle_cmd += [f"--inject={spec}" for spec in args.inject]
        if args.case == "kill_restart":
            # while the killed daemon restarts (6-8 s on a loaded machine) the safety driver holds
            # the lane, as on the road: the unsteered van drifted over 1 m on the straight at 20 m/s
            # and the restarted daemon rightly waited (lateral_error), which judged the machine's load
            vehicle_cmd += ["--safety-driver", "1.0"]
        vehicle = subprocess.Popen(vehicle_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        result = {"case": args.case, "interface": args.interface}
        if args.case == "publisher_killed":
            time.sleep(10.0)
            publisher.kill()
            result["publisher_killed_after_s"] = time.monotonic() - t0
        if args.case == "big_puts":
            time.sleep(8.0)                                  # mid-drive, in control
            t_put = time.monotonic()
            putter = subprocess.run([py, "-c", BIG_PUTTER, f"tcp/127.0.0.1:{ZPORT}", "pathtrack/ev18/plan/path"],
                                    capture_output=True, text=True, timeout=120)
            result["big_puts"] = {"rc": putter.returncode, "stderr": putter.stderr[-1000:],
                                  "at_s": t_put - t0, "took_s": time.monotonic() - t_put}
        if args.case == "kill_restart":
            time.sleep(12.0)                                 # mid-drive, the estimate has converged
            daemon.kill()                                    # SIGKILL: no chance to save on the way out
            daemon.wait()
            with open(os.path.join(tmp, "state.json")) as fh:
                result["state_before_kill"] = json.load(fh)
            daemon = start_daemon()                          # as systemd's Restart=on-failure would
            result["restarted_after_s"] = time.monotonic() - t0
        if args.case in ("sigterm", "sighup"):
            time.sleep(6.0)
            t_kill = time.monotonic()
            daemon.send_signal(signal.SIGHUP if args.case == "sighup" else signal.SIGTERM)
            rc = daemon.wait(timeout=10)
            result["stop_s"] = time.monotonic() - t_kill
            result["daemon_rc"] = rc
            time.sleep(0.3)
            vehicle.send_signal(signal.SIGTERM)
        out_v, err_v = vehicle.communicate(timeout=(args.duration or 60.0) + 120.0)
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            t_kill = time.monotonic()
            result["daemon_rc"] = daemon.wait(timeout=10)
            result.setdefault("stop_s", time.monotonic() - t_kill)
        out_d, err_d = daemon.communicate()
        publisher.kill()
        publisher.wait()
        for hproc in hogs:
            hproc.kill()
            hproc.wait()
        try:
            result["vehicle"] = json.loads(out_v.strip().splitlines()[-1])
        except (IndexError, ValueError):
            result["vehicle_error"] = err_v[-2000:]
        try:
            result["daemon"] = json.loads(out_d.strip().splitlines()[-1])
        except (IndexError, ValueError):
            result["daemon_error"] = err_d[-2000:]
        result["daemon_log"] = [l for l in err_d.splitlines() if "mode" in l or "realtime" in l or "state" in l][-20:]
        result["udp_receive_buffer_errors"] = udp_receive_buffer_errors()
        steal = cpu_steal_s()
        result["cpu_steal_s"] = ([round(b - a, 2) for a, b in zip(steal_at_start, steal)]
                                 if steal and steal_at_start else None)
        result["wall_s"] = round(time.monotonic() - t0, 2)          # the span the steal was taken over
        print(json.dumps(result))
    return 0


# A peer on the daemon's Zenoh endpoint (same host, shared memory on as by default) puts a
# 100 MB payload and a valid 1,000,000-point path (about 26 MB of JSON), then one of
# path_max_bytes + 1 KiB: the first two are over Zenoh's receive limit (dropped inside Zenoh;
# the daemon takes no shared memory), the third gets past Zenoh and meets the length check.
BIG_PUTTER = r"""
import json, sys, time
import numpy as np, zenoh
from pathtrackd.drivers.path_message import path_to_message
endpoint, key = sys.argv[1], sys.argv[2]
conf = zenoh.Config()
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
# BLOCK: a put waits for room in the send queue; the default (DROP) lost the valid path behind
# the 30 MB one on a loaded machine, at the sender, which is not what the test is about
pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
deadline = time.monotonic() + 10
while not pub.matching_status.matching and time.monotonic() < deadline:
    time.sleep(0.05)
x = np.arange(1_000_000) * 0.1
pub.put(b"x" * (100 * 1024 * 1024))
time.sleep(1.0)
pub.put(path_to_message(x, np.zeros_like(x), 10**9, time.time()))
time.sleep(1.0)
pub.put(b"x" * (2 * 1024 * 1024 + 1024))
time.sleep(1.0)
session.close()
"""


def cpu_steal_s() -> list[float] | None:
    """Per-CPU time (s) the hypervisor ran something else while this machine's CPU wanted to run
    (the ``steal`` column of /proc/stat): a stall no scheduling inside the guest can prevent."""
    try:
        with open("/proc/stat") as fh:
            rows = [line.split() for line in fh if line.startswith("cpu") and line[3].isdigit()]
        hz = os.sysconf("SC_CLK_TCK")
        return [int(r[8]) / hz for r in rows]
    except (OSError, ValueError, IndexError):
        return None


def udp_receive_buffer_errors() -> int | None:
    """Datagrams this network namespace dropped because a socket's receive buffer was full
    (``Udp: RcvbufErrors`` of /proc/net/snmp): frames udp_multicast lost, not the daemon."""
    try:
        with open("/proc/net/snmp") as fh:
            rows = [line.split() for line in fh if line.startswith("Udp:")]
        return int(rows[1][rows[0].index("RcvbufErrors")])
    except (OSError, ValueError, IndexError):
        return None


if __name__ == "__main__":
    sys.exit(main())
