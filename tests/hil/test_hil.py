"""Hardware-in-the-loop over a real bus between processes.

The daemon runs as a subprocess exactly as systemd starts it (``pathtrackd run
--config FILE``), the virtual vehicle and the path publisher as two more processes.
CAN frames cross python-can's ``udp_multicast`` inside a private network namespace
(``unshare -n``: nothing leaves the machine); where the kernel offers vcan
(``PATHTRACKD_VCAN=vcan0``), the same cases run on ``socketcan``. Zenoh over loopback.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HARNESS = Path(__file__).with_name("harness.py")
ROOT = Path(__file__).resolve().parents[2]


def _netns_available() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"], capture_output=True)
    return probe.returncode == 0


NETNS = _netns_available()
VCAN = os.environ.get("PATHTRACKD_VCAN", "")

BUSES = [pytest.param("udp_multicast", marks=pytest.mark.skipif(not NETNS, reason="no network namespaces (unshare -n)")),
         pytest.param("socketcan", marks=pytest.mark.skipif(not VCAN, reason="no vcan here (set PATHTRACKD_VCAN=vcan0)"))]


def harness(case: str, interface: str, *extra: str, timeout: float = 180.0) -> dict:
    cmd = [sys.executable, str(HARNESS), "--case", case, "--interface", interface, *extra]
    if interface == "udp_multicast":
        cmd = ["unshare", "-n", *cmd]
    else:
        cmd += ["--channel", VCAN]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert "daemon" in res and "vehicle" in res, res
    return res


@pytest.mark.parametrize("interface", BUSES)
def test_double_lane_change_tracked_across_processes(interface):
    res = harness("dlc", interface)
    v, d = res["vehicle"], res["daemon"]
    assert d["modes"][:2] == ["STANDBY", "ACTIVE"] and "FAULT" not in d["modes"]
    assert v["in_control_cycles"] > 0.9 * v["cycles"]
    assert v["max_lateral_error_m"] < 0.15 and v["max_heading_error_rad"] < 0.1     # the simulator's bounds
    assert not d["rejected_frames"] and d["lost_frames"] < 0.01 * 5 * v["cycles"]
    assert abs(d["mass_estimate_kg"] / v["mass_true_kg"] - 1) < 0.02
    assert res["daemon_rc"] == 0


@pytest.mark.parametrize("interface", BUSES)
def test_publisher_killed_degrades_then_hands_back(interface):
    res = harness("publisher_killed", interface)
    d, v = res["daemon"], res["vehicle"]
    i = d["modes"].index("ACTIVE")
    assert d["modes"][i + 1:i + 3] == ["DEGRADED", "STANDBY"]
    assert v["last_steer_request"] is False
    assert any("ACTIVE -> DEGRADED (path_stale)" in line for line in res["daemon_log"])
    assert any("DEGRADED -> STANDBY (path_stale)" in line for line in res["daemon_log"])


@pytest.mark.parametrize("interface", BUSES)
def test_sigterm_stops_cleanly_within_one_second(interface):
    res = harness("sigterm", interface)
    assert res["daemon_rc"] == 0 and res["stop_s"] < 1.0
    assert res["vehicle"]["last_steer_request"] is False          # final STEER_COMMAND released the wheel
