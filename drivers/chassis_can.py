"""The controller's side of the CAN bus: open any python-can interface, drain and decode
the five input frames, keep the last good value of each with its arrival time, send
STEER_COMMAND and CONTROLLER_STATUS.

Times are the caller's monotonic clock (seconds). Two clocks are read here, never for
control: the wall clock, to age a frame by its bus timestamp, and ``drain_clock``, to bound
how long one poll may drain.
"""

from __future__ import annotations

import math
import socket
import time

import can

from pathtrackd.daemon.core.types import ChassisState

from .can_codec import INPUT_FRAMES, OUTPUT_FRAMES, E2ECodec, FrameRejected, load_dbc
from .plausibility import MotionPlausibility, PlausibilityParams

MAX_TRUSTED_AGE_S = 10.0     # a bus timestamp older than this (or in the future) is not believed
ECHO_WINDOW_S = 1.0          # a frame of our ids with bytes we sent this recently is our echo
SENT_KEPT = 512              # our last frames remembered for echoes, whatever their age (5 s at 110 frames/s)
DRAIN_BUDGET_S = 0.003       # one poll drains for at most this long: a flood never costs the command its slot

MODE_CODES = {"INIT": 0, "STANDBY": 1, "ACTIVE": 2, "DEGRADED": 3, "FAULT": 4}
FAULT_BITS = {"input_timeout": 0, "e2e_errors": 1, "path_invalid": 2, "solver_fallback": 3,
              "deadline_misses": 4, "estimator_invalid": 5, "driver_override": 6, "internal_error": 7}


class BusUnavailable(RuntimeError):
    """The configured CAN interface cannot be opened."""


def parse_can_options(items: list[str]) -> dict:
    """``KEY=VALUE`` pairs for can.Bus; VALUE parsed as a TOML value (``43113``, ``true``), else a
    string. Raises ValueError naming the item without ``=``."""
    import tomllib
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{item!r}: expected KEY=VALUE")
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


def open_bus(interface: str, channel: str, options: dict | None = None) -> can.BusABC:
    try:
        bus = can.Bus(interface=interface, channel=channel, **(options or {}))
    except Exception as err:  # python-can raises many types here
        raise BusUnavailable(f"can.interface={interface} channel={channel}: {err}") from None
    if interface == "udp_multicast":
        _enlarge_receive_buffer(bus)
    return bus


def _enlarge_receive_buffer(bus, size: int = 4 * 1024 * 1024) -> None:
    """udp_multicast (the test transport) loops every process's frames back to its own
    socket; a burst of a few hundred frames overflows the default 208 KiB receive buffer
    and the kernel drops datagrams (measured: 210 in one burst, commands among them),
    which a CAN bus never does. python-can has no option for it, so the socket is reached
    through a private attribute; if that moves, nothing happens."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


def bus_receive_time(msg, wall: float, now: float, max_age_s: float = MAX_TRUSTED_AGE_S) -> float:
    """When ``msg`` came in, on the caller's clock: ``now`` less its age (``wall``, the wall
    clock at ``now``, minus the interface's timestamp); ``now`` itself when the frame has no
    timestamp or one not to be believed (in the future, or older than ``max_age_s``)."""
    age = wall - msg.timestamp if msg.timestamp else 0.0
    return now - age if 0.0 <= age <= max_age_s else now


class ChassisInputs:
    """Last good value of each input frame and when it arrived."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self.values: dict[str, dict] = {}
        self.arrival: dict[str, float] = {}

    def update(self, name: str, values: dict, now: float) -> None:
        self.values[name] = values
        self.arrival[name] = now

    def seen_all(self) -> bool:
        return len(self.values) == len(INPUT_FRAMES)

    def stale(self, now: float) -> list[str]:
        """Names of inputs older than the timeout (or never received)."""
        return [n for n in INPUT_FRAMES if now - self.arrival.get(n, -math.inf) > self.timeout_s]

    def state(self) -> ChassisState | None:
        """The ChassisState of the last good values (None until every frame arrived once)."""
        if not self.seen_all():
            return None
        m, s, p = self.values["CHASSIS_MOTION"], self.values["CHASSIS_STEER"], self.values["CHASSIS_POWERTRAIN"]
        pos, att = self.values["INS_POSITION"], self.values["INS_ATTITUDE"]
        return ChassisState(
            speed_mps=m["VehicleSpeed"], long_accel_mps2=m["LongAccel"], yaw_rate_radps=m["YawRate"],
            steering_wheel_angle_rad=s["SteeringWheelAngle"], steering_wheel_rate_radps=s["SteeringWheelRate"],
            lat_accel_mps2=s["LatAccel"], motor_torque_nm=p["MotorTorque"], gear_ratio=p["GearRatio"],
            brake_active=bool(p["BrakeActive"]), driver_override=bool(p["DriverOverride"]),
            autonomy_enabled=bool(p["AutonomyEnabled"]), pos_x_m=pos["PosX"], pos_y_m=pos["PosY"],
            heading_rad=att["Heading"], roll_rad=att["RollAngle"], pitch_rad=att["PitchAngle"])


class ChassisCan:
    """Controller side: ``poll`` drains the receive queue, ``send_*`` writes our frames."""

    def __init__(self, bus: can.BusABC, db, timeout_s: float, drain_clock=time.monotonic,
                 plausibility: PlausibilityParams | None = None):
        self.bus = bus
        self.dbc = db                                 # the cantools database every frame comes from
        self.codec = E2ECodec(db, rx=INPUT_FRAMES, tx=OUTPUT_FRAMES)
        self.inputs = ChassisInputs(timeout_s)
        self._own_ids = {db.get_message_by_name(n).frame_id for n in OUTPUT_FRAMES}
        self._input_ids = {db.get_message_by_name(n).frame_id for n in INPUT_FRAMES}
        self.bus_errors = 0
        self.send_errors = 0
        # our own frames as sent (id, 8 bytes) -> when: a frame with our id and these bytes
        # within ECHO_WINDOW_S is our echo (udp_multicast and others loop a sender's frames back)
        self._sent: dict[tuple[int, bytes], float] = {}
        self.drain_clock = drain_clock
        self.plausibility = MotionPlausibility(plausibility)   # content against the vehicle's own motion
        self.drain_cut = 0                            # polls the budget ended with frames still waiting
        self.foreign_seen_at: float | None = None     # last frame of our ids that we did not send
        # optional tap(direction "rx" | "tx", id, data bytes, bus timestamp s): every raw frame
        # read or written, for a recorder (None: no cost beyond one test per frame)
        self.tap = None

    @classmethod
    def from_config(cls, can_cfg, plausibility: PlausibilityParams | None = None) -> "ChassisCan":
        db = load_dbc(can_cfg.dbc_file)
        return cls(open_bus(can_cfg.interface, can_cfg.channel, can_cfg.options), db, can_cfg.input_timeout_s,
                   plausibility=plausibility)

    def poll(self, now: float, max_frames: int = 1000, budget_s: float = DRAIN_BUDGET_S) -> int:
        """Drain waiting frames, at most ``max_frames`` and for at most ``budget_s`` (what is
        left waits for the next cycle: a flood of bad frames must not delay the command);
        returns how many were accepted.

        Each input is stamped with its bus receive time on the caller's clock: ``now`` less
        the frame's age (wall clock minus the interface's timestamp), so a frame that waited
        in a buffer (the loop was stalled) is as old as it is (docs/interfaces.md §1). A
        timestamp in the future or over 10 s old is not trusted: the frame gets ``now``."""
        accepted = 0
        wall = time.time()
        until = self.drain_clock() + budget_s
        for k in range(max_frames):
            if k & 15 == 15 and self.drain_clock() > until:
                self.drain_cut += 1
                break
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError:
                self.bus_errors += 1
                break
            if msg is None:
                break
            accepted += self._take(msg, wall, now)
        return accepted

    def wait_for_inputs(self, since: float, earliest: float, until: float, clock) -> bool:
        """Block on the bus until every input frame has arrived after ``since``, then return
        True, but not before ``earliest``; False at ``until`` if one has not (the timer's
        fallback). Times are ``clock``'s (the loop's, s). Each frame read is taken as
        :meth:`poll` takes it (stamped, decoded, checked), so the cycle that follows finds it
        in the inputs; a flood is read until ``until`` and no longer."""
        while True:
            if self.inputs_complete_at(since) is not None:
                rest = earliest - clock()
                if rest > 0:
                    time.sleep(rest)
                return True
            rest = until - clock()
            if rest <= 0:
                return False
            try:
                msg = self.bus.recv(timeout=rest)
            except can.CanError:
                self.bus_errors += 1
                rest = until - clock()
                if rest > 0:                 # the interface failed: the timer decides, not a busy retry
                    time.sleep(rest)
                return False
            if msg is not None:
                self._take(msg, time.time(), clock())

    def _take(self, msg, wall: float, now: float) -> int:
        """One received frame at ``now`` (the loop's clock; ``wall`` the wall clock then): 1 if
        it updated an input, else 0 (counted by why, or our own echo)."""
        if self.tap is not None:
            self.tap("rx", msg.arbitration_id, bytes(msg.data), msg.timestamp or 0.0)
        if msg.is_error_frame:
            self.bus_errors += 1
            self.codec.rejected["bus_error"] += 1
            return 0
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            # only 11-bit classic data frames are inputs: a 29-bit frame whose low bits
            # match an input id, an FD frame, a remote frame are never decoded
            self.codec.rejected["format"] += 1
            return 0
        received = bus_receive_time(msg, wall, now)
        if msg.arbitration_id not in self._input_ids:
            if msg.arbitration_id in self._own_ids:
                self._check_own_id(msg, received)
            else:
                self.codec.rejected["unknown_id"] += 1     # counted without the cost of raising
            return 0
        try:
            name, values = self.codec.decode(msg.arbitration_id, msg.data)
        except FrameRejected:
            return 0
        if not self.plausibility.accept(name, values, received):
            # intact but contradicting the vehicle's motion (a jump, a replayed copy): counted, no
            # freshness, and the live frame after a copy may carry the same counter
            self.codec.rejected["implausible"] += 1
            self.codec.allow_repeat(msg.arbitration_id)
            return 0
        self.inputs.update(name, values, received)
        return 1

    def _check_own_id(self, msg, received: float) -> None:
        """A frame with an id we write, ``received`` at its bus time (the caller's clock): our
        echo (the same bytes sent within ECHO_WINDOW_S before it arrived), or someone else's:
        counted ``foreign_sender`` (docs/interfaces.md §1). By the bus time, not the poll's:
        echoes read late after a stall are still ours."""
        sent = self._sent.get((msg.arbitration_id, bytes(msg.data)))
        if sent is not None and -0.05 <= received - sent <= ECHO_WINDOW_S:
            return
        self.codec.rejected["foreign_sender"] += 1
        self.foreign_seen_at = received

    # ------------------------------------------------------------ the port the loop uses
    def state(self):
        """The latest ChassisState, or None before every input frame was seen once."""
        return self.inputs.state()

    def stale(self, now: float) -> list[str]:
        """The input frames older than the timeout at ``now`` (s, the loop's clock)."""
        return self.inputs.stale(now)

    def seen_all(self) -> bool:
        return self.inputs.seen_all()

    def arrived_at(self, name: str) -> float | None:
        """The receive time (s, the loop's clock) of input ``name``'s last good frame; None before one."""
        return self.inputs.arrival.get(name)

    def inputs_complete_at(self, after: float) -> float | None:
        """When the last of the input frames came in (s, the loop's clock), if every one of
        them came in after ``after``; else None."""
        arrival = self.inputs.arrival
        if len(arrival) < len(INPUT_FRAMES):
            return None
        first, last = min(arrival.values()), max(arrival.values())
        return last if first > after else None

    def input_age(self, now: float, name: str) -> float:
        """How old input ``name``'s last good frame is at ``now`` (s, by its bus receive time; 0 before one)."""
        arrived = self.arrived_at(name)
        return max(now - arrived, 0.0) if arrived is not None else 0.0

    def rejected_counts(self) -> dict[str, int]:
        """Frames dropped since start, by reason (docs/interfaces.md §1)."""
        return dict(self.codec.rejected)

    def rejected_total(self) -> int:
        return sum(self.codec.rejected.values())

    @property
    def lost_frames(self) -> int:
        """Frames the counters say never arrived."""
        return self.codec.lost

    def foreign_sender(self, now: float) -> bool:
        """True while a foreign frame of our ids was seen within the last ECHO_WINDOW_S."""
        return self.foreign_seen_at is not None and now - self.foreign_seen_at <= ECHO_WINDOW_S

    def _send(self, name: str, signals: dict, now: float | None = None) -> bool:
        frame_id, data = self.codec.encode(name, signals)
        if now is not None:
            key = (frame_id, data)
            self._sent.pop(key, None)                    # re-inserted: the dict stays in send order
            self._sent[key] = now
            if len(self._sent) > 2 * SENT_KEPT:          # by count, not age: a stall forgets nothing
                for old in list(self._sent)[:SENT_KEPT]:
                    del self._sent[old]
        if self.tap is not None:
            self.tap("tx", frame_id, data, 0.0)
        try:
            self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False), timeout=0.002)
            return True
        except can.CanError:
            self.send_errors += 1
            return False

    def send_command(self, steering_wheel_angle_rad: float, request: bool, now: float | None = None) -> bool:
        """STEER_COMMAND; ``now`` (the loop's clock) lets its echo be told from a foreign frame."""
        return self._send("STEER_COMMAND", {"SteeringWheelAngleCmd": steering_wheel_angle_rad,
                                            "SteerRequest": int(request)}, now)

    def send_status(self, mass_kg: float, mode: str, faults: set[str], cycle_load_pct: float,
                    now: float | None = None) -> bool:
        flags = sum(1 << FAULT_BITS[f] for f in faults if f in FAULT_BITS)
        mass = min(max(round(mass_kg), 0), 65535) if math.isfinite(mass_kg) else 0
        load = min(max(round(cycle_load_pct), 0), 255) if math.isfinite(cycle_load_pct) else 255
        return self._send("CONTROLLER_STATUS", {"MassEstimate": mass, "Mode": MODE_CODES[mode],
                                                "FaultFlags": flags, "CycleLoad": load}, now)

    def close(self) -> None:
        try:
            self.bus.shutdown()
        except Exception:
            pass
