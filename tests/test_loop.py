"""The control loop in-process: real python-can virtual bus, real DBC, real Zenoh on loopback.

The virtual vehicle and the loop are stepped alternately on one simulated clock, so
the run is deterministic and faster than real time; only Zenoh delivery is waited for.
"""

import math
import time

import can
import pytest
import zenoh

from pathtrackd.daemon.config import config_from_dict
from pathtrackd.daemon.loop import ControlLoop
from pathtrackd.daemon.modes import ACTIVE, DEGRADED, FAULT, STANDBY
from pathtrackd.daemon.realtime import Notifier
from pathtrackd.drivers.can_codec import FrameRejected, FrameSyncing, E2ECodec, load_dbc
from pathtrackd.drivers.chassis_can import ChassisCan
from pathtrackd.drivers.path_message import path_to_message
from pathtrackd.sim.path_publisher import PathPublisher
from pathtrackd.sim.virtual_vehicle import FaultPlan, VirtualVehicle
from pathtrackd.drivers.zenoh_link import ZenohLink, zenoh_config
from helpers import free_port

DB = load_dbc()



class _DeliveredAtPoll:
    """The harness's bus as the loop sees it: each frame stamped when it is read. The harness
    runs on its own clock (10 ms of simulated time per step, however long a step takes on
    the wall): a frame's wall-clock age at the poll says nothing of its simulated age (5 ms by
    construction), and a slow step on a loaded machine made every input look stale. The bus
    timestamp rule itself is tested in test_chassis_can.py and across processes in tests/hil."""

    def __init__(self, bus):
        self.bus = bus

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if msg is not None:
            msg.timestamp = time.time()
        return msg

    def __getattr__(self, name):
        return getattr(self.bus, name)


class Harness:
    def __init__(self, scenario="dlc", recorder=None, probe=None, **cfg_over):
        port = free_port()
        chan = f"test-loop-{port}"
        self.cfg = config_from_dict({"can": {"interface": "virtual", "channel": chan},
                                     "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False},
                                     "daemon": {"rt_priority": 0, "lock_memory": False}} | cfg_over, environ={})
        self.now = 100.0
        clock = lambda: self.now
        self.dbus = can.Bus(interface="virtual", channel=chan)
        self.vbus = can.Bus(interface="virtual", channel=chan)
        self.spy = can.Bus(interface="virtual", channel=chan)
        self.s1 = zenoh.open(zenoh_config("peer", [], self.cfg.zenoh.listen, False))
        self.s2 = zenoh.open(zenoh_config("peer", self.cfg.zenoh.listen, [], False))
        self.link = ZenohLink(self.s1, self.cfg.namespace, self.cfg.zenoh.path_max_bytes, 1.0, clock=clock,
                              path_parser=self.cfg.zenoh.path_parser)
        self.loop = ControlLoop(self.cfg, ChassisCan(_DeliveredAtPoll(self.dbus), DB, self.cfg.can.input_timeout_s),
                                self.link,
                                Notifier(""), clock=time.perf_counter, recorder=recorder, probe=probe)
        self.vehicle = VirtualVehicle(self.cfg, self.vbus, scenario, db=DB)
        sc = self.vehicle.scenario
        self.pub = PathPublisher(self.s2, self.cfg.namespace, sc.path.x, sc.path.y)
        self.publishing = True
        self.commands = []
        self.status = []
        self.spy_codec = E2ECodec(DB, rx=("STEER_COMMAND", "CONTROLLER_STATUS"), tx=())
        self.foreign_expected = False              # a test that forges our frames sets it
        # a put before Zenoh has matched the daemon's subscriber goes nowhere: a CI run beside a
        # second suite lost the first path that way (0.3 s of sleep was not enough)
        assert self.pub.wait_for_subscriber(10.0), "the daemon's path subscriber never matched"
        time.sleep(0.3)

    def publish(self):
        before = self.link.accepted + sum(self.link.rejected_counts().values())
        self.pub.publish_once()
        t0 = time.monotonic()
        while self.link.accepted + sum(self.link.rejected_counts().values()) == before:
            assert time.monotonic() - t0 < 5.0, "path not delivered by Zenoh"
            time.sleep(0.001)

    def run(self, seconds):
        for _ in range(int(round(seconds / 0.01))):
            k = self.loop.cycle_index
            if self.publishing and k % 50 == 0:
                self.publish()
            self.vehicle.step(self.now)
            self.now += 0.005                      # frames travel, the loop runs mid-period
            self.loop.cycle(self.now)
            self.now += 0.005
            while (m := self.spy.recv(0.0)) is not None:
                if m.arbitration_id in (0x200, 0x210):
                    v = self.spy_decode(m)
                    if v is None:
                        continue
                    if m.arbitration_id == 0x200:
                        self.commands.append((self.now, v["SteeringWheelAngleCmd"], v["SteerRequest"],
                                              self.loop.modes.mode))
                    else:
                        self.status.append(v)

    def spy_decode(self, m) -> dict:
        """What the daemon sent, checked end to end (CRC, alive counter); the first frame of
        each id is the spy's sync candidate, read without the counter check."""
        try:
            return self.spy_codec.decode(m.arbitration_id, m.data)[1]
        except FrameSyncing:
            return DB.decode_message(m.arbitration_id, m.data)
        except FrameRejected:
            if not self.foreign_expected:          # our own stream must always check out
                raise
            self.spy_codec.resync(m.arbitration_id)
            return None

    def close(self):
        self.link.close()
        self.s2.close()
        for b in (self.dbus, self.vbus, self.spy):
            b.shutdown()


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def modes(h):
    return [m for _, m, _ in h.loop.mode_log]


def test_tracks_the_double_lane_change_over_bus_and_zenoh(h):
    h.run(h.vehicle.scenario.duration_s)
    res = h.vehicle.summary()
    why = (h.loop.mode_log, h.loop.can.rejected_counts(), h.loop.can.plausibility.rejected, h.loop.can.drain_cut)
    assert modes(h)[:2] == [STANDBY, ACTIVE] and h.loop.modes.mode == ACTIVE, why
    assert res["max_lateral_error_m"] < 0.15 and res["max_heading_error_rad"] < 0.1
    assert len(h.commands) == h.loop.cycle_index                # one STEER_COMMAND every cycle
    assert not h.loop.can.codec.rejected and h.loop.can.codec.lost == 0
    assert abs(h.loop.tracker.estimator.mass_kg / h.vehicle.params.mass_kg - 1) < 0.02
    # CONTROLLER_STATUS every 100 ms with mode and mass; the liveliness token is held
    assert len(h.status) == pytest.approx(h.loop.cycle_index / 10, abs=1)
    assert h.status[-1]["Mode"] == 2 and abs(h.status[-1]["MassEstimate"] - h.loop.tracker.estimator.mass_kg) <= 1
    tokens = [r.ok for r in h.s2.liveliness().get(f"{h.cfg.namespace}/status") if r.ok is not None]
    assert [str(t.key_expr) for t in tokens] == [f"{h.cfg.namespace}/status"]


def no_step(commands, max_step=8.0 * 0.01 + 1e-3):
    return all(abs(b[1] - a[1]) <= max_step for a, b in zip(commands, commands[1:]))


def test_path_publisher_gone_degraded_then_handback(h):
    h.run(8.0)
    assert h.loop.modes.mode == ACTIVE
    h.publishing = False
    t_stop = h.now
    h.run(5.0)
    log = h.loop.mode_log
    t_deg = next(t for t, m, r in log if m == DEGRADED and r == "path_stale")
    t_sb = next(t for t, m, r in log if m == STANDBY and t > t_deg)
    assert 0.5 < t_deg - t_stop <= 1.01 and t_sb - t_deg == pytest.approx(3.0, abs=0.02)
    after = [c for c in h.commands if c[0] > t_sb]
    assert after and all(c[2] == 0 for c in after)                # SteerRequest = 0 ...
    assert no_step(h.commands)                                   # ... with no step in the angle
    h.publishing = True
    h.run(1.0)
    assert h.loop.modes.mode == ACTIVE                           # re-engages on a fresh path


def test_input_frame_missing_degraded_then_handback(h):
    h.run(6.0)
    h.vehicle.faults = FaultPlan(["drop:CHASSIS_STEER"])
    h.run(0.5)
    log = h.loop.mode_log
    assert [m for _, m, r in log[-2:]] == [DEGRADED, STANDBY]
    assert log[-2][2] == "input_timeout" and log[-1][0] - log[-2][0] == pytest.approx(0.2, abs=0.011)
    assert "input_timeout" in h.loop.faults and no_step(h.commands)
    h.vehicle.faults = FaultPlan([])
    h.run(0.45)
    assert h.loop.modes.mode == STANDBY                         # the engage hold (INTERFACES §5): 0.5 s unbroken
    h.run(0.3)
    assert h.loop.modes.mode == ACTIVE
    assert (h.loop.modes.handbacks, h.loop.modes.engagements) == (1, 2)


@pytest.mark.parametrize("attr", ["driver_override", "autonomy"])
def test_override_or_autonomy_off_hands_back_at_once(h, attr):
    h.run(6.0)
    setattr(h.vehicle, attr, attr == "driver_override")
    h.run(0.05)
    assert h.loop.modes.mode == STANDBY
    assert h.loop.mode_log[-1][2] == ("driver_override" if attr == "driver_override" else "autonomy_disabled")
    assert h.commands[-1][2] == 0 and no_step(h.commands)


def test_a_second_steer_command_sender_hands_back_and_blocks_engagement(h):
    """Issue 12: a forged STEER_COMMAND (2 rad, SteerRequest 1, valid E2E) from another node.
    Counted foreign_sender, FaultFlags bit 1, hand back at once, no engagement within 1 s."""
    h.run(6.0)
    assert h.loop.modes.mode == ACTIVE
    h.foreign_expected = True
    forger = E2ECodec(DB, rx=(), tx=("STEER_COMMAND",))
    fid, data = forger.encode("STEER_COMMAND", {"SteeringWheelAngleCmd": 2.0, "SteerRequest": 1})
    h.vbus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    h.run(0.02)
    assert h.loop.modes.mode == STANDBY and h.loop.mode_log[-1][2] == "foreign_sender"
    assert h.loop.can.codec.rejected["foreign_sender"] == 1 and "e2e_errors" in h.loop.faults
    assert h.commands[-1][2] == 0 and no_step(h.commands)
    h.run(0.9)
    assert h.loop.modes.mode == STANDBY                        # blocked for 1 s after the last one
    h.run(0.5)
    assert h.loop.modes.mode == STANDBY                        # then the engage hold: 0.5 s unbroken
    h.run(0.3)
    assert h.loop.modes.mode == ACTIVE                          # then engages again
    assert h.loop.can.codec.rejected["foreign_sender"] == 1     # our own frames never counted


def test_output_guard_catches_non_finite_and_faults(h, monkeypatch):
    h.run(6.0)
    real = h.loop.tracker.control
    def poisoned(state, err, **kw):
        cmd, diag = real(state, err, **kw)
        return type(cmd)(float("nan"), float("nan")), diag
    monkeypatch.setattr(h.loop.tracker, "control", poisoned)
    h.run(0.2)
    assert h.loop.modes.mode == FAULT and "internal_error" in h.loop.faults
    assert all(math.isfinite(c[1]) for c in h.commands) and h.commands[-1][2] == 0


def test_telemetry_on_zenoh(h):
    import json
    got = []
    sub = h.s2.declare_subscriber(f"{h.cfg.namespace}/telemetry", lambda s: got.append(json.loads(s.payload.to_bytes())))
    first = h.loop.cycle_index
    h.run(3.0)                                 # simulated time: as fast as the machine runs it
    last = max(c for c in range(first, h.loop.cycle_index) if c % h.cfg.zenoh.telemetry_every_n_cycles == 0)
    deadline = time.monotonic() + 20
    while not (got and got[-1]["cycle"] >= last - 10 * h.loop.telemetry_skipped) and time.monotonic() < deadline:
        time.sleep(0.01)                       # wait for the last record, however slow the machine
    time.sleep(0.05)
    sub.undeclare()
    cycles = [r["cycle"] for r in got]
    rec = got[-1]
    for key in ("schema", "stamp", "cycle", "mode", "lateral_error", "heading_error", "front_wheel_angle_cmd",
                "steering_wheel_angle_cmd", "steering_wheel_angle_meas", "compensation", "mass_estimate",
                "mass_variance", "front_wheel_angle_limit", "speed", "compute_time", "qp_status", "qp_iterations",
                "faults", "rejected_frames", "rejected_paths", "lost_frames", "deadline_misses"):
        assert key in rec
    assert rec["schema"] == "pathtrack.telemetry/1" and rec["mode"] == ACTIVE
    from pathtrackd.daemon.telemetry import Telemetry
    for r in got:
        Telemetry.model_validate(r)                              # every record as the model says
    assert rec["qp_status"] == "solved" and rec["qp_stage"] in ("unconstrained", "rate_bounds", "full")
    # beyond the contract's minimum: which mass and understeer gradient the model uses
    assert rec["mass_source"] in ("estimate", "nominal") and rec["understeer_source"] in ("learned", "config")
    expected_mass = rec["mass_estimate"] if rec["mass_source"] == "estimate" else h.cfg.control.nominal_mass_kg
    assert rec["mass_used"] == pytest.approx(expected_mass)
    assert rec["understeer_variance"] > 0 and isinstance(rec["error_filter_rejected"], int)
    # every record from the first one the subscriber saw (before Zenoh matched the two
    # sessions some may have gone) on, 10 cycles apart, none lost or repeated; a cycle that
    # ran late skips its record (counted: telemetry is dropped first, control never)
    n = h.cfg.zenoh.telemetry_every_n_cycles
    skipped = h.loop.telemetry_skipped
    assert all(c % n == 0 for c in cycles) and all(b > a for a, b in zip(cycles, cycles[1:])), cycles
    assert (last - cycles[0]) // n + 1 - len(cycles) <= skipped, (cycles, skipped)
    assert len(cycles) >= 20 - skipped, cycles                   # of 30: matched within the first second


def send_raw(h, payload: bytes):
    before = h.link.accepted + sum(h.link.rejected_counts().values())
    h.pub._pub.put(payload)
    t0 = time.monotonic()
    while h.link.accepted + sum(h.link.rejected_counts().values()) == before:
        assert time.monotonic() - t0 < 5.0
        time.sleep(0.001)


@pytest.mark.parametrize("parser", ["process", "thread"])
def test_bad_paths_rejected_counted_and_last_good_kept(parser):
    h = Harness(zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"], "multicast_scouting": False,
                       "path_parser": parser})
    try:
        _bad_paths_rejected_counted_and_last_good_kept(h)
    finally:
        h.close()


def _bad_paths_rejected_counted_and_last_good_kept(h):
    import json
    h.run(6.0)
    seq_good = h.loop.path_seq
    good = json.loads(path_to_message(h.vehicle.scenario.path.x, h.vehicle.scenario.path.y, 10 ** 6, 1.0))
    bad = {
        "not_json": b"{nope",
        "schema": json.dumps(good | {"schema": "pathtrack.path/9"}).encode(),
        "fields": json.dumps(good | {"points": good["points"][:1]}).encode(),
        "direction_change": json.dumps(good | {"points": [{"x": 0, "y": 0}, {"x": 1, "y": 0}, {"x": 0.2, "y": 0}]}).encode(),
    }
    nan = json.dumps(good).replace('"x": 0.0', '"x": NaN', 1).encode()
    for payload in list(bad.values()) + [nan]:
        send_raw(h, payload)
    h.publishing = False
    h.run(0.3)
    counts = h.loop.zenoh.rejected_counts()
    assert all(counts.get(reason, 0) >= 1 for reason in bad) and counts["not_json"] >= 2
    assert h.loop.path_seq == seq_good and h.loop.modes.mode == ACTIVE     # never followed, last good kept


def test_path_far_from_the_vehicle_is_never_followed(h):
    h.run(6.0)
    sc = h.vehicle.scenario
    h.publishing = False
    send_raw(h, path_to_message(sc.path.x, sc.path.y + 30.0, 10 ** 6, 1.0))
    h.run(0.1)
    assert h.loop.modes.mode == STANDBY and h.loop.mode_log[-1][2] == "lateral_error"
    h.run(1.0)
    assert h.loop.modes.mode == STANDBY and h.commands[-1][2] == 0        # and not engaged onto it
    assert no_step(h.commands)


def test_flood_of_paths_all_counted(h):
    h.run(1.0)
    sc = h.vehicle.scenario
    payload_ok = [path_to_message(sc.path.x, sc.path.y, 5000 + i, 1.0) for i in range(100)]
    before = h.link.accepted + sum(h.link.rejected_counts().values())
    for i, p in enumerate(payload_ok):
        h.pub._pub.put(p if i % 2 else b"garbage")
    t0 = time.monotonic()
    while h.link.accepted + sum(h.link.rejected_counts().values()) < before + 100 and time.monotonic() - t0 < 20:
        time.sleep(0.01)
    assert h.link.accepted + sum(h.link.rejected_counts().values()) == before + 100


class _FailingOnce:
    """A real virtual bus whose next recv raises once, as SocketCAN's does (ENETDOWN) when the
    interface goes down. A stand-in: the kernel's part runs in the vcan guest (test_socketcan.py)."""

    def __init__(self, bus):
        self.bus, self.fail = bus, True

    def recv(self, timeout=None):
        if self.fail:
            self.fail = False
            raise can.CanOperationError("Failed to receive: Network is down", 100)
        return self.bus.recv(timeout)

    def __getattr__(self, name):
        return getattr(self.bus, name)


def test_receive_errors_are_counted_and_the_next_poll_reads_again():
    chan = f"test-recv-error-{free_port()}"
    rx, tx = can.Bus(interface="virtual", channel=chan), can.Bus(interface="virtual", channel=chan)
    link = ChassisCan(_FailingOnce(rx), DB, 0.05)
    codec = E2ECodec(DB, rx=(), tx=("CHASSIS_MOTION",))
    try:
        for _ in range(2):                      # a sync candidate and the frame in sequence with it
            fid, data = codec.encode("CHASSIS_MOTION", {"VehicleSpeed": 5.0, "LongAccel": 0.0, "YawRate": 0.0})
            tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        assert link.poll(now=1.0) == 0 and link.bus_errors == 1
        assert link.poll(now=1.01) == 1 and link.inputs.values["CHASSIS_MOTION"]["VehicleSpeed"] == 5.0
    finally:
        tx.shutdown()
        link.close()


def test_a_stalled_loop_degrades_at_once_and_sends_no_burst(h):
    """Issue 12 (SIGSTOP for 300 ms): a cycle that starts later than the input timeout treats
    the inputs as stale (DEGRADED at once, FaultFlags bit 4), and the loop does not make the
    missed cycles up as a burst of commands."""
    h.run(6.0)
    assert h.loop.modes.mode == ACTIVE
    for _ in range(30):                                   # the loop was frozen for 300 ms; the vehicle
        h.vehicle.step(h.now)                             # drove on and its frames waited in the buffer
        h.now += 0.01
    h.loop.cycle(h.now, lateness_s=0.3)
    assert h.loop.modes.mode == DEGRADED and h.loop.modes.reason == "input_timeout"
    assert "deadline_misses" in h.loop.faults and h.loop.stalls == 1
    h.run(0.05)
    assert h.loop.modes.mode == ACTIVE                    # fresh inputs again


def test_run_rephases_after_a_late_wake_up():
    """ControlLoop.run on a clock that jumps 300 ms once: one late cycle, counted as missed
    deadlines, then the next cycle a full period later (no catch-up burst)."""
    from pathtrackd.daemon.loop import ControlLoop

    class Clock:
        t = 0.0

        def __call__(self):
            return self.t

    clock = Clock()
    starts = []

    class Loop(ControlLoop):
        def __init__(self):
            self.period, self.clock, self.stop_requested, self.deadline_misses = 0.01, clock, False, 0
            self.cfg = config_from_dict({"daemon": {"cycle_start": "timer"}})

        def cycle(self, now, lateness_s=0.0):
            starts.append(now)

        def _collect_in_slack(self):
            pass
    sleeps = []

    def sleep(d):                                    # the third sleep is frozen for 309.4 ms more
        sleeps.append(d)
        clock.t += d + (0.3094 if len(sleeps) == 3 else 0.0)
    import pathtrackd.daemon.loop as loop_mod
    real_sleep = loop_mod.time.sleep
    loop_mod.time.sleep = sleep
    try:
        Loop().run(max_cycles=6)
    finally:
        loop_mod.time.sleep = real_sleep
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert gaps[2] > 0.3 and all(g >= 0.01 - 1e-9 for g in gaps), gaps   # was 0.6 ms after the late one


def _run_on_inputs(arrivals, cycles, slack=0.002):
    """``ControlLoop.run`` with ``daemon.cycle_start = "inputs"`` on a simulated clock: the
    period's last input frame arrives at the times ``arrivals`` (s). A stand-in for the bus
    (the real ``ChassisCan.wait_for_inputs`` on a real bus is tested in test_chassis_can.py):
    what this checks is the loop's schedule, which no real clock can make deterministic.
    Returns the cycle start times and the loop."""
    arrivals = sorted(arrivals)

    class Clock:
        t = 0.0

        def __call__(self):
            return self.t

    clock, starts = Clock(), []

    class Bus:
        def wait_for_inputs(self, since, earliest, until, clk):
            assert clk is clock
            came = next((a for a in arrivals if a > since), None)
            if came is not None and came <= until:
                clock.t = max(clock.t, came, earliest)
                return True
            clock.t = max(clock.t, until)
            return False

        def inputs_complete_at(self, after):
            return max((a for a in arrivals if after < a <= clock.t), default=None)

    class Loop(ControlLoop):
        def __init__(self):
            self.period, self.clock, self.stop_requested, self.deadline_misses = 0.01, clock, False, 0
            self.cfg = config_from_dict({"daemon": {"cycle_start": "inputs", "cycle_start_slack_s": slack}})
            self.can, self.starts_on_inputs, self.starts_on_timer = Bus(), 0, 0

        def cycle(self, now, lateness_s=0.0):
            starts.append(now)
            clock.t += 0.002                         # the cycle's compute

        def _collect_in_slack(self):
            pass
    loop = Loop()
    loop.run(max_cycles=cycles)
    return starts, loop


def test_a_cycle_starts_as_the_inputs_come_in_and_the_timer_keeps_the_period_while_they_do_not():
    """daemon.cycle_start = "inputs": the loop locks onto the frames' phase (the INS frame fresh
    when the MPC uses it), never starts sooner than a period less the slack after the last
    start (a burst cannot speed it up), and while a frame is missing starts every period on
    its timer."""
    p, slack = 0.01, 0.002
    frames = [0.0063 + p * k for k in range(30)]               # 6.3 ms out of phase with the timer
    frames += [0.5 + 0.001 * k for k in range(100)]            # then 0.1 s of a 1 kHz burst
    frames += [0.8 + 0.0007 + p * k for k in range(30)]        # then silence until 0.8 s
    starts, loop = _run_on_inputs(frames, 110, slack)
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert min(gaps) >= p - slack - 1e-9, min(gaps)
    # locked within 5 cycles: each start at its frame's arrival
    for s in starts[5:25]:
        age = s - max(a for a in frames if a <= s + 1e-12)
        assert 0.0 <= age < 1e-9, (s, age)
    # the burst: every start still a period (less the slack at most) after the last
    burst = [g for s, g in zip(starts, gaps) if 0.5 <= s < 0.59]
    assert burst and all(g >= p - slack - 1e-9 for g in burst)
    # the silence from 0.6 s: on the timer, every period exactly
    quiet = [g for s, g in zip(starts, gaps) if 0.62 <= s < 0.78]
    assert len(quiet) >= 14 and all(abs(g - p) < 1e-9 for g in quiet), quiet
    # and back on the frames once they return
    after = [s for s in starts if s > 0.9]
    assert after and all(min(abs(s - a) for a in frames) < 1e-9 for s in after)
    assert loop.starts_on_inputs > 0 and loop.starts_on_timer >= 14


def test_a_slow_sender_clock_is_followed_and_a_late_frame_waited_for_within_the_slack():
    """The INS's clock 0.5 % slow (a 10.05 ms period): the loop follows it, each cycle at its
    frame; one frame 1.5 ms late (within the 2 ms slack) is waited for; one 3 ms late is not:
    the timer starts that cycle at most the slack after the period and the next one is on its
    frame again (a late frame of the period before is not this period's), no input older than
    a period and the slack meanwhile."""
    p, slack = 0.01, 0.002
    frames = [0.0005 + 0.01005 * k for k in range(60)]
    frames[30] += 0.0015
    frames[45] += 0.003
    starts, loop = _run_on_inputs(frames, 58, slack)

    def age(s):
        return s - max((a for a in frames if a <= s + 1e-12), default=-1.0)
    on_frame = [i for i, s in enumerate(starts) if abs(age(s)) < 1e-9]
    assert on_frame == [i for i in range(1, 58) if i != 45], on_frame    # locked from the first frame
    assert abs(starts[30] - frames[30]) < 1e-9                           # the 1.5 ms late frame waited for
    assert p < starts[45] - starts[44] <= p + slack + 1e-9               # the 3 ms late one: the timer
    assert all(age(s) <= p + slack + 1e-9 for s in starts[1:])
    assert loop.starts_on_timer == 1


def test_cycle_stats_count_send_gaps_and_take_their_percentiles():
    """The send-interval figures the HIL tests judge the period by: every interval over 20, 50
    and 100 ms counted since start, percentiles over the window (hand-derived case)."""
    from pathtrackd.daemon.loop import CycleStats
    stats = CycleStats(size=1000)
    for k in range(1000):
        stats.add(0.001, 0.0)
        stats.add_send_interval(0.060 if k == 500 else 0.025 if k % 200 == 0 else 0.010)
    s = stats.summary()
    assert s["send_gaps_over_ms"] == {"20": 6, "50": 1, "100": 0}    # five at 25 ms, one at 60 ms
    assert s["send_interval_p99_ms"] == pytest.approx(10.0)         # 6 long ones of 1000 sit above p99
    assert 25.0 <= s["send_interval_p999_ms"] <= 60.0


def test_hand_back_ramp_and_output_guard_are_pure_functions():
    """The loop's two last steps, hand-derived: the ramp moves at most one rate step towards
    the measured angle; the guard replaces a non-finite angle and trips FAULT."""
    from pathtrackd.daemon.core.gate import guard_output, ramp_towards
    assert ramp_towards(0.0, 1.0, 0.1) == pytest.approx(0.1)
    assert ramp_towards(0.5, 0.45, 0.1) == pytest.approx(0.45)          # the last, shorter step
    assert ramp_towards(0.0, -3.0, 0.1) == pytest.approx(-0.1)
    assert guard_output(0.3, True, 0.2) == (0.3, True, False)
    assert guard_output(float("nan"), True, 0.2) == (0.2, False, True)
    assert guard_output(float("inf"), True, float("nan")) == (0.0, False, True)


def test_fault_flags_derived_beside_the_mode_machine():
    from pathtrackd.daemon.modes import FAULT, FaultInputs, derive_faults
    calm = dict(inputs_stale=False, e2e_errors_last_second=False, foreign_sender=False, path_age_s=0.1,
                path_stale_s=1.0, solver_fallback=False, monitor_finding=False, overran_last_second=False,
                stalled_last_second=False, mass_kg=3500.0, mass_min_kg=2500.0, mass_max_kg=5000.0, driver_override=False, mode=ACTIVE)
    assert derive_faults(FaultInputs(**calm)) == set()
    cases = {"inputs_stale": "input_timeout", "foreign_sender": "e2e_errors", "e2e_errors_last_second": "e2e_errors",
             "solver_fallback": "solver_fallback", "monitor_finding": "solver_fallback",
             "stalled_last_second": "deadline_misses",
             "overran_last_second": "deadline_misses", "driver_override": "driver_override"}
    for key, fault in cases.items():
        assert derive_faults(FaultInputs(**{**calm, key: True})) == {fault}, key
    assert derive_faults(FaultInputs(**{**calm, "path_age_s": None})) == {"path_invalid"}
    assert derive_faults(FaultInputs(**{**calm, "path_age_s": 1.5})) == {"path_invalid"}
    assert derive_faults(FaultInputs(**{**calm, "mass_kg": 5000.0})) == {"estimator_invalid"}
    assert derive_faults(FaultInputs(**{**calm, "mode": FAULT})) == {"internal_error"}


def test_a_path_that_begins_ahead_of_the_vehicle_keeps_control(h):
    """Issue 21: a re-plan whose first point lies 5 m ahead of the vehicle projected on that
    point (e_d = 5 m) and handed back at once. On the first segment's extension it tracks on."""
    h.run(2.0)
    assert h.loop.modes.mode == ACTIVE
    sc = h.vehicle.scenario
    s_now = h.vehicle.stations[-1]
    keep = sc.path.s >= s_now + 5.0
    h.pub.set_path(sc.path.x[keep], sc.path.y[keep])
    h.run(1.5)
    assert h.loop.modes.handbacks == 0 and h.loop.modes.mode == ACTIVE, h.loop.mode_log
    assert h.loop.errors.station_m > 0.0                      # driven onto the new path
    assert max(abs(e) for e in h.vehicle.errors[-150:]) < 0.15


def test_a_frozen_steering_angle_hands_back_once_within_0_3_s(h):
    """Issue 21: SteeringWheelAngle frozen (valid E2E) for 1 s at the first curve went unseen.
    The runtime monitor finds the actuator not following its command (actuator_unresponsive):
    one hand-back within 0.3 s, FaultFlags bit 3, and no re-engagement while it lasts."""
    for _ in range(2000):                       # drive to the first curve: the command moves
        h.run(0.01)
        if h.loop.modes.mode == ACTIVE and abs(h.loop.sw_out) > 0.05:
            break
    assert h.loop.modes.mode == ACTIVE and h.loop.modes.handbacks == 0
    t0 = h.vehicle.t
    h.vehicle.faults = FaultPlan([f"steer_frozen@{t0}-{t0 + 1.0}"])
    frozen_at = h.now
    h.run(1.5)
    handbacks = [(t, m, r) for t, m, r in h.loop.mode_log if t > frozen_at and m == STANDBY]
    assert len(handbacks) == 1 and handbacks[0][2] == "actuator_unresponsive", h.loop.mode_log
    assert handbacks[0][0] - frozen_at <= 0.3
    assert h.loop.modes.handbacks == 1 and h.loop.modes.mode == STANDBY       # blocked: no flutter
    assert any(s["FaultFlags"] & (1 << 3) for s in h.status[-150:])
    assert h.loop.tracker.monitor.findings == {"actuator_unresponsive": 1}


def _handbacks_after(h, t):
    return [(tm, m, r) for tm, m, r in h.loop.mode_log if tm > t and m == STANDBY]


def test_one_ins_frame_2_m_off_is_implausible_and_keeps_control(h):
    """Issue 21: one INS frame with PosY +2 m at 50 km/h handed back. It contradicts dead
    reckoning: rejected and counted (implausible), the vehicle stays under control."""
    h.run(4.0)
    assert h.loop.modes.mode == ACTIVE
    t0, at = h.vehicle.t, h.now
    h.vehicle.faults = FaultPlan([f"ins_offset:2.0@{t0 + 0.005}-{t0 + 0.014}"])       # one frame
    h.run(2.0)
    assert h.vehicle.faults.injected == {"ins_offset": 1}
    assert h.loop.can.codec.rejected["implausible"] == 1 and not _handbacks_after(h, at)
    assert max(abs(e) for e in h.vehicle.errors[-200:]) < 0.1


def test_half_a_second_of_ins_2_m_off_hands_back_at_most_once(h):
    h.run(4.0)
    t0, at = h.vehicle.t, h.now
    h.vehicle.faults = FaultPlan([f"ins_offset:2.0@{t0}-{t0 + 0.5}"])
    h.run(3.0)
    assert h.loop.can.codec.rejected["implausible"] >= 45
    assert len(_handbacks_after(h, at)) <= 1 and h.loop.modes.handbacks <= 1
    assert max(abs(e) for e in h.vehicle.errors[-300:]) < 0.3        # never steered onto the false position


def test_a_replayed_ins_frame_with_the_live_counter_is_refused_and_the_live_one_kept(h):
    """Issue 21: a 2-s-old INS_POSITION sent just before the live one, with the counter the live
    one carries: E2E alone took the old content (999 of 1000 cycles). Dead reckoning refuses
    it, its counter is given back, and the live frame is accepted in sequence."""
    h.vehicle.faults = FaultPlan(["ins_replay:2.0@3.0-13.0"])        # the plan records what is sent from now
    h.run(3.0)
    at = h.now
    h.run(10.0)                                          # through the lane change
    injected = h.vehicle.faults.injected["ins_replay"]
    assert injected > 900
    assert h.loop.can.codec.rejected["implausible"] >= injected - 5
    handbacks = _handbacks_after(h, at)
    worst = max(abs(e) for e in h.vehicle.errors[-1000:])
    assert (not handbacks and worst <= 0.10) or len(handbacks) == 1, (handbacks, worst)
    assert not handbacks                                  # in fact: the live frames kept it in control


def test_a_drifting_ins_heading_is_found_and_hands_back_once():
    """Issue 21: the INS heading drifting 1 mrad/s for 20 s went unseen (-0.082 m). On the
    straight the heading leaves the course over ground: refused (implausible), the attitude
    goes stale, one hand-back."""
    h = Harness(scenario="straight")
    try:
        h.run(3.0)
        assert h.loop.modes.mode == ACTIVE
        t0, at = h.vehicle.t, h.now
        h.vehicle.faults = FaultPlan([f"heading_drift:0.001@{t0}-{t0 + 20.0}"])
        h.run(20.0)
        in_control = h.vehicle.errors[-2000:]
        pl = h.loop.can.plausibility
        assert pl.rejected["heading_drift"] > 0 and h.loop.can.codec.rejected["implausible"] > 0
        handbacks = _handbacks_after(h, at)
        assert len(handbacks) == 1 and handbacks[0][2] == "input_timeout"
        assert 15.0 < handbacks[0][0] - at < 19.0            # 15 mrad off the course, confirmed 1 s later
        steered = int(round((handbacks[0][0] - at) / 0.01))
        assert max(abs(e) for e in in_control[:steered]) < 0.10        # while it steered (0.080 measured)
    finally:
        h.close()


def test_a_160_ms_input_stall_mid_lane_change_keeps_the_track():
    """The vehicle's frames held for 160 ms mid lane change and then sent in one burst (the
    bus stalls). The loop sees no new pose: the tracker follows its last plan and the error
    filter coasts, then DEGRADED -> ACTIVE again. Measured: 0.025 m against 0.019 m without
    the stall; re-solving from the frozen state, as before, made it 0.106 m."""
    runs = {}
    for stall in (False, True):
        h = Harness()
        try:
            if stall:
                h.vehicle.faults = FaultPlan(["delay@16.0-16.16"])
            h.run(h.vehicle.scenario.duration_s)
            runs[stall] = (h.vehicle.summary()["max_lateral_error_m"], modes(h))
        finally:
            h.close()
    print(f"lane change: {runs[False][0]:.4f} m undisturbed, {runs[True][0]:.4f} m with the 160 ms stall")
    assert runs[True][1] == [STANDBY, ACTIVE, DEGRADED, ACTIVE]
    assert runs[True][0] < runs[False][0] + 0.012


def test_the_stage_timer_splits_the_daemons_own_cycle_into_the_benchs_stages():
    """``pathtrackd run --stage-timing``'s probe on the real loop: every stage of a cycle in
    control is timed, no stage goes unnamed, and per cycle the stages add up to the compute
    time the loop measures itself (the same clock, two reads apart)."""
    import numpy as np
    from pathtrackd.daemon.stages import CONTROL_STAGES, STAGES, StageTimer
    timer = StageTimer(cycles=1000)
    h = Harness(probe=timer)
    try:
        h.run(8.0)
        assert h.loop.modes.mode == ACTIVE
        st = timer.summary()
        assert timer.cycles == h.loop.cycle_index == 800 and not timer.unknown
        assert 600 < st["cycles_in_control"] < 800                    # STANDBY first: no control stages
        assert set(st["stages_us"]) == set(STAGES)
        assert all(st["stages_us"][s]["p50"] > 0 for s in CONTROL_STAGES + ("decode", "errors", "encode"))
        rows = timer.times[:800]
        compute = h.loop.stats.compute[:800]
        # the two clock reads apart: a few µs; a preemption between them on a loaded machine
        # can make one cycle's more, so judged on the distribution
        gap = np.abs(rows.sum(axis=1) - compute)
        assert np.median(gap) < 5e-6 and np.mean(gap < 50e-6) > 0.99, np.sort(gap)[-5:]
        assert st["decode_to_encode_us"]["p50"] < st["sum_us"]["p50"]
    finally:
        h.close()
    empty = StageTimer(cycles=10)
    assert empty.summary() == {"cycles_in_control": 0, "stages_us": {}}
