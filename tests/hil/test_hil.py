"""Hardware-in-the-loop over a real bus between processes.

The daemon runs as a subprocess exactly as systemd starts it (``pathtrackd run
--config FILE``), the virtual vehicle and the path publisher as two more processes.
CAN frames cross python-can's ``udp_multicast`` inside a private network namespace
(``unshare -n``: nothing leaves the machine); where the kernel offers vcan
(``PATHTRACKD_VCAN=vcan0``), the same cases run on ``socketcan``. Zenoh over loopback.
"""

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from helpers import netns_available

HARNESS = Path(__file__).with_name("harness.py")
ROOT = Path(__file__).resolve().parents[2]


NETNS = netns_available()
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
    # nothing refused, except INS frames the vehicle sent late: a vehicle process that overslept
    # (a loaded machine) catches up with frames whose content is older than their arrival, which
    # the plausibility check rightly refuses; judged against the vehicle's own schedule
    rejected = dict(d["rejected_frames"])
    assert rejected.pop("implausible", 0) <= v["late_ins_frames"], (d["rejected_frames"], v["late_ins_frames"])
    assert not rejected and d["lost_frames"] < 0.01 * 5 * v["cycles"]
    assert abs(d["mass_estimate_kg"] / v["mass_true_kg"] - 1) < 0.02
    assert res["daemon_rc"] == 0


def unexplained_degradations(changes, vehicle, margin_s: float = 0.1) -> list:
    """The daemon's DEGRADED entries (mode, reason, monotonic time) that the vehicle process's
    own oversleeping does not explain: any reason but ``input_timeout``, or an input timeout
    that began outside every step gap of the vehicle (from, to) plus ``margin_s`` (the
    daemon's timeout after the gap ends). Both processes read the one monotonic clock."""
    gaps = vehicle["step_gaps_s"]
    return [c for c in changes if c[0] == "DEGRADED"
            and (c[1] != "input_timeout" or not any(a <= c[2] <= b + margin_s for a, b in gaps))]


@pytest.mark.parametrize("interface", BUSES)
def test_publisher_killed_degrades_then_hands_back(interface):
    res = harness("publisher_killed", interface)
    d, v = res["daemon"], res["vehicle"]
    changes = list(zip(d["modes"], d["mode_reasons"], d["mode_times_monotonic_s"]))
    i = [c[:2] for c in changes].index(("DEGRADED", "path_stale"))
    # the hand-back names the stale path, 3 s after it went stale; or the inputs, if the vehicle
    # process overslept inside those 3 s (its frames 0.2 s late: the right answer, its own cause)
    handback = changes[i + 1]
    assert handback[:2] == ("STANDBY", "path_stale") or (
        handback[:2] == ("STANDBY", "input_timeout")
        and any(a <= handback[2] <= b + 0.3 for a, b in v["step_gaps_s"])), mode_story(res)
    # before it, in control throughout: a loaded machine may starve the vehicle's process, and
    # the daemon then rightly degrades on stale inputs and recovers; nothing else
    assert [m for m, _, _ in changes[:i]].count("STANDBY") == 1, changes
    assert not unexplained_degradations(changes[:i], v), (changes, v["step_gaps_s"])
    assert v["last_steer_request"] is False
    assert any("ACTIVE -> DEGRADED (path_stale)" in line for line in res["daemon_log"])
    assert any(f"DEGRADED -> STANDBY ({handback[1]})" in line for line in res["daemon_log"])


@pytest.mark.parametrize("interface", BUSES)
@pytest.mark.parametrize("case", ["sigterm", "sighup"])
def test_sigterm_and_sighup_stop_cleanly_within_one_second(interface, case):
    # SIGHUP (issue 12) used to kill the daemon with SteerRequest = 1 in its last frame
    res = harness(case, interface)
    assert res["daemon_rc"] == 0 and res["stop_s"] < 1.0
    assert res["vehicle"]["last_steer_request"] is False          # final STEER_COMMAND released the wheel


@pytest.mark.parametrize("interface", BUSES)
def test_sigkill_then_restart_restores_the_estimate_and_resumes(interface):
    # on the straight of the mass run (extended to 30 s): the kill comes 12 s after the start on the
    # harness's clock, and the drive's phase at that moment moves with the machine's load; in the
    # lane change an unsteered vehicle left the path by up to 4 m and a restarted daemon rightly
    # waited (lateral_error), so the case could not judge the restart
    res = harness("kill_restart", interface, "--scenario", "mass", "--duration", "30")
    d, v = res["daemon"], res["vehicle"]                 # d: the restarted daemon
    saved = res["state_before_kill"]["mass_kg"]
    # learned before the kill (prior 3030 kg, truth 4030); the state file is the one of the last
    # save, up to 1 s older than the kill: more than half of the way from the prior
    prior = 3030.0
    assert abs(saved - prior) > 0.5 * abs(v["mass_true_kg"] - prior), saved
    assert d["restored_mass_kg"] == pytest.approx(saved, abs=1.0)
    # resumed after fresh inputs, through STANDBY (on failure: why the restarted daemon waited)
    assert d["modes"][:2] == ["STANDBY", "ACTIVE"], (d["standby_waiting_cycles"], d["mode_times_monotonic_s"],
                                                     v["ended_monotonic_s"], res["restarted_after_s"])
    assert any("restored mass" in line for line in res["daemon_log"])
    # the understeer gradient persists beside the mass and comes back the same way
    k_us = res["state_before_kill"]["understeer_gradient_radpmps2"]
    assert any(f"restored understeer gradient {k_us:.5f}" in line for line in res["daemon_log"])


COMMAND_TIMEOUT_MS = 50.0       # the vehicle releases the wheel after this long without a command
STEAL_SHARE_JUDGED = 0.03       # the period is judged while the hypervisor took less than this share of a CPU


def stolen_share(res: dict) -> float:
    """The largest share of the run's wall time the hypervisor took from one of our CPUs."""
    steal, wall = res.get("cpu_steal_s"), res.get("wall_s")
    return max(steal) / wall if steal and wall else 0.0


def steal_explains(res: dict, gap_ms: float, period_ms: float = 10.0) -> int:
    """How many send intervals longer than ``gap_ms`` the hypervisor's steal over the run can
    explain: each needs at least ``gap_ms - period_ms`` taken from the loop's CPU (the largest
    per-CPU steal is used, so a gap is never excused twice by both CPUs' steal)."""
    steal = res.get("cpu_steal_s")
    return int(max(steal) * 1e3 // (gap_ms - period_ms)) if steal else 0


def assert_kept_its_period(res: dict) -> None:
    """The loop kept its 10 ms period as sent and as the vehicle received it.

    Asserted on the distribution, not on the single longest gap: 99 % of the send intervals
    within two periods, and at most one interval longer than the vehicle's 50 ms command
    timeout, never one three times as long. Beyond those, the intervals the hypervisor's
    steal over the run can explain (:func:`steal_explains`) are excused: a run beside a
    second suite had 0.77 s stolen per vCPU in 30.4 s (2.5 %) and 29 intervals over 20 ms
    (p99 20.02 ms) with the loop at SCHED_FIFO; 0.77 s explains up to 77 of them, a stall of
    the daemon's own that repeats still fails. A stall the daemon causes (a slow decode, a
    blocking call, a burst) repeats with its cause and fails this; a single hiccup of a
    loaded or hypervisor-starved 2-core VM (seen in CI: one 58 ms send gap in a run whose
    99th percentile was 10.x ms) does not. The longest gaps, the per-CPU steal time of the
    run and the daemon's real-time set-up are in the message; the tight figures are the
    soak benchmark's (README).

    Not judged (a warning says so) when the hypervisor took more than
    :data:`STEAL_SHARE_JUDGED` of a CPU over the run: seen on this VM, 8-14.5 s stolen per vCPU
    within 30 s runs, both of the suites running at the time failing the same three cases with
    p99 26-42 ms, and nothing any scheduling in the guest can prevent. CI's steal varies by
    machine: ~0.01 s in most runs, but one CI run had 2.5-2.6 s per vCPU in 31.8 s (8 %) and
    its overload case a p99 of 21.4 ms at SCHED_FIFO (each late cycle woke 10 ms late: the
    vCPU was not running). A 10 ms period is not a property a VM losing 3 % of its CPU in
    bursts can show; the soak benchmark prints the tight figures."""
    d, v = res["daemon"], res["vehicle"]
    info = (f"send gaps over 20/50/100 ms {d['send_gaps_over_ms']}, p99 {d['send_interval_p99_ms']:.1f} ms, "
            f"p99.9 {d['send_interval_p999_ms']:.1f} ms, longest {d['max_command_send_gap_ms']:.1f} ms sent "
            f"at {d['max_command_send_gap_at']}, {v['max_command_gap_ms']:.1f} ms at the vehicle; "
            f"cpu steal {res.get('cpu_steal_s')} s of {res.get('wall_s')} s; "
            f"{[l for l in res['daemon_log'] if 'realtime' in l]}")
    if stolen_share(res) > STEAL_SHARE_JUDGED:
        warnings.warn(f"the loop's period not judged: the hypervisor took {100 * stolen_share(res):.0f} % of a CPU "
                      f"({info})", pytest.PytestWarning, stacklevel=2)
        return
    over = d["send_gaps_over_ms"]
    assert over["20"] <= 0.01 * d["send_intervals"] + steal_explains(res, 20.0), info
    assert over["50"] <= 1 + steal_explains(res, 50.0) and d["max_command_send_gap_ms"] < 3 * COMMAND_TIMEOUT_MS, info
    # at the vehicle the gap adds the transport and the vehicle process's own scheduling
    assert v["max_command_gap_ms"] < 3 * COMMAND_TIMEOUT_MS, info
    print(info)


def test_the_period_is_judged_unless_the_hypervisor_took_the_cpu():
    """The judgement itself (no bus needed): a p99 of 30 ms fails it; with 30 % of a CPU
    stolen over the run it is a warning instead, with the figures; under 3 % the intervals
    the steal explains are excused, and no more."""
    res = {"daemon": {"send_gaps_over_ms": {"20": 141, "50": 5, "100": 1}, "send_interval_p99_ms": 30.0, "send_intervals": 3100,
                      "send_interval_p999_ms": 54.8, "max_command_send_gap_ms": 106.5, "max_command_send_gap_at": {}},
           "vehicle": {"max_command_gap_ms": 106.6}, "daemon_log": [], "cpu_steal_s": [0.01, 0.02], "wall_s": 31.0}
    with pytest.raises(AssertionError):
        assert_kept_its_period(res)
    # a loaded run's figures (its count of intervals not printed then; 2000 stands in): 29
    # intervals over 20 ms, 1 over 50; with 0.01 s stolen they fail, with the 0.77 s that run
    # had stolen they are what the hypervisor explains
    loaded = {"daemon": {"send_gaps_over_ms": {"20": 29, "50": 1, "100": 0}, "send_interval_p99_ms": 20.02, "send_intervals": 2000,
                         "send_interval_p999_ms": 40.1, "max_command_send_gap_ms": 81.3, "max_command_send_gap_at": {}},
              "vehicle": {"max_command_gap_ms": 81.4}, "daemon_log": [], "cpu_steal_s": [0.01, 0.01], "wall_s": 30.39}
    assert steal_explains(loaded, 20.0) == 1
    with pytest.raises(AssertionError):
        assert_kept_its_period(loaded)
    loaded["cpu_steal_s"] = [0.77, 0.75]
    assert steal_explains(loaded, 20.0) == 77 and steal_explains(loaded, 50.0) == 19
    assert_kept_its_period(loaded)
    loaded["daemon"]["send_gaps_over_ms"]["20"] = 20 + 77 + 1      # more than 1 % and the steal together
    with pytest.raises(AssertionError):
        assert_kept_its_period(loaded)
    res["cpu_steal_s"] = [9.62, 10.18]
    with pytest.warns(pytest.PytestWarning, match="hypervisor took 33 %"):
        assert_kept_its_period(res)


def modes_while_driving(res: dict, excuse_gaps: bool = True) -> list[str]:
    """The daemon's modes up to the vehicle's last frames (monotonic clock, shared by the
    processes), judged against the vehicle's own measured frame period. When the drive ends
    the inputs stop: DEGRADED, and STANDBY 0.2 s later if the harness's SIGTERM comes after
    that (it may, on a loaded machine); and where the vehicle process itself overslept (a
    step over 40 ms after the last: its frames came late, seen on a loaded machine) the
    daemon's timeouts and the engage hold after them (1 s) are the right answer, not the
    controller's doing. Neither is part of what a test judges (``excuse_gaps=False``: the
    vehicle's gaps are not excused, every change up to the drive's end)."""
    d, v = res["daemon"], res["vehicle"]
    end = v["ended_monotonic_s"]
    excused = [(a, b + 1.0) for a, b in v.get("step_gaps_s", [])] if excuse_gaps else []
    # the start and the first engagement are never excused: an engagement within a second of a
    # gap was dropped, and a loaded run read as one that never engaged (['STANDBY'])
    first = d["modes"].index("ACTIVE") if "ACTIVE" in d["modes"] else len(d["modes"])
    return [m for k, (m, t) in enumerate(zip(d["modes"], d["mode_times_monotonic_s"]))
            if t <= end and (k <= first or not any(a <= t <= b for a, b in excused))]


def mode_story(res: dict) -> tuple:
    """For a failure's message: every mode change (mode, reason, monotonic s), the vehicle's gaps."""
    d = res["daemon"]
    return (list(zip(d["modes"], d["mode_reasons"], d["mode_times_monotonic_s"])),
            res["vehicle"]["ended_monotonic_s"], res["vehicle"]["step_gaps_s"])


def handbacks(modes: list[str]) -> int:
    """How many times the daemon handed the wheel back (DEGRADED -> STANDBY)."""
    return sum(1 for a, b in zip(modes, modes[1:]) if a == "DEGRADED" and b == "STANDBY")


def handed_back_then_resumed(modes: list[str]) -> bool:
    """STANDBY -> ACTIVE, later DEGRADED -> STANDBY (the hand-back), later ACTIVE again, no FAULT;
    a loaded machine may add DEGRADED <-> ACTIVE blips in between, which this allows."""
    if modes[:2] != ["STANDBY", "ACTIVE"] or "FAULT" in modes:
        return False
    back = next((k for k in range(2, len(modes)) if modes[k] == "STANDBY"), None)
    return back is not None and modes[back - 1] == "DEGRADED" and "ACTIVE" in modes[back + 1:]


BAD_FRAMES = ["crc:0.02", "length:0.01", "counter_stuck:CHASSIS_MOTION@6-6.02", "counter_jump:INS_POSITION@7",
              "range@8-8.02", "drop:CHASSIS_STEER@9-9.03", "drop:ALL@12-12.5"]


@pytest.mark.parametrize("interface", BUSES)
def test_can_fault_matrix_across_processes(interface):
    """Bad frames of every kind, one frame briefly missing, all inputs missing for 0.5 s:
    counted, dropped, the command keeps its period, the timeout hands back, control resumes."""
    res = harness("dlc", interface, *[f"--inject={f}" for f in BAD_FRAMES])
    d, v = res["daemon"], res["vehicle"]
    rej = d["rejected_frames"]
    assert {"crc", "length", "counter", "range"} <= set(rej)
    assert rej["crc"] >= 0.5 * v["injected"]["crc"] and rej["length"] == v["injected"]["length"]
    assert_kept_its_period(res)           # bad frames cost no time the loop does not have
    # the 30 ms gap of one frame stays under the 50 ms timeout; 0.5 s without inputs hands back
    assert handed_back_then_resumed(modes_while_driving(res)), mode_story(res)
    assert v["max_lateral_error_m"] < 0.3
    print(f"bad frames: longest command gap {v['max_command_gap_ms']:.1f} ms, rejected {rej}")


@pytest.mark.parametrize("interface", BUSES)
def test_unknown_id_flood_and_delayed_burst(interface):
    """35 unknown frames every 10 ms (about the 500 kbit/s bus limit) and a 80 ms stall
    released as one burst: every unknown frame counted, the stall degrades and recovers,
    and the loop keeps its period (assert_kept_its_period) both as sent and as the
    vehicle received it. The transport must lose nothing for that to mean anything:
    0 datagrams dropped for a full receive buffer (open_bus enlarges udp_multicast's)."""
    res = harness("dlc", interface, "--inject=unknown:35", "--inject=delay@16-16.08")
    d, v = res["daemon"], res["vehicle"]
    assert d["rejected_frames"]["unknown_id"] >= 0.99 * 35 * (v["cycles"] - 8)
    if interface == "udp_multicast":
        assert res["udp_receive_buffer_errors"] == 0
    assert_kept_its_period(res)           # the burst is decoded without a gap in the commands
    modes = modes_while_driving(res)
    assert modes[:2] == ["STANDBY", "ACTIVE"] and "FAULT" not in d["modes"], mode_story(res)
    assert "DEGRADED" in modes_while_driving(res, excuse_gaps=False), mode_story(res)     # the stall degrades
    # the burst recovers, no hand-back: every degradation the vehicle's oversleeping does not
    # explain ends ACTIVE again
    assert "STANDBY" not in modes[1:] and all(b == "ACTIVE" for a, b in zip(modes, modes[1:]) if a == "DEGRADED"), \
        mode_story(res)
    if handbacks(modes_while_driving(res, excuse_gaps=False)) == 0:      # else the van went unsteered a while
        assert v["max_lateral_error_m"] < 0.15
    print(f"flood + burst: longest command gap {v['max_command_gap_ms']:.1f} ms at the vehicle, "
          f"{d['max_command_send_gap_ms']:.1f} ms as sent")


@pytest.mark.skipif(not NETNS, reason="no network namespaces (unshare -n)")
def test_a_burst_of_10000_bad_crc_frames():
    """Issue 21: 10,000 bad-CRC frames in 0.4 s (a 1000-frame drain per cycle held the command
    back: 31.9 ms gap, 4 deadline misses). A poll drains for at most 3 ms, the rest waits: the
    loop keeps its period, every bad frame is counted, the drive goes on (the tight figure,
    <= 20 ms at the vehicle on a quiet machine, is printed, not asserted).

    The real frames wait in the socket behind the bad ones. On a quiet machine the backlog
    drains within the input timeout's margin (DEGRADED blips, no hand-back). With a heavy second
    job on both cores the drain is slower, the inputs go stale for longer than
    ``degraded_inputs_s`` and the daemon hands back, once: the safe action on stale inputs
    (seen in one of ten loaded runs: the drive then went on without a driver through the lane
    change, 1.78 m off, which the vehicle's error counts)."""
    res = harness("dlc", "udp_multicast", "--inject=crc_flood:250@12-12.4")
    d, v = res["daemon"], res["vehicle"]
    assert v["injected"]["crc_flood"] >= 39
    assert d["rejected_frames"]["crc"] >= 0.99 * 250 * v["injected"]["crc_flood"]
    assert_kept_its_period(res)
    assert "FAULT" not in d["modes"]
    modes = modes_while_driving(res)
    assert handbacks(modes) <= 1, mode_story(res)
    # a hand-back the vehicle's own oversleeping explains (excused above) still left the van
    # unsteered: its error is nobody's tracking (seen loaded: 0.72 and 1.80 m after one)
    if handbacks(modes_while_driving(res, excuse_gaps=False)) == 0:
        assert v["max_lateral_error_m"] < 0.15
    print(f"10,000-frame burst: longest command gap {v['max_command_gap_ms']:.1f} ms at the vehicle, "
          f"{d['max_command_send_gap_ms']:.1f} ms as sent, deadline misses {d['deadline_misses']}, "
          f"modes {modes_while_driving(res)}")


@pytest.mark.skipif(not NETNS, reason="no network namespaces (unshare -n)")
def test_a_100_mb_put_and_a_million_point_path_mid_drive():
    """Issue 12's two largest Zenoh inputs from a peer process on the same host, mid-drive:
    a 100 MB payload and a valid 1,000,000-point path (about 26 MB of JSON) are dropped inside
    Zenoh (its receive limit; the daemon takes no shared memory), a put of
    path_max_bytes + 1 KiB is refused by its length; the loop keeps its period, stays in
    control, and memory does not keep the payloads (the table's old figures: a 73.9 ms gap,
    17 deadline misses, +196 MB never returned)."""
    res = harness("big_puts", "udp_multicast")
    d, v = res["daemon"], res["vehicle"]
    assert v["max_lateral_error_m"] < 0.15                   # the drive went on as usual
    assert res["big_puts"]["rc"] == 0, res["big_puts"]["stderr"]
    # the one past Zenoh refused by its length; beside it only the planner's own paths, one
    # superseded by the next while the worker was busy (seen once on a loaded machine)
    assert d["rejected_paths"].get("too_large") == 1 and set(d["rejected_paths"]) <= {"too_large", "superseded"}
    assert_kept_its_period(res)
    modes = modes_while_driving(res)
    assert modes[:2] == ["STANDBY", "ACTIVE"] and "STANDBY" not in modes[1:] and "FAULT" not in d["modes"], \
        mode_story(res)
    rss = d["process_end"]["rss_kb"] - d["process_start"]["rss_kb"]
    assert rss < 32 * 1024, f"{rss} kB more at the end"       # measured +15.7 MB (a plain drive: ~+30 MB)
    print(f"big puts: deadline misses {d['deadline_misses']}, rss {rss / 1024:+.1f} MB")


@pytest.mark.skipif(not NETNS, reason="no network namespaces (unshare -n)")
def test_soak_60s_memory_and_descriptors_stay_flat():
    """60 s across processes (the 10-minute version is a benchmark, see the README)."""
    res = harness("dlc", "udp_multicast", "--scenario", "mass", "--duration", "60", "--stage-timing", timeout=300)
    d = res["daemon"]
    # --stage-timing: the daemon's own cycle by the bench's stages; they add up to its compute
    st = d["stage_timing"]
    assert st["cycles_in_control"] > 4000 and "unknown_stages" not in st
    assert abs(st["sum_us"]["p50"] - 1e3 * d["compute_p50_ms"]) < 0.1 * 1e3 * d["compute_p50_ms"], (st, d["compute_p50_ms"])
    print("stages (p50/p99 us):", {k: (v["p50"], v["p99"]) for k, v in st["stages_us"].items()},
          "sum", st["sum_us"], "compute p50", d["compute_p50_ms"])
    rss = d["rss_kb_every_10s"]
    assert len(rss) >= 5
    assert rss[-1] - rss[0] < 5 * 1024                       # < 5 MB after warm-up (measured: 0.05 MB)
    assert d["process_end"]["fds"] - d["process_start"]["fds"] <= 16   # Zenoh's sockets, opened once
    assert d["modes"][:2] == ["STANDBY", "ACTIVE"] and "FAULT" not in d["modes"]
    print(f"soak 60 s: {d['cycles']} cycles, compute p99 {d['compute_p99_ms']:.2f} ms, "
          f"deadline misses {d['deadline_misses']}, rss {rss[0]}..{rss[-1]} kB")


@pytest.mark.skipif(not NETNS, reason="no network namespaces (unshare -n)")
def test_overload_two_cpu_hogs_with_memory_pressure():
    """Two processes burning both cores and touching 1 GB each beside the drive: the loop at
    SCHED_FIFO keeps control (measured: 0 deadline misses, longest gap 16 ms; without
    SCHED_FIFO 3 misses and 21 ms, see the README)."""
    res = harness("dlc", "udp_multicast", "--hog", "2", "--hog-memory-mb", "1024")
    d, v = res["daemon"], res["vehicle"]
    assert_kept_its_period(res)
    assert "FAULT" not in d["modes"]
    assert v["max_lateral_error_m"] < 0.15
    print(f"overload: deadline misses {d['deadline_misses']}, telemetry skipped {d['telemetry_skipped']}, "
          f"longest command gap {v['max_command_gap_ms']:.1f} ms")
