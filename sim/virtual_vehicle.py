"""The virtual vehicle: the simulator's plant on the other side of the CAN bus.

Every 10 ms it sends the five chassis and INS frames (docs/interfaces.md §1, E2E included)
and obeys STEER_COMMAND like the chassis does: it follows SteeringWheelAngleCmd while
SteerRequest = 1 and a valid command arrived within 50 ms, and releases the actuator
otherwise (the wheel holds where it is). The driver model follows the scenario's speed.

Run as a process: ``python -m pathtrackd.sim.virtual_vehicle --scenario dlc --interface
udp_multicast --channel 239.74.163.2 --option port=43113 --duration 30``; it prints one
JSON summary line (true tracking errors) when it ends.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from collections import deque

import can
import numpy as np

from pathtrackd.daemon.config import Config, load_config
from pathtrackd.sim.driver import SafetyDriver
from pathtrackd.sim.plant import ActuatorParams, parse_plant_scale
from pathtrackd.sim.rig import Rig, tracking_metrics
from pathtrackd.sim.scenarios import make_scenario

from pathtrackd.drivers.can_codec import INPUT_FRAMES, E2ECodec, FrameRejected, load_dbc
from pathtrackd.drivers.chassis_can import bus_receive_time, open_bus, parse_can_options

COMMAND_TIMEOUT_S = 0.05
UNKNOWN_ID = 0x6F0


def chassis_frames(m, driver_override: bool = False, autonomy: bool = True) -> dict[str, dict]:
    """The five input frames' signals for one ChassisState ``m`` (values clipped to the DBC)."""
    return {
        "CHASSIS_MOTION": {"VehicleSpeed": min(max(m.speed_mps, 0.0), 45.0), "LongAccel": m.long_accel_mps2,
                           "YawRate": m.yaw_rate_radps},
        "CHASSIS_STEER": {"SteeringWheelAngle": m.steering_wheel_angle_rad,
                          "SteeringWheelRate": max(-30.0, min(30.0, m.steering_wheel_rate_radps)),
                          "LatAccel": m.lat_accel_mps2},
        "CHASSIS_POWERTRAIN": {"MotorTorque": m.motor_torque_nm, "GearRatio": m.gear_ratio,
                               "BrakeActive": int(m.brake_active), "DriverOverride": int(driver_override),
                               "AutonomyEnabled": int(autonomy)},
        "INS_POSITION": {"PosX": m.pos_x_m, "PosY": m.pos_y_m},
        "INS_ATTITUDE": {"Heading": m.heading_rad, "RollAngle": m.roll_rad, "PitchAngle": m.pitch_rad},
    }


class FaultPlan:
    """Faults the vehicle injects into its own frames (for the fault-matrix tests).

    Specs (``--inject``, repeatable; times in s of vehicle time, NAME a frame or ALL):
    ``crc:P`` corrupt the CRC of each frame with probability P; ``length:P`` send 7 bytes;
    ``counter_stuck:NAME@T0-T1`` repeat one counter value; ``counter_jump:NAME@T`` skip 8;
    ``range@T0-T1`` VehicleSpeed 50 m/s (outside the DBC range, valid CRC); ``unknown:N``
    N frames of an id not in the DBC every cycle (bus load); ``drop:NAME@T0-T1`` do not
    send; ``delay@T0-T1`` hold every frame and send them in one burst at T1;
    ``steer_frozen@T0-T1`` SteeringWheelAngle holds its value of T0 (valid E2E: a stuck sensor
    or actuator); ``ins_offset:DY@T0-T1`` PosY off by DY m; ``heading_drift:RATE@T0-T1`` Heading
    drifting RATE rad/s from T0; ``ins_replay:AGE@T0-T1`` before each INS_POSITION frame, a
    copy of the one sent AGE s earlier with the counter the live frame will carry (the replay
    E2E alone cannot tell); ``crc_flood:N@T0-T1`` N frames of an input id with a bad CRC every
    period (a burst of 10,000 in 0.4 s is ``crc_flood:250@T-T+0.4``).
    """

    def __init__(self, specs: list[str], seed: int = 0):
        self.rng = np.random.default_rng(seed + 1000)
        self.items = []
        for spec in specs:
            head, _, window = spec.partition("@")
            kind, _, arg = head.partition(":")
            t0, _, t1 = window.partition("-")
            self.items.append((kind, arg, float(t0) if t0 else -math.inf, float(t1 or t0) if t0 else math.inf))
            if kind not in ("crc", "length", "counter_stuck", "counter_jump", "range", "unknown",
                                         "drop", "delay", "steer_frozen", "ins_offset", "heading_drift",
                                         "ins_replay", "crc_flood"):
                raise ValueError(f"unknown fault {spec!r}")
        self.held: list = []
        self.injected: dict[str, int] = {}
        self.frozen_angle: float | None = None
        self.ins_history: deque = deque(maxlen=1000)          # (t, INS_POSITION values) for a replay

    def active(self, kind: str, t: float, name: str | None = None):
        for k, arg, t0, t1 in self.items:
            if k == kind and t0 <= t <= t1 and (name is None or arg in (name, "ALL", "")):
                return arg or True
        return None

    def start(self, kind: str, t: float) -> float | None:
        """The start of the ``kind`` fault active at ``t`` (s), None if none is."""
        for k, _, t0, t1 in self.items:
            if k == kind and t0 <= t <= t1:
                return t0
        return None

    def count(self, kind: str) -> None:
        self.injected[kind] = self.injected.get(kind, 0) + 1


class VirtualVehicle:
    def __init__(self, cfg: Config, bus: can.BusABC, scenario: str = "dlc", load_kg: float | None = None,
                 mu: float | None = None, seed: int = 0, autonomy_after_s: float = 0.5, db=None,
                 outlier_probability: float = 0.0, plant_scale: dict | None = None, sensors: str = "rtk",
                 plant_model: str = "own", grade_pct: float = 0.0, safety_driver: SafetyDriver | None = None,
                 command_timing: str = "step"):
        """``cfg`` is the vehicle file of the PLANT (its truth), which need not be the controller's;
        ``plant_scale`` multiplies its parameters (:data:`pathtrackd.sim.plant.PLANT_SCALES`), ``sensors``
        names the sensor profile (:data:`pathtrackd.sim.sensors.SENSOR_PROFILES`), ``plant_model`` the plant
        (:data:`pathtrackd.sim.rig.PLANT_MODELS`: ours or the CommonRoad multi-body model), ``grade_pct``
        the road's grade (%, uphill positive), ``safety_driver`` who holds the lane while the automation
        does not steer (None: nobody, the wheel holds where it is).

        ``command_timing``: ``"step"``, the command in hand at a step drives the next period and the
        frames sent then are of the state at that period's end (a command that comes within the
        period acts at the same instant whenever it came: the input's age costs nothing below a
        period); ``"arrival"``, a step advances the period just past, each command acting from
        its bus arrival within it (the period's command is their time-weighted mean, a first-order
        stand-in for a steering actuator that takes a command as it comes), and the frames are of
        the state now: the age of the frames and the compute add to the delay, as on a vehicle."""
        if command_timing not in ("step", "arrival"):
            raise ValueError(f"command_timing must be 'step' or 'arrival', not {command_timing!r}")
        self.command_timing = command_timing
        self.cfg = cfg
        self.safety_driver = safety_driver
        self.grade_pct = grade_pct
        self.plant_scale = dict(plant_scale or {})
        self.sensor_profile = sensors
        self.plant_model = plant_model
        self.bus = bus
        db = db or load_dbc(cfg.can.dbc_file)
        self.codec = E2ECodec(db, rx=("STEER_COMMAND",), tx=INPUT_FRAMES)
        self._command_id = db.get_message_by_name("STEER_COMMAND").frame_id
        self._ins_ids = {db.get_message_by_name(n).frame_id for n in ("INS_POSITION", "INS_ATTITUDE")}
        self.reset(scenario, load_kg, mu, seed, outlier_probability)
        self.autonomy_after_s = autonomy_after_s
        self.autonomy = True
        self.driver_override = False
        self.faults = FaultPlan([])             # fault injection (--inject)

    def reset(self, scenario: str, load_kg=None, mu=None, seed: int = 0, outlier_probability: float = 0.0) -> None:
        """Place a fresh plant at the start of ``scenario``'s path."""
        cfg = self.cfg
        self.scenario = make_scenario(scenario)
        sc = self.scenario
        act = ActuatorParams(max_rate_radps=cfg.steering.max_steering_wheel_rate_radps,
                             max_angle_rad=cfg.steering.max_steering_wheel_angle_rad)
        self.rig = Rig(cfg, sc, load_kg, mu, act, self.plant_scale, self.sensor_profile, seed, outlier_probability,
                       plant_model=self.plant_model, grade_pct=self.grade_pct)
        self.params, self.plant = self.rig.params, self.rig.plant
        self.last_command = (None, 0.0, False)    # (arrival, angle, request)
        self._period_commands: list[tuple[float, float]] = []   # "arrival": (arrival s, angle) this period
        self.errors: list[float] = []
        self.heading_errors: list[float] = []
        self.stations: list[float] = []
        self.xy: list[tuple[float, float]] = []
        self.commands_received = 0
        self.bus_errors = 0
        self.in_control_cycles = 0
        self.driver_cycles = 0                  # cycles the safety driver steered
        self._released_at: float | None = None  # simulated time the automation last let go (s)
        self.command_stamps: list[float] = []   # receive timestamps of valid commands (s)
        self.step_gaps: list[tuple[float, float]] = []   # (from, to) of periods this process overslept (s)
        # INS frames sent more than the plausibility's timing tolerance behind this process's schedule
        # (it overslept and catches up): content older than its arrival, which a real INS never sends;
        # the daemon may rightly refuse them as ``implausible``
        self.late_ins_frames = 0
        self._late_after_s = cfg.plausibility.timing_tolerance_s
        self._last_step: float | None = None
        self._last_step_at: float | None = None   # "arrival": when the last step ran (the caller's clock)
        self._in_force = 0.0                       # "arrival": the command acting at the period's start (rad)
        self.behind: list[float] = []           # how far each step was behind its slot (s): the frames' jitter

    @property
    def t(self) -> float:
        """Simulated time since the last reset (s)."""
        return self.rig.t

    def _receive(self, now: float) -> None:
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError:                 # e.g. the interface went down: counted, next step retries
                self.bus_errors += 1
                return
            if msg is None:
                return
            if msg.arbitration_id != self._command_id:    # the bus carries everyone's frames
                continue
            try:
                _, values = self.codec.decode(msg.arbitration_id, msg.data)
            except FrameRejected:
                continue
            self.commands_received += 1
            self.command_stamps.append(msg.timestamp or now)
            arrived = bus_receive_time(msg, time.time(), now, max_age_s=1.0)
            self._period_commands.append((arrived, values["SteeringWheelAngleCmd"]))
            self.last_command = (now, values["SteeringWheelAngleCmd"], bool(values["SteerRequest"]))

    STEP_GAP_S = 0.04           # a step this much after the last: the vehicle itself was starved

    def step(self, now: float, behind_s: float = 0.0) -> None:
        """One 10 ms period at time ``now`` (s, the caller's clock), ``behind_s`` after its slot."""
        if self._last_step is not None and now - self._last_step > self.STEP_GAP_S and len(self.step_gaps) < 1000:
            self.step_gaps.append((self._last_step, now))     # its frames came late: not the controller's doing
        self._last_step = now
        self.behind.append(behind_s)
        self._receive(now)
        arrival, angle, request = self.last_command
        s = self.plant.s
        controlled = request and arrival is not None and now - arrival <= COMMAND_TIMEOUT_S and math.isfinite(angle)
        sw_cmd = angle if controlled else self._unautomated_steering()
        if self.command_timing == "arrival":
            if controlled and self._last_step_at is not None:
                sw_cmd = self._time_weighted_command(self._last_step_at, now, sw_cmd)
            else:
                self._in_force = sw_cmd
        self._period_commands.clear()
        self._last_step_at = now
        self.in_control_cycles += controlled
        self._released_at = None if controlled else (self.t if self._released_at is None else self._released_at)
        self.rig.advance(sw_cmd)
        err = self.rig.errors()
        self.errors.append(err.lateral_error_m)
        self.heading_errors.append(err.heading_error_rad)
        self.stations.append(err.station_m)
        self.xy.append((s.x, s.y))
        sent = self._send()
        if behind_s > self._late_after_s:
            self.late_ins_frames += sum(m.arbitration_id in self._ins_ids for m in sent)

    def _time_weighted_command(self, start: float, end: float, latest: float) -> float:
        """The steering-wheel command (rad) over [start, end] when each command acts from its
        arrival: the one in force at ``start`` until the first arrival, and so on."""
        span = end - start
        if span <= 0.0 or not self._period_commands:
            self._in_force = latest
            return latest
        total, value, at = 0.0, self._in_force, start
        for arrived, angle in self._period_commands:
            t = min(max(arrived, start), end)
            total += value * (t - at)
            value, at = angle, t
        total += value * (end - at)
        self._in_force = value
        return total / span if math.isfinite(total) else latest

    def _unautomated_steering(self) -> float:
        """The steering-wheel command while the automation does not steer (rad): the wheel held where
        it is, or the safety driver's once its reaction time has passed since the release."""
        drv, s, p = self.safety_driver, self.plant.s, self.params
        if drv is None or self._released_at is None or self.t - self._released_at < drv.reaction_s:
            return s.sw_angle
        self.driver_cycles += 1
        e = self.rig.errors()
        return drv.steering_wheel_rad(e.lateral_error_m, e.heading_error_rad, e.curvature_1pm, s.vx, p.lf_m + p.lr_m, p.steering_ratio)

    def _send(self) -> list[can.Message]:
        """Send this period's frames (with the injected faults); returns what went on the bus."""
        m = self.rig.measure()
        autonomy = self.autonomy and self.t >= self.autonomy_after_s
        frames = chassis_frames(m, self.driver_override, autonomy)
        f, t = self.faults, self.t
        out = []
        for name, values in frames.items():
            if f.active("drop", t, name):
                f.count("drop")
                continue
            strict = True
            if name == "CHASSIS_STEER":
                if f.active("steer_frozen", t):
                    if f.frozen_angle is None:
                        f.frozen_angle = values["SteeringWheelAngle"]
                    values = dict(values, SteeringWheelAngle=f.frozen_angle, SteeringWheelRate=0.0)
                    f.count("steer_frozen")
                else:
                    f.frozen_angle = None
            if name == "INS_POSITION":
                f.ins_history.append((t, values))
                dy = f.active("ins_offset", t)
                if dy:
                    values = dict(values, PosY=values["PosY"] + float(dy))
                    f.count("ins_offset")
                age = f.active("ins_replay", t)
                if age:
                    old = next((v for tv, v in f.ins_history if tv >= t - float(age) - 1e-9), None)
                    if old is not None:                  # the live frame's counter, on the old content
                        frame_id, data = self.codec.encode(name, old)
                        self.codec.shift_counter(name, -1)
                        out.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
                        f.count("ins_replay")
            if name == "INS_ATTITUDE" and f.active("heading_drift", t):
                drift = float(f.active("heading_drift", t)) * (t - f.start("heading_drift", t))
                values = dict(values, Heading=math.atan2(math.sin(values["Heading"] + drift),
                                                         math.cos(values["Heading"] + drift)))
                f.count("heading_drift")
            if name == "CHASSIS_MOTION" and f.active("range", t):
                values, strict = dict(values, VehicleSpeed=50.0), False
                f.count("range")
            if f.active("counter_stuck", t, name):
                self.codec.shift_counter(name, -1)
                f.count("counter_stuck")
            if f.active("counter_jump", t, name) and not f.injected.get("counter_jump"):
                self.codec.shift_counter(name, 8)
                f.count("counter_jump")
            frame_id, data = self.codec.encode(name, values, strict=strict)
            p = f.active("crc", t)
            if p and f.rng.random() < float(p):
                data = bytes([data[0] ^ 0x5A]) + data[1:]
                f.count("crc")
            p = f.active("length", t)
            if p and f.rng.random() < float(p):
                data = data[:7]
                f.count("length")
            out.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        n_flood = f.active("crc_flood", t)
        if n_flood:
            frame_id, data = out[0].arbitration_id, bytes(out[0].data)
            bad = bytes([data[0] ^ 0xA5]) + data[1:]
            out += [can.Message(arbitration_id=frame_id, data=bad, is_extended_id=False) for _ in range(int(n_flood))]
            f.count("crc_flood")
        n_unknown = f.active("unknown", t)
        if n_unknown:
            out += [can.Message(arbitration_id=UNKNOWN_ID, data=bytes(8), is_extended_id=False)
                    for _ in range(int(n_unknown))]
            f.count("unknown")
        if f.active("delay", t):
            f.held.extend(out)                     # the bus stalls: frames pile up
            f.count("delay")
            return []
        out, f.held = f.held + out, []
        for m in out:
            try:
                self.bus.send(m, timeout=0.002)
            except can.CanError:
                pass
        return out

    def summary(self, from_station_m: float | None = None) -> dict:
        st = np.array(self.stations)
        return {"scenario": self.scenario.name, "cycles": len(self.errors), "in_control_cycles": self.in_control_cycles,
                "commands_received": self.commands_received,
                "bus_errors": self.bus_errors,
                **tracking_metrics(self.scenario, st, self.errors, self.heading_errors, from_station_m),
                "final_station_m": float(st[-1]) if st.size else None,
                "mass_true_kg": self.params.mass_kg, "rejected_commands": dict(self.codec.rejected),
                "last_steer_request": self.last_command[2],
                "max_command_gap_ms": float(np.diff(self.command_stamps).max() * 1e3) if len(self.command_stamps) > 1 else None,
                "max_command_gap_ends_s": (float(self.command_stamps[int(np.argmax(np.diff(self.command_stamps))) + 1]
                                                 - self.command_stamps[0]) if len(self.command_stamps) > 1 else None),
                "injected": dict(self.faults.injected),
                "step_gaps_s": [list(g) for g in self.step_gaps], "late_ins_frames": self.late_ins_frames,
                "safety_driver_cycles": self.driver_cycles,
                "step_behind_ms": ([round(float(v) * 1e3, 3) for v in np.percentile(self.behind, [50, 90, 99, 100])]
                                   if self.behind else None)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pathtrackd.sim.virtual_vehicle", description=__doc__.splitlines()[0])
    ap.add_argument("--config", "--plant", dest="config", help="the plant's vehicle TOML (default built-in)")
    ap.add_argument("--plant-scale", metavar="NAME=FACTOR,...", help="multiply plant parameters (sim.plant.PLANT_SCALES)")
    ap.add_argument("--sensors", choices=["rtk", "field"], default="rtk", help="sensor profile (default rtk)")
    ap.add_argument("--plant-model", choices=["own", "mb"], default="own",
                    help="the plant: own (sim/plant.py) or mb (the CommonRoad multi-body model)")
    ap.add_argument("--scenario", default="dlc", choices=["dlc", "roundabout", "mass", "straight", "winding"])
    ap.add_argument("--interface", default="udp_multicast")
    ap.add_argument("--channel", default="239.74.163.2")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    ap.add_argument("--load", type=float)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--inject", action="append", default=[], metavar="FAULT", help=FaultPlan.__doc__.splitlines()[0])
    ap.add_argument("--grade", type=float, default=0.0, metavar="PERCENT", help="the road's grade (%%, uphill positive)")
    ap.add_argument("--safety-driver", type=float, metavar="REACTION_S",
                    help="a safety driver holds the lane this long after the automation lets go (default: nobody)")
    ap.add_argument("--command-timing", choices=["step", "arrival"], default="step",
                    help="step: the command in hand drives the next period (its age below a period costs "
                         "nothing); arrival: each command acts from its arrival in the period just past")
    ap.add_argument("--wait-command-s", type=float, default=10.0,
                    help="hold at the start until the first STEER_COMMAND arrives (at most this long)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    bus = open_bus(args.interface, args.channel, parse_can_options(args.option))
    vv = VirtualVehicle(cfg, bus, args.scenario, load_kg=args.load, seed=args.seed,
                        plant_scale=parse_plant_scale(args.plant_scale), sensors=args.sensors,
                        plant_model=args.plant_model, grade_pct=args.grade,
                        safety_driver=None if args.safety_driver is None else SafetyDriver(args.safety_driver),
                        command_timing=args.command_timing)
    vv.faults = FaultPlan(args.inject, args.seed)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    period = cfg.control.period_s
    t_wait = time.monotonic()
    while not vv.commands_received and time.monotonic() - t_wait < args.wait_command_s and not stop:
        vv._send()                              # frames flow while we wait for a controller
        vv._receive(time.monotonic())
        time.sleep(period)
    duration = args.duration or vv.scenario.duration_s
    next_t = time.monotonic()
    while vv.t < duration and not stop:
        now = time.monotonic()
        vv.step(now, behind_s=now - next_t)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    # when its last frames went out, on the monotonic clock every process shares: the
    # daemon's mode changes after it are the end of the drive, not the drive
    print(json.dumps({**vv.summary(), "ended_monotonic_s": time.monotonic()}), flush=True)
    bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
